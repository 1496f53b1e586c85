"""Soak run: many frames of synthetic highway traffic through the full loop, at the real
10 Hz pace or accelerated.

``hit-edge soak --frames 36000 --objects 64 --pace real`` (one hour of wall time) pushes
frames through ``EdgeRuntime`` + ``StreamingLoop`` over the in-process transport
(``transports.inproc``: a producer thread -> ``InprocSource`` -> loop -> ``InprocSink`` -> a
consumer thread), by default with the runtime's default model (``hit.paths.RUNTIME_ONNX``, the
scene-level int8 file: its path through ``TrackBuffers.agent_history`` and the scene inputs is
what is soaked). ``--pace real`` sends frame i at ``t0 + 0.1 s * i`` of wall time, as a sensor
does; ``--pace fast`` (accelerated) sends the next frame as soon as the channel has room, so
frames queue and the loop never idles. Either way it checks what a long run must hold:

- no crash (the loop's and its threads' exceptions are re-raised);
- every frame answered: the consumer marks each answered ``seq``; ``frames_lost`` =
  frames sent - distinct frames answered (must be 0); nothing is dropped on the way
  (``answer="every"``, ``publish_full="wait"``, the producer waits for room instead of
  letting the bounded channel drop);
- memory: RSS (``VmRSS`` of ``/proc/self/status``) sampled every ``rss_every`` frames;
  growth = RSS at the end - RSS at the end of warm-up (``warmup_frames``), in MB
  (1 MB = 2**20 bytes); the max after warm-up and a least-squares slope (MB per hour of
  10 Hz input) are reported too;
- deadlines: the loop's deadline misses (processing time over ``loop.deadline_ms``, 100 ms),
  each listed with its frame, its processing time and the host's steal (``/proc/stat``) in
  the RSS sample interval around it, so a miss can be told apart from the hypervisor taking
  the CPU away; the loop's processing-time and the end-to-end (producer put -> consumer got)
  latency percentiles;
- the conditions: the model file and its sha256, the process's nice value and the host's
  load average at the start and the end (a soak on a shared host says what else ran).

Traffic (``SyntheticTraffic``): ``objects`` vehicles on 4 lanes (3.5 m) in a road frame
(x lateral, y along the road, metres), 22-30 m/s, seen from an ego moving at 26 m/s
within ``[-80, 120]`` m of it; a vehicle leaving that window is replaced at the other end by
a new id (id churn, as a radar's object list has); every vehicle changes lane now and then
(a 4 s cosine profile). Always exactly ``objects`` per frame, 10 Hz timestamps.

The result is a JSON-able dict (``run_soak``); the command writes it to
``docs/reliability/soak.json`` (``--out``), which ``hit-edge reliability-table`` reads.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import threading
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from edge.budget.cpulimits import host_cpu_ticks
from hit.config_checks import bad, check_fields, checked
from hit.errors import HitEdgeError
from hit.paths import RUNTIME_ONNX, file_sha256

DEFAULT_OUT = Path("docs") / "reliability" / "soak.json"   # relative to the working directory
FRAME_DT = 0.1          # s, 10 Hz input
MAX_MISSES_LISTED = 200  # deadline misses listed one by one in the result (all are counted)
MB = float(2 ** 20)
TICKS_PER_S = float(os.sysconf("SC_CLK_TCK"))   # /proc/stat's unit (USER_HZ)


def rss_bytes() -> int:
    """This process's resident set size, bytes (``VmRSS`` of ``/proc/self/status``)."""
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) * 1024
    except OSError as exc:
        raise HitEdgeError(f"cannot read /proc/self/status for the RSS: {exc}") from exc
    raise HitEdgeError("/proc/self/status has no VmRSS line")


