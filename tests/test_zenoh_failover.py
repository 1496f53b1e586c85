"""Shards and failover of `hit-edge run` processes over loopback Zenoh (edge/failover.py,
docs/scale-out.md), with real processes: a track publisher, runtimes, a subscriber.

- failover: an active and a standby runtime of one shard; the active is SIGKILLed mid-stream;
  the standby takes over (its log says so), at most ``MAX_UNANSWERED`` frames of the shard go
  unanswered, every answer carries the ids of its frame, nothing is answered twice outside
  the takeover window, and the first answers after the takeover come from the model (the
  standby's track buffers were warm).
- sharding: two shards, two runtimes; each receives and answers only its own shard.
- router restart during a takeover: the active runtime is SIGKILLed, then the router is
  SIGKILLed and restarted while the standby takes over, and the killed runtime is restarted
  (as a supervisor would); the system converges to exactly one active token and the last
  frames are each answered exactly once.

The router is embedded in the test process on a free port (a router process for the restart
test); every process is a Zenoh client of it (multicast scouting off: ``ZenohConfig``).
The runtimes answer every frame (``loop.answer="every"``) so the counts are exact. Times
(kill -> first answer of the successor) are printed, not asserted (DEVELOPERS.md: speed
figures live in benchmarks/bench_failover.py). Every process has a deadline and is killed on
exit.
"""
from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import textwrap
import threading
import time

import pytest

from hit import paths
from reliability.soak import SyntheticTraffic
from transports.zenoh_io import EmbeddedRouter, ZenohConfig, open_session, pick_free_port

OBJECTS = 16                 # per frame
RATE_HZ = 10.0
MAX_UNANSWERED = 5           # frames of the shard unanswered across a takeover
WINDOW = 8                   # frames either side of the kill where a duplicate answer may occur
PROC_DEADLINE_S = 80.0       # no child outlives this

# Publisher: one SyntheticTraffic per "shard:source" (seed = its index), each frame put on
# hit/tracks/<shard>/<source>; waits for a subscriber per key, prints "sent <seq> <unix>"
# after each round of frames, then one JSON line.
PUBLISHER = textwrap.dedent("""
    import json, sys, time
    from reliability.soak import SyntheticTraffic
    from transports.zenoh_io import ZenohConfig, ZenohSink, open_session, shard_tracks_prefix
    endpoint, spec, n, rate, objects = sys.argv[1], sys.argv[2], int(sys.argv[3]), float(sys.argv[4]), int(sys.argv[5])
    pairs = [p.split(":") for p in spec.split(",")]
    cfg = ZenohConfig(mode="client", connect=(endpoint,), listen=())
    with open_session(cfg) as session:
        sinks = [ZenohSink(ZenohConfig(mode="client", connect=(endpoint,), listen=(),
                                       tracks_prefix=shard_tracks_prefix(shard)), session=session).open()
                 for shard, _ in pairs]
        traffic = [SyntheticTraffic(objects, seed=k, source=src) for k, (_, src) in enumerate(pairs)]
        firsts = [t.frame() for t in traffic]
        for s, f in zip(sinks, firsts):
            if not s.wait_for_subscribers(s.key_for(f), 30.0):
                print(json.dumps({"error": f"no subscriber on {s.key_for(f)}"}), flush=True)
                sys.exit(1)
        t0 = time.monotonic()
        for i in range(n):
            time.sleep(max(0.0, t0 + i / rate - time.monotonic()))
            for s, t, f0 in zip(sinks, traffic, firsts):
                s.send(f0 if i == 0 else t.frame())
            print(f"sent {i} {time.time():.6f}", flush=True)
        time.sleep(0.3)
        print(json.dumps({"sent": n, "dropped": [dict(s.dropped) for s in sinks]}), flush=True)
        for s in sinks:
            s.close()
""")

