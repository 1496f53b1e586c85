"""Scale-out and failover of `hit-edge run` processes over loopback Zenoh: takeover time after
SIGKILL of the active runtime, frames unanswered, a router restart during a takeover, and
throughput with 1, 2 and 4 runtimes on 4 shards (edge/failover.py, docs/scale-out.md).

    .venv/bin/python benchmarks/bench_failover.py [--kills 5] [--seconds 15] [--objects 64]
        [--out docs/reliability/failover.json] [--quick]

What runs: real ``hit-edge run --source zenoh --sink zenoh --shard ...`` processes with the
shipped default model (``hit.paths.RUNTIME_ONNX``; file name and sha256 in the JSON) and the
live loop settings (``answer="newest"``, deadline 100 ms); traffic is
``reliability.soak.SyntheticTraffic(objects, seed)``, one source per shard, published on
``hit/tracks/<shard>/<source>`` by a thread of this process, which also subscribes to
``hit/predictions/**`` (receive times on ``time.time()``) and holds the Zenoh router
(embedded; a router *process* for the router-restart part, so it can be SIGKILLed).

1. takeover: an active and a standby runtime of shard ``k0`` at 10 Hz; ``--kills`` times:
   SIGKILL the active runtime, record when the standby logged its takeover and when its first
   answer arrived (both from the kill, s), the frames of the shard never answered and the
   frames answered twice; then restart the killed one (it must come back as standby: the
   hand-back rule) and let its buffers warm for ``WARM_S`` before the next kill.
2. router restart during a takeover: SIGKILL the active runtime, SIGKILL the router 50 ms
   later, restart it after 1 s together with the killed runtime; frames unanswered, answered
   twice, active tokens at the end (must be exactly one), time from the router's restart to
   the first answer.
3. throughput: 4 shards x ``--objects`` objects; 1 runtime serving all 4 shards, 2 runtimes
   serving 2 each, 4 runtimes serving one each (all active), 10 Hz per shard (the sensors'
   rate; ``SyntheticTraffic``'s clock runs at it); then, to saturate the machine, 16 shards
   on the same runtimes (16, 8 or 4 per runtime; the runtimes serve all 16 from the start, the
   12 extra ones idle in the first load). Over ``--seconds`` (after ``WARM_S``):
   frames/s answered, model share (objects the model answered / objects answered), CPU
   seconds per wall second of each runtime process (utime + stime from /proc/PID/stat) and
   of this process (router + publisher + subscriber, ``resource.getrusage``), frames answered
   per runtime CPU-second (the per-core figure when CPU-bound) and frames received per runtime
   CPU-second (a runtime behind its input still ingests every frame, answers each source's
   newest), the machine's busy CPU (/proc/stat) and what other jobs took of it, the load
   average.

The machine has 2 cores shared with whatever else runs (the load average is recorded): the
figures are of one run on this machine; no pass/fail.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import resource
import signal
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

from hit import paths
from reliability.soak import SyntheticTraffic
from transports import wire
from transports.frames import PredictionFrame
from transports.zenoh_io import (EmbeddedRouter, ZenohConfig, ZenohSink, open_session, pick_free_port,
                                 shard_tracks_prefix)

WARM_S = 4.0                    # track history the model needs (16 steps x 0.2 s = 3 s) and some slack
DEFAULT_OUT = Path("docs") / "reliability" / "failover.json"
ROUTER = "import sys; from reliability.faults import serve_router; serve_router(int(sys.argv[1]))"
CLK_TCK = os.sysconf("SC_CLK_TCK")


class Child:
    """A child process with its stderr (or stdout) lines collected by a thread; killed at exit."""

    def __init__(self, argv: list[str], name: str):
        self.name, self.argv = name, argv
        self.proc = subprocess.Popen(argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     text=True, cwd=paths.REPO_ROOT)
        self.lines: list[str] = []
        self._cond = threading.Condition()
        for stream in (self.proc.stdout, self.proc.stderr):
            threading.Thread(target=self._read, args=(stream,), daemon=True).start()

    def _read(self, stream) -> None:
        for line in stream:
            with self._cond:
                self.lines.append(line.rstrip("\n"))
                self._cond.notify_all()

    def wait_line(self, pattern: str, timeout_s: float, start: int = 0) -> re.Match:
        rx, deadline, i = re.compile(pattern), time.monotonic() + timeout_s, start
        with self._cond:
            while True:
                while i < len(self.lines):
                    m = rx.search(self.lines[i])
                    if m:
                        return m
                    i += 1
                left = deadline - time.monotonic()
                if left <= 0 or self.proc.poll() is not None:
                    raise RuntimeError(f"{self.name}: no line {pattern!r} within {timeout_s} s (rc "
                                       f"{self.proc.poll()}):\n" + "\n".join(self.lines[-30:]))
                self._cond.wait(min(left, 0.2))

    def cpu_s(self) -> float:
        """utime + stime of the process so far, s (/proc/PID/stat fields 14 and 15)."""
        try:
            fields = Path(f"/proc/{self.proc.pid}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            return float("nan")
        return (int(fields[11]) + int(fields[12])) / CLK_TCK

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait(5)

    def end(self, timeout_s: float = 10.0) -> None:
        """SIGTERM-free end: close stdin (routers), wait, then kill."""
        try:
            self.proc.stdin.close()
        except OSError:
            pass
        try:
            self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.kill()


def machine_busy_s() -> float:
    """CPU seconds the whole machine spent busy so far (all cores; /proc/stat "cpu" line:
    everything but idle and iowait)."""
    v = [int(x) for x in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
    return (sum(v) - v[3] - v[4]) / CLK_TCK


def runtime(endpoint: str, shards: list[str], role: str, name: str, *extra: str) -> Child:
    argv = [sys.executable, "-m", "hit.cli", "run", "--source", "zenoh", "--sink", "zenoh", "--connect", endpoint,
            "--role", role, "--idle-timeout", "3", "--no-diagnostics", *extra]
    for s in shards:
        argv += ["--shard", s]
    return Child(argv, name)


ROLE_LINE = r"role: none -> (active|standby) \((.*)\); shard"


class Traffic:
    """A thread publishing one SyntheticTraffic source per shard (``src-<shard>``, seed = index)
    at ``rate_hz`` per shard, on ``hit/tracks/<shard>/src-<shard>``, for the first ``active``
    shards (changeable while running); ``sent[shard]``: (seq, unix time) of each frame sent.
    Frame times advance 0.1 s per frame (``SyntheticTraffic``): keep ``rate_hz`` at 10 so the
    source clock runs with the wall clock (a faster one is a clock the runtime's checks refuse)."""

    def __init__(self, endpoint: str, shards: list[str], objects: int, rate_hz: float = 10.0):
        self.shards, self.rate_hz, self.active = shards, rate_hz, len(shards)
        self.session = open_session(ZenohConfig(mode="client", connect=(endpoint,), listen=()))
        self.sinks = [ZenohSink(ZenohConfig(mode="client", connect=(endpoint,), listen=(),
                                            tracks_prefix=shard_tracks_prefix(s)), session=self.session).open()
                      for s in shards]
        self.traffic = [SyntheticTraffic(objects, seed=k, source=f"src-{s}") for k, s in enumerate(shards)]
        self.sent: dict[str, list[tuple[int, float]]] = {s: [] for s in shards}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def start(self) -> Traffic:
        self._thread.start()
        return self

    def _run(self) -> None:
        nxt = time.monotonic()
        while not self._stop.is_set():
            for shard, sink, tr in list(zip(self.shards, self.sinks, self.traffic))[:self.active]:
                f = tr.frame()
                sink.send(f)
                self.sent[shard].append((f.seq, time.time()))
            nxt += 1.0 / self.rate_hz
            time.sleep(max(0.0, nxt - time.monotonic()))
            if time.monotonic() - nxt > 1.0:        # fell behind (overloaded): do not burst
                nxt = time.monotonic()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5)
        for s in self.sinks:
            s.close()
        self.session.close()