@dataclass(frozen=True)
class SoakConfig:
    """One soak run.

    frames: frames sent (10 Hz timestamps); objects: vehicles per frame; predictor: "onnx"
    (``onnx_path``, default the runtime default ``hit.paths.RUNTIME_ONNX``) or "cv"; pace:
    "real" (one frame per 0.1 s of wall time) or "fast" (accelerated); threads: ONNX Runtime
    intra-op threads (and 1 numba featurizer thread); max_targets: objects answered per
    frame (None: all ``objects``); warmup_frames: frames before the RSS baseline;
    rss_every: frames between RSS samples; keep_diagnostics: diagnostics the loop keeps
    (a live node would keep few; ``StreamingLoop``'s default is 1,000, this one's too);
    seed: traffic seed.
    """

    frames: int = checked(36_000, integer=True, ge=1)
    objects: int = checked(64, integer=True, ge=1, le=160)  # <= 160: budget.max_objects
    predictor: str = checked("onnx", choices=("onnx", "cv"))
    onnx_path: str | None = None
    pace: str = checked("fast", choices=("fast", "real"))
    threads: int = checked(1, integer=True, ge=1)
    max_targets: int | None = checked(None, integer=True, ge=1, optional=True)
    warmup_frames: int = checked(2000, integer=True, ge=0)
    rss_every: int = checked(50, integer=True, ge=1)
    keep_diagnostics: int = checked(1000, integer=True, ge=1)
    seed: int = 0

    def __post_init__(self) -> None:
        check_fields(self)
        if self.max_targets is not None and self.max_targets > self.objects:
            bad(self, "max_targets", f"must be <= objects = {self.objects}")
        if self.warmup_frames >= self.frames:
            bad(self, "warmup_frames", f"must be < frames = {self.frames}")


class SyntheticTraffic:
    """Frames of ``n`` vehicles (see the module docstring); ``frame(i)`` for i = 0, 1, ...
    in order (the state advances by one 0.1 s step per call)."""

    LANES, LANE_W, EGO_V = 4, 3.5, 26.0
    BACK, FRONT = -80.0, 120.0
    LC_S = 4.0          # lane change duration, s

    def __init__(self, n: int, seed: int = 0, source: str = "soak"):
        self.n, self.source = n, source
        self.rng = np.random.default_rng(seed)
        self.next_id = 0
        self.ids = np.zeros(n, np.int64)
        self.lane = np.zeros(n, np.int64)
        self.y = np.zeros(n)
        self.v = np.zeros(n)
        self.lc_from = np.zeros(n)        # lateral position at the start of a lane change
        self.lc_to = np.zeros(n)
        self.lc_t = np.full(n, np.inf)    # time into the lane change, s (inf: none)
        self.t = 1000.0
        self.i = 0
        for k in range(n):
            self._spawn(k, self.rng.uniform(self.BACK, self.FRONT))

    def _spawn(self, k: int, rel_y: float) -> None:
        self.ids[k] = self.next_id
        self.next_id += 1
        self.lane[k] = self.rng.integers(self.LANES)
        self.y[k] = self.EGO_V * (self.t - 1000.0) + rel_y
        self.v[k] = self.rng.uniform(22.0, 30.0)
        self.lc_t[k] = np.inf
        self.lc_from[k] = self.lc_to[k] = (self.lane[k] + 0.5) * self.LANE_W

    def _lateral(self) -> tuple[np.ndarray, np.ndarray]:
        """x (m) and vx (m/s) of every vehicle now."""
        x = np.where(np.isfinite(self.lc_t), 0.0, self.lc_to)
        vx = np.zeros(self.n)
        on = np.isfinite(self.lc_t)
        if on.any():
            s = np.clip(self.lc_t[on] / self.LC_S, 0.0, 1.0)
            d = self.lc_to[on] - self.lc_from[on]
            x[on] = self.lc_from[on] + d * 0.5 * (1 - np.cos(np.pi * s))
            vx[on] = d * 0.5 * np.pi / self.LC_S * np.sin(np.pi * s)
        return x, vx

    def frame(self):
        """The next ``TrackFrame`` (seq = frame index, t = 1000 s + 0.1 s * index)."""
        from transports.frames import TrackFrame

        x, vx = self._lateral()
        f = TrackFrame.from_rows(self.source, self.t, self.i, track_id=self.ids.copy(), x=x, y=self.y.copy(),
                                 vx=vx, vy=self.v.copy(), length=np.full(self.n, 4.5), width=np.full(self.n, 1.8),
                                 cls=np.ones(self.n, np.int16), lane=self.lane.astype(np.int16))
        self._advance()
        return f

    def _advance(self) -> None:
        rng, dt = self.rng, FRAME_DT
        self.t += dt
        self.i += 1
        self.y += self.v * dt
        self.v = np.clip(self.v + rng.normal(0.0, 0.05, self.n), 18.0, 33.0)
        on = np.isfinite(self.lc_t)
        self.lc_t[on] += dt
        done = on & (self.lc_t >= self.LC_S)
        self.lc_t[done] = np.inf
        start = ~on & (rng.random(self.n) < dt / 30.0)          # about one lane change per 30 s
        for k in np.nonzero(start)[0].tolist():
            new = self.lane[k] + (1 if rng.random() < 0.5 else -1)
            if 0 <= new < self.LANES:
                self.lc_from[k] = self.lc_to[k]
                self.lc_to[k] = (new + 0.5) * self.LANE_W
                self.lane[k] = new
                self.lc_t[k] = 0.0
        ego = self.EGO_V * (self.t - 1000.0)
        rel = self.y - ego
        for k in np.nonzero(rel > self.FRONT)[0].tolist():
            self._spawn(k, self.BACK + rng.uniform(0.0, 5.0))
        for k in np.nonzero(rel < self.BACK)[0].tolist():
            self._spawn(k, self.FRONT - rng.uniform(0.0, 5.0))