# Subscriber: every prediction frame on hit/predictions/** with its key and receive time
# (unix s); prints "ready", and one JSON document when its stdin closes.
SUBSCRIBER = textwrap.dedent("""
    import json, sys, threading, time
    from transports import wire
    from transports.frames import PredictionFrame
    from transports.zenoh_io import ZenohConfig, open_session
    lock, got = threading.Lock(), []
    def on_sample(s):
        at = time.time()
        f = wire.decode(s.payload.to_bytes())
        if isinstance(f, PredictionFrame):
            with lock:
                got.append({"key": str(s.key_expr), "source": f.source, "seq": f.seq, "at": at,
                            "ids": sorted(f.track_id.tolist()), "cv": int(f.cv_fallback.sum())})
    with open_session(ZenohConfig(mode="client", connect=(sys.argv[1],), listen=())) as session:
        sub = session.declare_subscriber("hit/predictions/**", on_sample)
        print("ready", flush=True)
        sys.stdin.read()
        time.sleep(0.2)
        sub.undeclare()
    with lock:
        print(json.dumps(got), flush=True)
""")

ROUTER = "import sys; from reliability.faults import serve_router; serve_router(int(sys.argv[1]))"


class Child:
    """A child process whose stdout and stderr lines are collected by threads (with their
    receive times); killed by ``kill()`` / ``end()`` and never left running past
    ``PROC_DEADLINE_S`` (a timer kills it)."""

    def __init__(self, argv: list[str], name: str):
        self.name = name
        self.proc = subprocess.Popen(argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     text=True, cwd=paths.REPO_ROOT)
        self.out: list[str] = []
        self.err: list[str] = []
        self._cond = threading.Condition()
        for stream, lines in ((self.proc.stdout, self.out), (self.proc.stderr, self.err)):
            threading.Thread(target=self._read, args=(stream, lines), daemon=True).start()
        self._timer = threading.Timer(PROC_DEADLINE_S, self.kill)
        self._timer.daemon = True
        self._timer.start()

    def _read(self, stream, lines: list[str]) -> None:
        for line in stream:
            with self._cond:
                lines.append(line.rstrip("\n"))
                self._cond.notify_all()
        with self._cond:
            self._cond.notify_all()

    def wait_line(self, pattern: str, timeout_s: float, stream: str = "err", start: int = 0) -> re.Match:
        """The first line (from index ``start``) of stderr/stdout matching ``pattern``; fails the
        test with the process's output if none comes within ``timeout_s``."""
        lines = self.err if stream == "err" else self.out
        rx = re.compile(pattern)
        deadline = time.monotonic() + timeout_s
        with self._cond:
            i = start
            while True:
                while i < len(lines):
                    m = rx.search(lines[i])
                    if m:
                        return m
                    i += 1
                left = deadline - time.monotonic()
                if left <= 0 or (self.proc.poll() is not None and i >= len(lines)):
                    break
                self._cond.wait(min(left, 0.2))
        pytest.fail(f"{self.name}: no line matching {pattern!r} within {timeout_s} s; rc {self.proc.poll()}\n"
                    + "\n".join((self.err + self.out)[-40:]))

    def close_stdin(self) -> None:
        try:
            self.proc.stdin.close()
        except OSError:
            pass

    def wait(self, timeout_s: float) -> int:
        try:
            return self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.kill()
            pytest.fail(f"{self.name} did not end within {timeout_s} s:\n" + "\n".join(self.err[-30:]))

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait(5)

    def end(self) -> None:
        self._timer.cancel()
        self.close_stdin()
        self.kill()


@pytest.fixture()
def edge_config(tmp_path):
    """The runtimes' --config: every frame answered (exact counts), a loose deadline."""
    cfg = tmp_path / "edge.json"
    cfg.write_text(json.dumps({"loop": {"answer": "every", "deadline_ms": 1000.0}}))
    return cfg


def runtime(cfg, endpoint: str, shards: list[str], role: str, name: str, *extra: str) -> Child:
    argv = [sys.executable, "-m", "hit.cli", "run", "--source", "zenoh", "--sink", "zenoh", "--connect", endpoint,
            "--config", str(cfg), "--model", str(paths.RUNTIME_ONNX), "--role", role, "--idle-timeout", "3",
            "--no-diagnostics", *extra]
    for s in shards:
        argv += ["--shard", s]
    return Child(argv, name)