class Answers:
    """Every prediction frame on hit/predictions/** with its key, receive time (unix s), object
    count and model-answered count."""

    def __init__(self, endpoint: str):
        self.session = open_session(ZenohConfig(mode="client", connect=(endpoint,), listen=()))
        self.lock = threading.Lock()
        self.got: list[tuple[str, str, int, float, int, int]] = []   # key, source, seq, at, objects, model
        self.sub = self.session.declare_subscriber("hit/predictions/**", self._on)

    def _on(self, sample) -> None:
        at = time.time()
        f = wire.decode(sample.payload.to_bytes())
        if isinstance(f, PredictionFrame):
            n = len(f.track_id)
            with self.lock:
                self.got.append((str(sample.key_expr), f.source, f.seq, at, n, n - int(f.cv_fallback.sum())))

    def of(self, source: str) -> list[tuple]:
        with self.lock:
            return [g for g in self.got if g[1] == source]

    def close(self) -> None:
        self.sub.undeclare()
        self.session.close()


def _window(sent_seqs: list[int], answered: dict[int, int], lo: int, hi: int) -> tuple[list[int], list[int]]:
    """Seqs in [lo, hi] sent but never answered / answered more than once."""
    s = [q for q in sent_seqs if lo <= q <= hi]
    return [q for q in s if q not in answered], [q for q in s if answered.get(q, 0) > 1]