def _edge_config(cfg: SoakConfig):
    from edge.config import BudgetConfig, EdgeConfig, LoopConfig, ModelConfig

    if cfg.predictor == "onnx":
        path = Path(cfg.onnx_path) if cfg.onnx_path else RUNTIME_ONNX
        model = ModelConfig(kind="onnx", onnx_path=str(path), intra_op_threads=cfg.threads, inter_op_threads=1)
    else:
        model = ModelConfig(kind="cv")
    budget = BudgetConfig(max_targets=cfg.max_targets or cfg.objects)
    loop = LoopConfig(node="hit-edge-soak", answer="every", publish_full="wait", featurizer_threads=1,
                      deadline_ms=100.0, warmup=True)
    return EdgeConfig(budget=budget, model=model, loop=loop)


def rss_figures(frames: list[int], rss_mb: list[float], warmup_frames: int) -> dict:
    """The soak's RSS figures (MB) from its samples: ``frames`` (n,) answers done at each sample,
    ``rss_mb`` (n,) RSS then. Growth is measured from the first sample at or after
    ``warmup_frames`` (the last sample if none); the slope is the least-squares MB per hour of
    input (10 Hz frames), nan with fewer than 3 samples after warm-up."""
    fr, mb = np.array(frames), np.array(rss_mb)
    after = fr >= warmup_frames
    base = float(mb[after][0]) if after.any() else float(mb[-1])
    slope = float("nan")
    if after.sum() >= 3:
        slope = float(np.polyfit(fr[after] * FRAME_DT / 3600.0, mb[after], 1)[0])     # MB per hour of input
    return {"warmup_frames": warmup_frames, "at_warmup": round(base, 2),
            "final": round(float(mb[-1]), 2), "max_after_warmup": round(float(mb[after].max()), 2),
            "growth": round(float(mb[-1]) - base, 2),
            "max_growth": round(float(mb[after].max()) - base, 2),
            "slope_mb_per_hour": round(slope, 3),
            "samples": [[int(a), round(float(b), 2)] for a, b in zip(fr, mb)]}