def publisher(endpoint: str, spec: str, n: int) -> Child:
    return Child([sys.executable, "-c", PUBLISHER, endpoint, spec, str(n), str(RATE_HZ), str(OBJECTS)], "publisher")


def subscriber(endpoint: str) -> Child:
    sub = Child([sys.executable, "-c", SUBSCRIBER, endpoint], "subscriber")
    sub.wait_line(r"^ready$", 30.0, stream="out")
    return sub


def collected(sub: Child) -> list[dict]:
    """Close the subscriber's stdin and read its JSON document."""
    sub.close_stdin()
    assert sub.wait(20.0) == 0, "\n".join(sub.err[-20:])
    return json.loads(sub.out[-1])


def expected_ids(n: int, seed: int, source: str) -> list[list[int]]:
    """The sorted track ids of frames 0..n-1 of the publisher's SyntheticTraffic."""
    t = SyntheticTraffic(OBJECTS, seed=seed, source=source)
    return [sorted(t.frame().tracks.track_id.tolist()) for _ in range(n)]


ROLE_LINE = r"role: none -> (active|standby)"


def _check_answers(got: list[dict], key: str, ids: list[list[int]]) -> dict[int, int]:
    """Each answer on ``key`` carries its frame's ids; returns seq -> times answered."""
    times: dict[int, int] = {}
    for p in got:
        assert p["key"] == key, p["key"]
        assert p["ids"] == ids[p["seq"]], f"seq {p['seq']}: ids differ from the frame's"
        times[p["seq"]] = times.get(p["seq"], 0) + 1
    return times


def test_standby_takes_over_when_the_active_runtime_is_killed(edge_config):
    n, kill_at, shard, source = 90, 45, "s1", "cam1"
    procs: list[Child] = []
    with EmbeddedRouter(pick_free_port()) as router:
        ep = router.endpoint
        try:
            sub = subscriber(ep)
            procs.append(sub)
            # the standby claims an unheld shard only after 60 s: the roles cannot swap at start
            active = runtime(edge_config, ep, [shard], "active", "active")
            standby = runtime(edge_config, ep, [shard], "standby", "standby", "--standby-claim-delay", "60")
            procs += [active, standby]
            assert active.wait_line(ROLE_LINE, 60.0).group(1) == "active"
            assert standby.wait_line(ROLE_LINE, 60.0).group(1) == "standby"
            pub = publisher(ep, f"{shard}:{source}", n)
            procs.append(pub)
            pub.wait_line(rf"^sent {kill_at} ", 60.0, stream="out")
            t_kill = time.time()
            active.kill()
            taken = standby.wait_line(r"role: standby -> active \(active token of shard s1 gone\).*unix time "
                                      r"([0-9.]+)", 10.0)
            assert pub.wait(30.0) == 0, "\n".join(pub.err[-20:])
            assert standby.wait(20.0) == 0, "\n".join(standby.err[-30:])
            got = collected(sub)
        finally:
            for p in procs:
                p.end()
    times = _check_answers(got, f"hit/predictions/{shard}/{source}", expected_ids(n, 0, source))
    unanswered = sorted(set(range(n)) - set(times))
    twice = sorted(s for s, k in times.items() if k > 1)
    after = [p for p in got if p["at"] > float(taken.group(1))]
    first_after = min(after, key=lambda p: p["at"])
    print(f"\nfailover: takeover {float(taken.group(1)) - t_kill:.3f} s after the kill, first answer of the "
          f"standby {first_after['at'] - t_kill:.3f} s after it (seq {first_after['seq']}); unanswered {unanswered}; "
          f"answered twice {twice}")
    assert len(unanswered) <= MAX_UNANSWERED, unanswered
    assert all(abs(s - kill_at) <= WINDOW for s in unanswered + twice), (unanswered, twice)
    assert max(times) == n - 1                           # the standby answered to the end
    # warm buffers: the successor's first answer is the model's for most objects
    assert first_after["cv"] < OBJECTS // 2, first_after
    summary = "\n".join(standby.err)
    assert "takeovers 1" in summary and "role change: shard s1 standby -> active" in summary, summary