def takeovers(kills: int, objects: int) -> dict:
    """Part 1 (module docstring)."""
    shard, source = "k0", "src-k0"
    out: list[dict] = []
    handback: list[str] = []
    with EmbeddedRouter(pick_free_port()) as router:
        ep = router.endpoint
        answers = Answers(ep)
        rts = {"a": runtime(ep, [shard], "active", "a"),
               "b": runtime(ep, [shard], "standby", "b", "--standby-claim-delay", "60")}
        try:
            roles = {n: rt.wait_line(ROLE_LINE, 120.0).group(1) for n, rt in rts.items()}
            active = next(n for n, r in roles.items() if r == "active")
            traffic = Traffic(ep, [shard], objects, 10.0).start()
            time.sleep(WARM_S + 1.0)
            for k in range(kills):
                victim, successor = active, ("b" if active == "a" else "a")
                mark = len(rts[successor].lines)
                kill_seq = traffic.sent[shard][-1][0]
                t_kill = time.time()
                rts[victim].kill()
                m = rts[successor].wait_line(r"role: standby -> active \(active token of shard \S+ gone\).*unix "
                                             r"time ([0-9.]+)", 20.0, start=mark)
                t_claim = float(m.group(1))
                rts[victim] = runtime(ep, [shard], "active", victim)
                role = rts[victim].wait_line(ROLE_LINE, 120.0)
                handback.append(f"{role.group(1)} ({role.group(2)})")
                time.sleep(WARM_S)
                got = answers.of(source)
                after = sorted(g[3] for g in got if g[3] > t_claim)
                answered: dict[int, int] = {}
                for g in got:
                    answered[g[2]] = answered.get(g[2], 0) + 1
                sent = [q for q, _ in traffic.sent[shard]]
                missing, twice = _window(sent, answered, kill_seq - 10, kill_seq + 20)
                first10 = sorted((g for g in got if g[3] > t_claim), key=lambda g: g[3])[:10]
                out.append({"kill": k + 1, "kill_seq": kill_seq, "claim_s": round(t_claim - t_kill, 4),
                            "first_answer_s": round(after[0] - t_kill, 4) if after else None,
                            "unanswered": len(missing), "unanswered_seqs": missing,
                            "answered_twice": len(twice), "answered_twice_seqs": twice,
                            "model_share_first_10": round(sum(g[5] for g in first10) /
                                                          max(1, sum(g[4] for g in first10)), 3)})
                print(f"  kill {k + 1}: takeover {out[-1]['claim_s']:.3f} s, first answer "
                      f"{out[-1]['first_answer_s']} s, unanswered {missing}, twice {twice}; restarted one: "
                      f"{handback[-1]}", flush=True)
                active = successor
            traffic.stop()
            # frames answered outside the kill windows more than once: steady-state duplicates
            got = answers.of(source)
            counts: dict[int, int] = {}
            for g in got:
                counts[g[2]] = counts.get(g[2], 0) + 1
            windows = [(o["kill_seq"] - 10, o["kill_seq"] + 20) for o in out]
            steady_twice = [q for q, c in counts.items() if c > 1 and not any(lo <= q <= hi for lo, hi in windows)]
        finally:
            for rt in rts.values():
                rt.kill()
            answers.close()
    claim = [o["claim_s"] for o in out]
    first = [o["first_answer_s"] for o in out if o["first_answer_s"] is not None]
    return {"shard": shard, "objects": objects, "rate_hz": 10.0, "kills": out,
            "claim_s": {"median": statistics.median(claim), "max": max(claim)},
            "first_answer_s": {"median": statistics.median(first), "max": max(first)},
            "unanswered_per_kill": {"median": statistics.median(o["unanswered"] for o in out),
                                    "max": max(o["unanswered"] for o in out)},
            "answered_twice_per_kill": {"median": statistics.median(o["answered_twice"] for o in out),
                                        "max": max(o["answered_twice"] for o in out)},
            "answered_twice_outside_takeovers": len(steady_twice),
            "restarted_runtime_came_back_as": handback}