def run_soak(cfg: SoakConfig, progress: bool = True) -> dict:
    """Run one soak (module docstring); returns its figures as a JSON-able dict. Raises
    whatever the loop raised (a crash is a failed soak, not a figure)."""
    from edge.loop import StreamingLoop
    from edge.runtime import EdgeRuntime
    from transports.frames import PredictionFrame
    from transports.inproc import InprocChannel, InprocSink, InprocSource

    ecfg = _edge_config(cfg)
    runtime = EdgeRuntime(ecfg)
    traffic = SyntheticTraffic(cfg.objects, cfg.seed)
    tracks_in, answers_out = InprocChannel(64), InprocChannel(4096)
    answered = np.zeros(cfg.frames, bool)
    dup = [0]
    lat = np.full(cfg.frames, np.nan)
    sent_at = np.full(cfg.frames, np.nan)        # perf_counter s when the producer put frame seq
    got_at = np.full(cfg.frames, np.nan)         # perf_counter s when the consumer got its answer
    rss_frames: list[int] = []
    rss_mb: list[float] = []
    steal_ticks: list[int] = []                  # host /proc/stat steal at each RSS sample, ticks
    misses: list[dict] = []
    stop = threading.Event()
    producer_error: list[BaseException] = []

    def produce() -> None:
        try:
            t_first = time.perf_counter()
            for i in range(cfg.frames):
                if cfg.pace == "real":               # frame i at t_first + 0.1 s * i, as a sensor sends
                    if stop.wait(max(0.0, t_first + i * FRAME_DT - time.perf_counter())):
                        return
                while len(tracks_in) >= 32:          # wait for room: the bounded channel never drops here
                    if stop.wait(0.0005):
                        return
                frame = traffic.frame()
                sent_at[i] = time.perf_counter()
                tracks_in.put(frame)
        except BaseException as exc:  # re-raised below
            producer_error.append(exc)

    def consume() -> None:
        while True:
            item = answers_out.get(0.2)
            if item is None:
                if stop.is_set() and not len(answers_out):
                    return
                continue
            if isinstance(item, PredictionFrame):
                if answered[item.seq]:
                    dup[0] += 1
                answered[item.seq] = True
                got_at[item.seq] = time.perf_counter()

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.frames, unit="frame", desc=f"soak {cfg.objects} objects ({cfg.predictor})",
                   mininterval=2.0)
    n_done = [0]

    deadline_ms = ecfg.loop.deadline_ms

    def on_answer(pred, diag) -> None:
        i = n_done[0]
        lat[i] = diag.processing_time_ms
        n_done[0] = i + 1
        if diag.processing_time_ms > deadline_ms and len(misses) < MAX_MISSES_LISTED:
            misses.append({"seq": int(pred.seq), "answer": i, "processing_ms": round(diag.processing_time_ms, 2)})
        if i % cfg.rss_every == 0 or i + 1 == cfg.frames:
            rss_frames.append(i + 1)
            rss_mb.append(rss_bytes() / MB)
            steal_ticks.append(host_cpu_ticks()["steal"])
        if bar is not None:
            bar.update(1)

    if ecfg.loop.warmup:
        runtime.warmup()         # before the first frame is sent: its latency never includes the JIT
    load_start = os.getloadavg()
    t0 = time.perf_counter()
    prod = threading.Thread(target=produce, name="soak-producer", daemon=True)
    cons = threading.Thread(target=consume, name="soak-consumer", daemon=True)
    try:
        with InprocSource(tracks_in, name="soak-in") as source, InprocSink(answers_out, name="soak-out") as sink:
            loop = StreamingLoop(source, sink, runtime, max_frames=cfg.frames, send_diagnostics=True,
                                 keep_diagnostics=cfg.keep_diagnostics, on_answer=on_answer)
            prod.start()
            cons.start()
            stats = loop.run()
    finally:
        stop.set()
        prod.join(10)
        cons.join(10)
        if bar is not None:
            bar.close()
    wall = time.perf_counter() - t0
    if producer_error:
        raise HitEdgeError(f"soak producer failed: {producer_error[0]!r}") from producer_error[0]

    n_answered = int(answered.sum())
    done = lat[~np.isnan(lat)]
    e2e = (got_at - sent_at)[answered] * 1000.0
    rt = runtime.stats
    model = ecfg.model.onnx_path
    return {
        "kind": "soak",
        "config": asdict(cfg),
        "pace": "real (10 Hz wall clock)" if cfg.pace == "real" else "accelerated (as fast as answered)",
        "model_file": Path(model).name if model else None,
        "model_sha256": file_sha256(Path(model)) if model else None,
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                    "omp_num_threads": os.environ.get("OMP_NUM_THREADS"), "nice": os.nice(0),
                    "loadavg_start": [round(v, 2) for v in load_start],
                    "loadavg_end": [round(v, 2) for v in os.getloadavg()]},
        "finished_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "wall_s": round(wall, 1),
        "frames_per_s": round(cfg.frames / wall, 2),
        "frames_sent": cfg.frames,
        "frames_answered": n_answered,
        "frames_answered_twice": dup[0],
        "frames_lost": cfg.frames - n_answered,
        "answers_dropped": int(stats["answers dropped: sink slow"] + sink.dropped.total()
                               + source.dropped.total()),
        "objects_received": int(stats["objects received"]),
        "objects_predicted": int(stats["objects predicted"]),
        "model_predictions": int(rt["model predictions"]),
        "cv_predictions": int(rt["cv predictions"]),
        "ids_used": int(traffic.next_id),
        "latency_ms": _percentiles(done),
        "e2e_latency_ms": _percentiles(e2e),
        "deadline_ms": deadline_ms,
        "deadline_misses": int(stats["deadline misses"]),
        "deadline_misses_listed": _with_steal(misses, rss_frames, steal_ticks),
        "host_steal_s": round((steal_ticks[-1] - steal_ticks[0]) / TICKS_PER_S, 2) if steal_ticks else None,
        "rss_mb": rss_figures(rss_frames, rss_mb, cfg.warmup_frames),
    }


def _percentiles(ms: np.ndarray) -> dict:
    """p50 / p99 / max of ``ms`` (milliseconds), rounded; None values when empty."""
    if not len(ms):
        return {"p50": None, "p99": None, "max": None}
    return {"p50": round(float(np.percentile(ms, 50)), 3), "p99": round(float(np.percentile(ms, 99)), 3),
            "max": round(float(ms.max()), 3)}