def test_shards_each_runtime_answers_only_its_own(edge_config):
    """Three shards, two runtimes: "east" alone, "west" + "north" in one process. Each runtime
    receives and answers only its shards; the two shards of one process keep separate track
    buffers (their sources reuse the same track ids 0..15, so a shared buffer would restart
    tracks every frame and answer with constant velocity)."""
    n, warm = 60, 40           # the model needs 3.2 s of history: frames >= warm must be the model's
    procs: list[Child] = []
    with EmbeddedRouter(pick_free_port()) as router:
        ep = router.endpoint
        try:
            sub = subscriber(ep)
            procs.append(sub)
            east = runtime(edge_config, ep, ["east"], "active", "east")
            west_north = runtime(edge_config, ep, ["west", "north"], "active", "west+north")
            procs += [east, west_north]
            for rt, shards in ((east, ["east"]), (west_north, ["west", "north"])):
                for shard in shards:
                    rt.wait_line(rf"role: none -> active \(.*\); shard {shard},", 60.0)
            pub = publisher(ep, "east:radar-e,west:radar-w,north:radar-n", n)
            procs.append(pub)
            assert pub.wait(40.0) == 0, "\n".join(pub.err[-20:])
            assert east.wait(20.0) == 0 and west_north.wait(20.0) == 0
            got = collected(sub)
        finally:
            for p in procs:
                p.end()
    # each received only its own shards' frames
    assert any(f"answered {n} of {n} frames" in line for line in east.err), "\n".join(east.err[-20:])
    assert any(f"answered {2 * n} of {2 * n} frames" in line for line in west_north.err), \
        "\n".join(west_north.err[-20:])
    keys = [("east", "radar-e"), ("west", "radar-w"), ("north", "radar-n")]
    by_key: dict[str, list[dict]] = {}
    for p in got:
        by_key.setdefault(p["key"], []).append(p)
    assert sorted(by_key) == sorted(f"hit/predictions/{s}/{src}" for s, src in keys)
    for k, (shard, source) in enumerate(keys):
        key = f"hit/predictions/{shard}/{source}"
        times = _check_answers(by_key[key], key, expected_ids(n, k, source))
        assert times == {s: 1 for s in range(n)}
        late = [p for p in by_key[key] if p["seq"] >= warm]
        assert sum(p["cv"] for p in late) < 0.5 * OBJECTS * len(late), (shard, [p["cv"] for p in late])


def test_router_restart_during_a_takeover_converges_to_one_active_runtime(edge_config):
    n, kill_at, shard, source = 150, 40, "s2", "cam2"
    port = pick_free_port()
    ep = f"tcp/127.0.0.1:{port}"
    procs: list[Child] = []
    try:
        router = Child([sys.executable, "-c", ROUTER, str(port)], "router")
        procs.append(router)
        router.wait_line(r"^ready$", 30.0, stream="out")
        sub = subscriber(ep)
        procs.append(sub)
        a = runtime(edge_config, ep, [shard], "active", "a")
        b = runtime(edge_config, ep, [shard], "standby", "b", "--standby-claim-delay", "1")
        procs += [a, b]
        roles = {rt.name: rt.wait_line(ROLE_LINE, 60.0).group(1) for rt in (a, b)}
        # whichever came up active (the standby may have claimed the shard first) is killed
        victim = a if roles["a"] == "active" else b
        successor = b if victim is a else a
        pub = publisher(ep, f"{shard}:{source}", n)
        procs.append(pub)
        pub.wait_line(rf"^sent {kill_at} ", 60.0, stream="out")
        victim.kill()
        time.sleep(0.05)                                  # inside the takeover window
        router.kill()
        time.sleep(1.0)
        router = Child([sys.executable, "-c", ROUTER, str(port)], "router")
        procs.append(router)
        router.wait_line(r"^ready$", 30.0, stream="out")
        restarted = runtime(edge_config, ep, [shard], "active", "restarted")
        procs.append(restarted)
        assert pub.wait(60.0) == 0, "\n".join(pub.err[-20:])
        with open_session(ZenohConfig(mode="client", connect=(ep,), listen=())) as session:
            tokens = {str(r.ok.key_expr) for r in session.liveliness().get(f"hit/runtime/{shard}/active/*",
                                                                          timeout=2.0) if r.ok is not None}
        assert successor.wait(20.0) == 0 and restarted.wait(20.0) == 0
        got = collected(sub)
    finally:
        for p in procs:
            p.end()
    times = _check_answers(got, f"hit/predictions/{shard}/{source}", expected_ids(n, 0, source))
    unanswered = sorted(set(range(n)) - set(times))
    twice = sorted(s for s, k in times.items() if k > 1)
    lost_at_pub = json.loads(pub.out[-1])["dropped"]
    print(f"\nrouter restart in a takeover: unanswered {len(unanswered)} frames {unanswered}; answered twice {twice}; "
          f"publisher sends while unlinked {lost_at_pub}; active tokens at the end {sorted(tokens)}")
    for rt in (victim, successor, restarted):
        print(f"  {rt.name}: " + " | ".join(line for line in rt.err if "role" in line))
    assert len(tokens) == 1, tokens                        # exactly one active runtime
    assert all(times.get(s) == 1 for s in range(n - 30, n)), {s: times.get(s) for s in range(n - 30, n)}
    lines = "\n".join(successor.err + restarted.err)
    assert "-> active" in lines