def router_restart(objects: int) -> dict:
    """Part 2 (module docstring)."""
    shard, source = "r0", "src-r0"
    port = pick_free_port()
    ep = f"tcp/127.0.0.1:{port}"
    router = Child([sys.executable, "-c", ROUTER, str(port)], "router")
    children = [router]
    try:
        router.wait_line(r"^ready$", 30.0)
        answers = Answers(ep)
        a = runtime(ep, [shard], "active", "a")
        b = runtime(ep, [shard], "standby", "b", "--standby-claim-delay", "1")
        children += [a, b]
        roles = {rt.name: rt.wait_line(ROLE_LINE, 120.0).group(1) for rt in (a, b)}
        victim = a if roles["a"] == "active" else b
        traffic = Traffic(ep, [shard], objects, 10.0).start()
        time.sleep(WARM_S + 1.0)
        kill_seq = traffic.sent[shard][-1][0]
        victim.kill()
        time.sleep(0.05)
        router.kill()
        time.sleep(1.0)
        router = Child([sys.executable, "-c", ROUTER, str(port)], "router")
        children.append(router)
        router.wait_line(r"^ready$", 30.0)
        t_up = time.time()
        restarted = runtime(ep, [shard], "active", "restarted")
        children.append(restarted)
        restarted.wait_line(ROLE_LINE, 120.0)
        time.sleep(WARM_S + 2.0)
        traffic.stop()
        time.sleep(0.5)
        with open_session(ZenohConfig(mode="client", connect=(ep,), listen=())) as s:
            tokens = sorted({str(r.ok.key_expr) for r in s.liveliness().get(f"hit/runtime/{shard}/active/*",
                                                                            timeout=2.0) if r.ok is not None})
        got = answers.of(source)
        answers.close()
    finally:
        for c in children:
            c.kill()
    counts: dict[int, int] = {}
    for g in got:
        counts[g[2]] = counts.get(g[2], 0) + 1
    sent = [q for q, _ in traffic.sent[shard]]
    missing = [q for q in sent if q >= kill_seq - 10 and q not in counts]
    twice = [q for q, c in counts.items() if c > 1]
    after = sorted(g[3] for g in got if g[3] > t_up)
    tail = sent[-20:]
    role_lines = {c.name: [ln.split(": ", 1)[-1] for ln in c.lines if "role: " in ln]
                  for c in children if c.name != "router"}
    return {"shard": shard, "objects": objects, "kill_seq": kill_seq, "unanswered": len(missing),
            "unanswered_seqs": missing, "answered_twice": len(twice), "active_tokens_at_end": tokens,
            "one_active": len(tokens) == 1, "last_20_answered_once": all(counts.get(q) == 1 for q in tail),
            "first_answer_after_router_up_s": round(after[0] - t_up, 3) if after else None,
            "role_lines": role_lines}