def _with_steal(misses: list[dict], sample_frames: list[int], steal_ticks: list[int]) -> list[dict]:
    """Each listed deadline miss with ``host_steal_ms``: the host's steal (``/proc/stat``, all
    CPUs) in the RSS sample interval that holds it (None past the last sample)."""
    out = []
    for m in misses:
        k = int(np.searchsorted(sample_frames, m["answer"] + 1))      # first sample at or after this answer
        steal = None
        if 0 < k < len(sample_frames):
            steal = round((steal_ticks[k] - steal_ticks[k - 1]) * 1000.0 / TICKS_PER_S, 1)
        out.append({**m, "host_steal_ms": steal})
    return out


def summary(res: dict) -> str:
    """One line of a soak result."""
    r = res["rss_mb"]
    c = res["config"]
    return (f"soak: {res['frames_answered']}/{res['frames_sent']} frames answered, {res['frames_lost']} lost, "
            f"{res['answers_dropped']} dropped; {c['objects']} objects, predictor {c['predictor']} "
            f"(model {res['model_predictions']}, cv {res['cv_predictions']} predictions); "
            f"{res['wall_s']} s wall, {res['pace']} ({res['frames_per_s']} frames/s); processing ms p50 "
            f"{res['latency_ms']['p50']} p99 {res['latency_ms']['p99']} max {res['latency_ms']['max']}; "
            f"{res['deadline_misses']} deadline misses (> {res['deadline_ms']:g} ms); host steal {res['host_steal_s']} s; RSS {r['at_warmup']} MB at frame {r['warmup_frames']} -> "
            f"{r['final']} MB (growth {r['growth']} MB, max {r['max_growth']} MB, "
            f"slope {r['slope_mb_per_hour']} MB/h)")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--frames", type=int, default=36_000, help="frames to send (10 Hz timestamps; 36000 = one hour)")
    p.add_argument("--objects", type=int, default=64, help="vehicles per frame (<= 160)")
    p.add_argument("--predictor", choices=("onnx", "cv"), default="onnx",
                   help="onnx: the model (default the runtime default, hit/weights/"
                        f"{RUNTIME_ONNX.name}); cv: constant velocity only")
    p.add_argument("--model", default=None, metavar="FILE.onnx",
                   help=f"ONNX model (default hit/weights/{RUNTIME_ONNX.name})")
    p.add_argument("--pace", choices=("fast", "real"), default="fast",
                   help="real: one frame per 0.1 s of wall time, as a sensor sends (36000 frames = one hour); "
                        "fast: accelerated, the next frame as soon as the loop has room (default)")
    p.add_argument("--threads", type=int, default=1, help="ONNX Runtime intra-op threads (default 1)")
    p.add_argument("--max-targets", type=int, default=None,
                   help="objects answered per frame (budget.max_targets; default all --objects)")
    p.add_argument("--warmup-frames", type=int, default=None,
                   help="frames before the RSS baseline (default min(2000, frames/10))")
    p.add_argument("--rss-every", type=int, default=50, help="frames between RSS samples")
    p.add_argument("--keep-diagnostics", type=int, default=1000, help="diagnostics the loop keeps in memory")
    p.add_argument("--seed", type=int, default=0, help="traffic seed")
    p.add_argument("--out", default=str(DEFAULT_OUT), help="result JSON (default docs/reliability/soak.json)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args) -> int:
    warm = args.warmup_frames if args.warmup_frames is not None else min(2000, args.frames // 10)
    cfg = SoakConfig(frames=args.frames, objects=args.objects, predictor=args.predictor, onnx_path=args.model,
                     pace=args.pace, threads=args.threads, max_targets=args.max_targets, warmup_frames=warm,
                     rss_every=args.rss_every, keep_diagnostics=args.keep_diagnostics, seed=args.seed)
    res = run_soak(cfg, progress=not args.no_progress)
    res["command"] = "hit-edge soak " + " ".join(
        f"--{k} {v}" for k, v in (("frames", cfg.frames), ("objects", cfg.objects), ("predictor", cfg.predictor),
                                   ("pace", cfg.pace), ("threads", cfg.threads)))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=1) + "\n")
    print(summary(res))
    print(f"written {out}")
    return 0 if res["frames_lost"] == 0 and res["answers_dropped"] == 0 and res["frames_answered_twice"] == 0 else 1