def _wait_for(cond, timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.01)
    return bool(cond())


def test_two_active_tokens_the_smaller_zid_stays_and_a_gone_token_is_taken_over():
    """In one process: a runtime's ShardRoles against tokens declared by hand from another
    session -- the largest zid ("f" * 32) does not make it yield, the smallest ("0") does; it
    takes the shard again only when no active token is left."""
    from edge.failover import FailoverConfig, ShardRoles

    with EmbeddedRouter(pick_free_port()) as router:
        cfg = router.client_config()
        with open_session(cfg) as mine, open_session(cfg) as other:
            roles = ShardRoles(mine, FailoverConfig(("s",), settle_s=0.1)).start()
            try:
                assert roles.is_active("s")
                big = other.liveliness().declare_token("hit/runtime/s/active/" + "f" * 32)
                assert _wait_for(lambda: roles.shards["s"].others == {"f" * 32})
                time.sleep(0.2)
                assert roles.is_active("s")                       # its zid is smaller: it stays
                small = other.liveliness().declare_token("hit/runtime/s/active/0")
                assert _wait_for(lambda: not roles.is_active("s"))
                assert "also held by zid 0" in roles.changes[-1].reason
                small.undeclare()
                assert _wait_for(lambda: roles.shards["s"].others == {"f" * 32})
                time.sleep(0.2)
                assert not roles.is_active("s")                   # still held (by "f" * 32)
                big.undeclare()
                assert _wait_for(lambda: roles.is_active("s"))
                assert roles.changes[-1].reason == "active token of shard s gone"
                assert roles.counts["takeovers"] == 1 and roles.counts["role changes"] == 2
            finally:
                roles.close()
            assert not roles.is_active("s")


def test_shard_names_are_checked():
    from edge.failover import FailoverConfig
    from hit.errors import ConfigError

    for bad_shards in ((), ("a/b",), ("x*",), ("a", "a")):
        with pytest.raises(ConfigError, match="shards"):
            FailoverConfig(bad_shards)
    with pytest.raises(ConfigError, match="shards"):
        ZenohConfig(shards=("east", "we st"))
    out = subprocess.run([sys.executable, "-m", "hit.cli", "run", "--source", "zenoh", "--sink", "zenoh",
                          "--shard", "a/b", "--cv"], capture_output=True, text=True, cwd=paths.REPO_ROOT, timeout=60)
    assert out.returncode == 1 and "one key chunk" in out.stderr, out.stderr
    out = subprocess.run([sys.executable, "-m", "hit.cli", "run", "--source", "replay:x.npz", "--sink", "stdout",
                          "--role", "standby", "--cv"], capture_output=True, text=True, cwd=paths.REPO_ROOT,
                         timeout=60)
    assert out.returncode == 1 and "--role standby needs --shard" in out.stderr, out.stderr