def throughput(objects: int, seconds: float, runtimes: int, loads: list[int]) -> list[dict]:
    """Part 3 for one runtime count (module docstring): ``loads``, the numbers of shards
    published in turn (each at 10 Hz); runtime i serves shards i, i + runtimes, ... of
    ``max(loads)``, so the first 4 are spread over the runtimes."""
    shards = [f"s{i}" for i in range(max(loads))]
    groups = [shards[i::runtimes] for i in range(runtimes)]
    rows = []
    with EmbeddedRouter(pick_free_port()) as router:
        ep = router.endpoint
        answers = Answers(ep)
        rts = [runtime(ep, g, "active", f"rt{i}") for i, g in enumerate(groups)]
        try:
            for rt in rts:
                rt.wait_line(ROLE_LINE, 180.0)
            traffic = Traffic(ep, shards, objects)
            traffic.active = loads[0]
            traffic.start()
            for load in loads:
                traffic.active = load
                time.sleep(WARM_S)
                n0 = len(answers.got)
                sent0 = sum(len(v) for v in traffic.sent.values())
                cpu0 = [rt.cpu_s() for rt in rts]
                self0 = resource.getrusage(resource.RUSAGE_SELF)
                busy0 = machine_busy_s()
                t0 = time.monotonic()
                time.sleep(seconds)
                wall = time.monotonic() - t0
                cpu = [rt.cpu_s() - c for rt, c in zip(rts, cpu0)]
                self1 = resource.getrusage(resource.RUSAGE_SELF)
                busy = machine_busy_s() - busy0
                with answers.lock:
                    win = answers.got[n0:]
                sent = sum(len(v) for v in traffic.sent.values()) - sent0
                objs, model = sum(g[4] for g in win), sum(g[5] for g in win)
                rt_cpu = sum(cpu)
                bench_cpu = self1.ru_utime + self1.ru_stime - self0.ru_utime - self0.ru_stime
                rows.append({"runtimes": runtimes, "shards_published": load,
                             "shards_published_per_runtime": [sum(1 for s in g if int(s[1:]) < load) for g in groups],
                             "objects_per_frame": objects, "hz_per_shard": traffic.rate_hz, "seconds": round(wall, 2),
                             "frames_sent_per_s": round(sent / wall, 1),
                             "frames_answered_per_s": round(len(win) / wall, 1),
                             "answered_share": round(len(win) / max(1, sent), 3),
                             "model_share": round(model / max(1, objs), 3),
                             "runtime_cpu_per_s": [round(c / wall, 3) for c in cpu],
                             "bench_process_cpu_per_s": round(bench_cpu / wall, 3),
                             "machine_busy_cpu_per_s": round(busy / wall, 3),
                             "other_jobs_cpu_per_s": round((busy - rt_cpu - bench_cpu) / wall, 3),
                             "frames_per_runtime_cpu_s": round(len(win) / rt_cpu, 1) if rt_cpu > 0 else None,
                             "frames_received_per_runtime_cpu_s": round(sent / rt_cpu, 1) if rt_cpu > 0 else None,
                             "runtime_cpu_ms_per_frame_answered": round(1e3 * rt_cpu / max(1, len(win)), 2),
                             "loadavg_1min": round(os.getloadavg()[0], 2)})
                r = rows[-1]
                print(f"  {runtimes} runtime(s), {load} shards x {objects} objects at 10 Hz: answered {r['frames_answered_per_s']} of "
                      f"{r['frames_sent_per_s']} frames/s, model share {r['model_share']:.2f}, runtime CPU/s "
                      f"{r['runtime_cpu_per_s']}, bench CPU/s {r['bench_process_cpu_per_s']}, other jobs CPU/s "
                      f"{r['other_jobs_cpu_per_s']}, "
                      f"{r['frames_per_runtime_cpu_s']} frames per runtime CPU-s, load {r['loadavg_1min']}",
                      flush=True)
            traffic.stop()
        finally:
            for rt in rts:
                rt.kill()
            answers.close()
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--kills", type=int, default=5, help="SIGKILLs of the active runtime (default: %(default)s)")
    p.add_argument("--seconds", type=float, default=15.0, help="throughput window per load (default: %(default)s)")
    p.add_argument("--objects", type=int, default=64, help="objects per frame (default: %(default)s)")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT, help="JSON results (default: %(default)s)")
    p.add_argument("--quick", action="store_true", help="2 kills, 5 s windows, 1 and 2 runtimes; no JSON written")
    args = p.parse_args(argv)
    kills, seconds, counts = (2, 5.0, [1, 2]) if args.quick else (args.kills, args.seconds, [1, 2, 4])
    t_start = time.time()
    result: dict = {"kind": "failover", "command": "python benchmarks/bench_failover.py",
                    "model": {"file": paths.RUNTIME_ONNX.name, "sha256": paths.file_sha256(paths.RUNTIME_ONNX)},
                    "machine": {"cpus": os.cpu_count(), "loadavg_at_start": [round(x, 2) for x in os.getloadavg()]},
                    "settings": {"objects": args.objects, "loop": "live defaults (answer newest, deadline 100 ms)",
                                 "warm_s": WARM_S}}
    print(f"model {result['model']['file']} sha256 {result['model']['sha256']}", flush=True)
    print(f"1. takeover after SIGKILL of the active runtime ({kills} kills, {args.objects} objects, 10 Hz)", flush=True)
    result["takeover"] = takeovers(kills, args.objects)
    t = result["takeover"]
    print(f"   takeover s median {t['claim_s']['median']:.3f} max {t['claim_s']['max']:.3f}; first answer s median "
          f"{t['first_answer_s']['median']:.3f} max {t['first_answer_s']['max']:.3f}; unanswered per kill median "
          f"{t['unanswered_per_kill']['median']} max {t['unanswered_per_kill']['max']}", flush=True)
    print("2. router SIGKILLed and restarted during a takeover", flush=True)
    result["router_restart_in_takeover"] = r = router_restart(args.objects)
    print(f"   unanswered {r['unanswered']}, answered twice {r['answered_twice']}, active tokens at the end "
          f"{len(r['active_tokens_at_end'])}, first answer {r['first_answer_after_router_up_s']} s after the router "
          f"was up", flush=True)
    print(f"3. throughput, 4 then 16 shards x {args.objects} objects at 10 Hz", flush=True)
    result["throughput"] = [row for n in counts for row in throughput(args.objects, seconds, n, [4, 16])]
    result["machine"]["loadavg_at_end"] = [round(x, 2) for x in os.getloadavg()]
    result["wall_s"] = round(time.time() - t_start, 1)
    print(f"wall {result['wall_s']} s", flush=True)
    if not args.quick:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=1) + "\n")
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
