"""`hit-edge demo`: the main job -- the streaming runtime live on loopback Zenoh, on real data.

    hit-edge demo [--start S] [--duration 90] [--speed 3] [--model FILE.onnx] [--out runs/demo] [--secure]

What runs (three processes on 127.0.0.1, multicast scouting off, every session but the
router in client mode):

1. this process: an embedded Zenoh router (``transports.zenoh_io.EmbeddedRouter``, a free
   port) and the *subscriber* (``edge.demo.watch``) on ``hit/tracks/**``,
   ``hit/predictions/**`` and ``hit/diagnostics/**``;
2. the *runtime*: ``hit-edge run --source zenoh --sink zenoh --connect ROUTER`` -- the same
   command and code path as a deployment, as its own process;
3. the *replay publisher*: ``python -m transports.publish CLIP --realtime --speed S``, which
   plays a clip of the real NGSIM US-101 extract shipped in ``data/`` (the clip is
   ``--duration`` s from ``--start`` s into the recording, written to ``OUT/clip.npz``) on
   ``hit/tracks/<source>`` at S times the recorded pace.

Which period. By default the clip is the recording's **temporal test period**: its time
range cut as ``hit-edge data windows`` cuts it (``hit.data.split.time_split_periods`` with
``WindowConfig``'s defaults: first 60 % train, next 15 % validation, last 25 % test, 8 s
guards), starting at the test period's first frame -- so the first prediction with a full
3 s history has its whole history inside the period, as the first test window does -- for
``--duration`` s, clipped to the period's end. Models trained on the recording's windows
never trained on it (shipped extract: 529-619 s of 0-700 s). A ``--start`` is replayed as
given; the summary line ``replayed`` says which periods the clip overlaps (``ReplayPeriod``),
e.g. that 420-510 s (the default before the time split) lies in the validation period.

Separate processes rather than threads: each has its own interpreter and GIL like separate
nodes of a vehicle, the runtime is exactly the deployed command, and everything crosses the
router as wire-format bytes.

A live status line shows frames, objects, latency and deadline misses. At the end: a
summary (frames published / answered, objects, the runtime's processing time -- frame
received -> answer queued for publishing -- p50/p99/max from its diagnostics, the end-to-end latency seen by the subscriber, deadline
misses, the error of the predictions against what the objects actually did) printed and
written to ``OUT/summary.json``, and ``OUT/predictions.png``: a few objects' predicted modes
against their recorded future (skipped, with a note, when matplotlib -- the ``[plots]``
extra -- is not installed). Logs of the two child processes: ``OUT/runtime.log``,
``OUT/publisher.log``.

The deadline of a frame is the recording's frame period at the replay pace (100 ms / S for
10 Hz data): a frame processed slower than frames arrive is late. The runtime answers the
newest waiting frame (a live source); frames it skips are ingested (history stays
complete) and reported as not answered. Defaults take about 30 s of streaming plus start-up.

``--secure``: the same run over mutual TLS with the shipped access-control policy
(docs/security.md). Certificates are made fresh in ``OUT/certs`` (``hit-edge certs``: a CA,
the router's, and clients ``perception`` -- the publisher --, ``hit-edge`` -- the runtime --
and ``demo-watch`` -- the subscriber); the router listens on ``tls/127.0.0.1:PORT`` with
``enable_mtls`` and enforces ``transports/policy/hit-edge-acl.json5``. The summary says
``secure: TLS (mTLS) + ACL policy <file>``.
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from hit import paths
from hit.config_checks import bad, check_fields, checked
from hit.errors import ConfigError, HitEdgeError

# frames of the recording between two frames whose predictions are kept for the report
SAMPLE_EVERY = 10


@dataclass(frozen=True)
class DemoConfig:
    """data: the recording (default: the shipped US-101 extract); start_s / duration_s:
    the clip, seconds into the recording (start None: the temporal test period's start, and the
    clip ends at that period's end at the latest; duration 0: to the end of the period, or of
    the recording for a given start); speed: replay pace
    factor; model: ONNX file for the runtime (None: ``hit-edge run``'s default model);
    out: output directory; n_plot: objects in the PNG; wire_format: Zenoh payloads;
    settle_s: extra wait after the runtime subscribed before publishing (0: none needed -- ``hit-edge
    run`` warms up before it subscribes, and the publisher waits for the subscription);
    idle_s: the runtime stops this long after the last frame; timeout_s: hard limit on the
    streaming phase (None: the clip's wall time + 120 s); secure: mutual TLS + the shipped ACL
    policy (certificates made in ``out/certs``)."""

    data: Path | None = None
    start_s: float | None = checked(None, ge=0, optional=True, unit="s")
    duration_s: float = checked(90.0, ge=0, unit="s")
    speed: float = checked(3.0, gt=0)
    model: Path | None = None
    out: Path = Path("runs/demo")
    n_plot: int = checked(4, ge=1)
    wire_format: str = "binary"
    settle_s: float = 0.0
    idle_s: float = 2.0
    timeout_s: float | None = None
    secure: bool = checked(False, choices=(False, True))
    mcap: Path | None = None

    def __post_init__(self) -> None:
        check_fields(self)
        if self.model is not None and not Path(self.model).is_file():
            bad(self, "model", "no such file")


def add_arguments(p: argparse.ArgumentParser) -> None:
    d = DemoConfig()
    p.add_argument("--data", type=Path, default=None, help="recording to replay (default: the shipped NGSIM US-101 extract, data/)")
    p.add_argument("--start", type=float, default=d.start_s, metavar="S",
                   help="clip start, seconds into the recording (default: the start of its temporal test period -- "
                        "the last 25 %% of its time range after an 8 s guard, as hit-edge data windows splits it -- "
                        "which models trained on the recording never saw; a given start that overlaps the training "
                        "or validation period is replayed and the summary says so)")
    p.add_argument("--duration", type=float, default=d.duration_s, metavar="S",
                   help="clip length in recorded seconds, 0 = to the end (of the test period by default) "
                        "(default %(default)s; with the default start the clip ends at the test period's end at the "
                        "latest)")
    p.add_argument("--speed", type=float, default=d.speed,
                   help="replay pace factor, 1 = recorded pace (default %(default)s)")
    p.add_argument("--model", type=Path, default=None, metavar="FILE.onnx",
                   help="ONNX model for the runtime (default: hit-edge run's default, hit/weights/)")
    p.add_argument("--out", type=Path, default=d.out, help="output directory (default %(default)s)")
    p.add_argument("--plot-objects", type=int, default=d.n_plot, help="objects in the PNG (default %(default)s)")
    p.add_argument("--wire-format", choices=("binary", "json"), default=d.wire_format, help="Zenoh payloads")
    p.add_argument("--timeout", type=float, default=None, metavar="S", help="hard limit on the streaming phase")
    p.add_argument("--secure", action="store_true",
                   help="mutual TLS (certificates made in OUT/certs) + the shipped Zenoh ACL policy (docs/security.md)")
    p.add_argument("--mcap", type=Path, default=None, metavar="FILE.mcap",
                   help="also write the answers as a Foxglove scene (foxglove.SceneUpdate: one entity per object, "
                        "one line per mode with opacity = its probability, 1-sigma ellipses at 1/3/5 s; the "
                        "[ros2] extra; docs/ros2.md)")


def config_from_args(args) -> DemoConfig:
    return DemoConfig(data=args.data, start_s=args.start, duration_s=args.duration, speed=args.speed,
                      model=args.model, out=args.out, n_plot=args.plot_objects, wire_format=args.wire_format,
                      timeout_s=args.timeout, secure=args.secure, mcap=args.mcap)


#: hit.data.split's period names, as the summary words them
PERIOD_WORDS = {"train": "training", "val": "validation", "test": "temporal test"}


def split_periods(tracks) -> dict[str, tuple[float, float]]:
    """The (start, end) of the train, val and test periods of a one-source recording, seconds
    into it: ``hit.data.split.time_split_periods`` of its time range with ``WindowConfig``'s
    defaults (fractions, ``guard_s``), i.e. what ``hit-edge data windows`` splits by default."""
    from hit.data.split import SPLIT_NAMES, time_split_periods
    from hit.data.windows import WindowConfig

    wc = WindowConfig()
    t0, t1 = float(tracks.t.min()), float(tracks.t.max())
    periods = time_split_periods(t0, t1, wc.split_fractions, wc.guard_s)
    return {name: (lo - t0, hi - t0) for name, (lo, hi) in zip(SPLIT_NAMES, periods)}


def default_clip(tracks, duration_s: float, periods: dict[str, tuple[float, float]]) -> tuple[float, float]:
    """(start_s, duration_s) of the default clip: from the test period's first frame, ``duration_s``
    long (0: to the period's end) and never past the period's end. ConfigError when the test
    period holds no frame (a recording too short to split)."""
    lo, hi = periods["test"]
    rel = np.unique(tracks.t) - float(tracks.t.min())
    inside = rel[(rel >= lo - 1e-6) & (rel <= hi + 1e-6)]
    if inside.size == 0:
        raise ConfigError(f"demo: the recording's temporal test period {lo:.1f}-{hi:.1f} s holds no frame; "
                          "give --start")
    start = float(inside[0])
    if duration_s <= 0 or start + duration_s >= hi:
        return start, 0.0  # to the recording's end, which is the test period's end (time_split_periods)
    return start, float(duration_s)


@dataclass(frozen=True)
class ReplayPeriod:
    """What was replayed against the recording's time split: the clip's first and last frame
    (``start_s``, ``end_s``, seconds into the recording), the split's periods (``split_periods``),
    those the clip overlaps (``overlaps``: names of ``hit.data.split.SPLIT_NAMES``, in order; a
    guard gap is no period) and whether it was the default clip."""

    start_s: float
    end_s: float
    periods: dict
    overlaps: tuple[str, ...]
    default: bool

    @classmethod
    def of(cls, start_s: float, end_s: float, periods: dict, default: bool) -> "ReplayPeriod":
        eps = 1e-6
        over = tuple(n for n, (lo, hi) in periods.items() if start_s <= hi + eps and end_s >= lo - eps and hi >= lo)
        return cls(float(start_s), float(end_s), dict(periods), over, default)

    def _span(self, name: str) -> str:
        lo, hi = self.periods[name]
        return f"{lo:.0f}-{hi:.0f} s"

    def describe(self) -> str:
        """One line: the clip and what it is, e.g. "529-619 s: the temporal test period (529-700 s),
        never trained on"."""
        head = f"{self.start_s:.0f}-{self.end_s:.0f} s"
        if self.overlaps == ("test",):
            what = "the temporal test period" if self.default else "inside the temporal test period"
            return f"{head}: {what} ({self._span('test')}), never trained on"
        if not self.overlaps:
            return f"{head}: in a guard gap of the time split, in no period"
        role = {"train": "which models trained on this recording learned from",
                "val": "on which models trained on this recording were chosen (best epoch, int8 file)"}
        seen = [f"the {PERIOD_WORDS[n]} period ({self._span(n)}), {role[n]}" for n in self.overlaps if n != "test"]
        return (f"{head}: overlaps {', and '.join(seen)} -- the default start replays the temporal test period "
                f"({self._span('test')}), never trained on")

    def as_dict(self) -> dict:
        return {"start_s": self.start_s, "end_s": self.end_s, "default": self.default,
                "periods": {k: list(v) for k, v in self.periods.items()}, "overlaps": list(self.overlaps),
                "text": self.describe()}


def write_clip(tracks, start_s: float, duration_s: float, path: Path):
    """Rows of ``tracks`` with ``start_s <= t - t_first < start_s + duration_s`` (duration 0:
    to the end) saved as ``.npz`` at ``path``; returns (clip tracks, number of frames, t of the
    recording's first sample)."""
    from hit.data.store import save_tracks

    t0 = float(tracks.t.min())
    rel = tracks.t - t0
    keep = rel >= start_s
    if duration_s > 0:
        keep &= rel < start_s + duration_s
    clip = tracks.take(np.nonzero(keep)[0])
    if len(clip) == 0:
        span = float(rel.max())
        raise ConfigError(f"demo: the clip [{start_s}, {start_s + duration_s}) s is empty; the recording spans "
                          f"0-{span:.1f} s")
    path.parent.mkdir(parents=True, exist_ok=True)
    save_tracks(path, clip)
    n_frames = len(np.unique(clip.t))          # one source: one frame per timestamp
    return clip, n_frames, t0


def prewarm_featurizer() -> float:
    """Compile (or load) the featurizer's numba kernels into the on-disk cache here, before
    the runtime process starts: on a fresh machine the first compile takes tens of seconds,
    and the runtime would spend them after subscribing while frames pile up. Returns s."""
    t = time.monotonic()
    from ..config import EdgeConfig
    from ..runtime import EdgeRuntime

    EdgeRuntime(EdgeConfig()).warmup()      # constant-velocity predictor: only the featurizer
    return time.monotonic() - t


def _child_env() -> dict:
    env = dict(os.environ)
    env["PYTHONUNBUFFERED"] = "1"
    return env


def runtime_command(endpoint: str, cfg: DemoConfig, deadline_ms: float, tls=None) -> list[str]:
    """The runtime process: ``hit-edge run --source zenoh --sink zenoh`` as a client of
    ``endpoint`` (``tls``: its ``TlsFiles`` for a ``tls/`` endpoint)."""
    from transports.zenoh_io import tls_arguments

    cmd = [sys.executable, "-m", "hit.cli", "run", "--source", "zenoh", "--sink", "zenoh", "--connect", endpoint,
           "--zenoh-mode", "client", "--wire-format", cfg.wire_format, "--idle-timeout", str(cfg.idle_s),
           "--deadline-ms", f"{deadline_ms:.3f}", *tls_arguments(tls)]
    if cfg.model is not None:
        cmd += ["--model", str(cfg.model)]
    return cmd


def publisher_command(endpoint: str, clip: Path, cfg: DemoConfig, tls=None) -> list[str]:
    """The replay publisher process (``transports.publish``) of ``clip`` at ``cfg.speed``
    (``tls``: its ``TlsFiles`` for a ``tls/`` endpoint)."""
    from transports.zenoh_io import tls_arguments

    return [sys.executable, "-m", "transports.publish", str(clip), "--connect", endpoint, "--mode", "client",
            "--realtime", "--speed", str(cfg.speed), "--wire-format", cfg.wire_format, "--wait-subscriber", "20",
            *tls_arguments(tls)]


@dataclass(frozen=True)
class SecureSetup:
    """What ``--secure`` runs with: the TLS files of the router and of each process, the ACL
    section the router enforces and the policy file it came from."""

    router: object
    runtime: object
    publisher: object
    watcher: object
    access_control: dict
    policy: Path

    def describe(self) -> str:
        return f"TLS (mTLS) + ACL policy {self.policy}"


def secure_setup(out: Path) -> SecureSetup:
    """Certificates made in ``out/certs`` (CN perception: the publisher, hit-edge: the
    runtime, demo-watch: the subscriber) and the shipped ACL policy."""
    from transports.acl import load_policy
    from transports.certs import make_certs
    from transports.zenoh_io import TlsFiles

    made = make_certs(out / "certs", ("perception", "hit-edge", "demo-watch"), new_ca=True)
    ca = str(made.ca.cert)

    def client(name: str):
        return TlsFiles(ca, str(made.clients[name].cert), str(made.clients[name].key), mtls=True)

    return SecureSetup(TlsFiles(ca, str(made.router.cert), str(made.router.key), mtls=True), client("hit-edge"),
                       client("perception"), client("demo-watch"), load_policy(), paths.ACL_POLICY)


def _wait_for_runtime(session, key: str, runtime: subprocess.Popen, timeout: float) -> None:
    """Block until a subscriber (the runtime's) matches ``key``; raise if the runtime died or
    ``timeout`` s passed."""
    pub = session.declare_publisher(key)
    try:
        deadline = time.monotonic() + timeout
        while not pub.matching_status.matching:
            if runtime.poll() is not None:
                raise HitEdgeError(f"the runtime process exited with code {runtime.returncode} before subscribing")
            if time.monotonic() > deadline:
                raise HitEdgeError(f"the runtime did not subscribe to {key} within {timeout:.0f} s")
            time.sleep(0.02)
    finally:
        pub.undeclare()


def _stop(proc: subprocess.Popen, grace: float = 5.0) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(grace)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


def _tail(path: Path, n: int = 6) -> str:
    try:
        return "\n".join(path.read_text().splitlines()[-n:])
    except OSError:
        return ""


def stream(cfg: DemoConfig, clip_path: Path, n_frames: int, deadline_ms: float, truth) -> tuple[dict, list]:
    """The streaming phase: router, runtime, subscriber, publisher; returns (summary dict,
    samples)."""
    from tqdm import tqdm

    from transports.zenoh_io import EmbeddedRouter, open_session

    from .watch import Watcher, percentiles

    out = cfg.out
    clip_wall_s = n_frames * deadline_ms / 1e3
    timeout = cfg.timeout_s if cfg.timeout_s is not None else clip_wall_s + 120.0
    env = _child_env()
    sec = secure_setup(out) if cfg.secure else None
    router_args = dict(tls=sec.router, access_control=sec.access_control) if sec else {}
    with EmbeddedRouter(**router_args) as router, \
            open_session(router.client_config(tls=sec.watcher if sec else None)) as session, \
            open(out / "runtime.log", "w") as rt_log, open(out / "publisher.log", "w") as pub_log:
        runtime = subprocess.Popen(runtime_command(router.endpoint, cfg, deadline_ms, sec.runtime if sec else None),
                                   stdout=rt_log, stderr=subprocess.STDOUT, env=env)
        publisher = None
        watcher = recorder = None
        try:
            source_key = f"hit/tracks/{truth.source_name}"
            print(f"[2/3] router {router.endpoint}; runtime pid {runtime.pid} (hit-edge run --source zenoh "
                  f"--sink zenoh); waiting for it to subscribe ...", flush=True)
            _wait_for_runtime(session, source_key, runtime, timeout=60.0)
            if cfg.settle_s > 0:
                time.sleep(cfg.settle_s)
            watcher = Watcher(session, truth.table, sample_every=SAMPLE_EVERY)
            if cfg.mcap is not None:
                from transports.ros2.foxglove import DemoRecorder

                recorder = DemoRecorder(session, cfg.mcap)
            publisher = subprocess.Popen(publisher_command(router.endpoint, clip_path, cfg,
                                                           sec.publisher if sec else None),
                                         stdout=pub_log, stderr=subprocess.STDOUT, env=env)
            print(f"      publisher pid {publisher.pid}: {n_frames} frames at {cfg.speed:g}x the recorded pace "
                  f"(~{clip_wall_s:.0f} s); deadline {deadline_ms:.1f} ms per frame", flush=True)
            t_begin = time.monotonic()
            bar = tqdm(total=n_frames, unit="frame", desc="answered", dynamic_ncols=True, mininterval=0.5)
            answered = 0
            try:
                while True:
                    try:
                        time.sleep(0.1)
                    except KeyboardInterrupt:
                        print("\nhit-edge demo: interrupted; summarising what arrived", file=sys.stderr)
                        break
                    watcher.drain()
                    now = watcher.counts["frames answered"]
                    if now > answered:
                        bar.update(now - answered)
                        answered = now
                    bar.set_postfix_str(watcher.status(), refresh=False)
                    if runtime.poll() is not None:
                        break                      # the runtime stopped itself (idle after the last frame)
                    if publisher.poll() is not None and publisher.returncode != 0:
                        raise HitEdgeError(f"the publisher failed (code {publisher.returncode}):\n"
                                           f"{_tail(out / 'publisher.log')}")
                    if time.monotonic() - t_begin > timeout:
                        print(f"\nhit-edge demo: streaming phase hit its {timeout:.0f} s limit; stopping",
                              file=sys.stderr)
                        break
                time.sleep(0.3)
                watcher.drain()
                bar.update(watcher.counts["frames answered"] - answered)
                bar.set_postfix_str(watcher.status())
            finally:
                bar.close()
            wall = time.monotonic() - t_begin
        finally:
            if publisher is not None:
                _stop(publisher)
            _stop(runtime)
            if watcher is not None:
                watcher.close()
            scene_messages = recorder.close() if recorder is not None else None
    if runtime.returncode not in (0, -signal.SIGINT):
        raise HitEdgeError(f"the runtime failed (code {runtime.returncode}):\n{_tail(out / 'runtime.log')}")
    c = watcher.counts
    published = _published_frames(out / "publisher.log")
    summary = {
        "frames published": published,
        "frames seen by the subscriber": c["track frames"],
        "frames answered": c["frames answered"],
        "frames not answered (skipped by the runtime)": (published or c["track frames"]) - c["frames answered"],
        "objects received": c["track objects"],
        "objects predicted": c["objects predicted"],
        "objects predicted by the model": c["objects model"],
        "objects predicted by constant velocity (short history)": c["objects cv"],
        "objects not answered": c["objects not answered"],
        "id mismatches": c["id mismatches"],
        "answers without a seen track frame": watcher.unmatched,
        "runtime processing ms (received -> answer queued)": percentiles(watcher.processing_ms),
        "end-to-end ms (track frame seen -> prediction seen)": percentiles(watcher.e2e_ms),
        "deadline ms": deadline_ms,
        "deadline misses": c["deadline misses"],
        "shed / invalid": {k: v for k, v in c.items() if k.startswith(("shed", "invalid"))},
        "undecodable messages": dict(watcher.undecodable),
        "streaming wall time s": wall,
        "runtime summary": _runtime_summary(out / "runtime.log"),
        "secure": sec.describe() if sec else "no (plain TCP on loopback, no access control)",
    }
    if scene_messages is not None:
        summary["foxglove scene"] = f"{cfg.mcap}: {scene_messages} foxglove.SceneUpdate messages"
    return summary, watcher.samples


def _published_frames(log: Path) -> int | None:
    for line in _tail(log, 20).splitlines():
        if line.startswith("published "):
            return int(line.split()[1])
    return None


def _runtime_summary(log: Path) -> str:
    for line in reversed(_tail(log, 20).splitlines()):
        if line.startswith("hit-edge run: answered"):
            return line[len("hit-edge run: "):]
    return ""


@dataclass
class _Truth:
    table: object
    source_name: str


def format_summary(s: dict) -> str:
    """The end-of-run summary, human-readable."""
    lat, e2e = s["runtime processing ms (received -> answer queued)"], s["end-to-end ms (track frame seen -> prediction seen)"]
    err = s.get("prediction error vs the recording (m)", {})
    lines = [f"replayed    {s['replayed']['text']}"] if "replayed" in s else []
    lines += [
        (f"frames      published {s['frames published']}, answered {s['frames answered']} "
         f"(not answered: {s['frames not answered (skipped by the runtime)']}), id mismatches {s['id mismatches']}"),
        (f"objects     {s['objects predicted']} predicted ({s['objects predicted by the model']} model, "
         f"{s['objects predicted by constant velocity (short history)']} constant velocity: short history), "
         f"{s['objects not answered']} not answered"),
        (f"latency     runtime received->queued p50 {lat['p50']:.2f} / p99 {lat['p99']:.2f} / max {lat['max']:.2f} ms; "
         f"end-to-end p50 {e2e['p50']:.2f} / p99 {e2e['p99']:.2f} / max {e2e['max']:.2f} ms"),
        f"deadlines   {s['deadline misses']} misses of {s['deadline ms']:.1f} ms",
    ]
    if "secure" in s:
        lines.append(f"secure: {s['secure']}")
    if err:
        lines.append(f"accuracy    {err['n']} model predictions vs what happened: ADE {err['ade']:.2f} m, "
                     f"FDE {err['fde']:.2f} m (most probable mode); minADE {err['min_ade']:.2f}, "
                     f"minFDE {err['min_fde']:.2f} m (best of the modes)")
    return "\n".join(lines)


def run(args) -> int:
    cfg = config_from_args(args)
    return run_demo(cfg)


def _model_name(model: Path | None) -> str:
    """The plot title's model: the ONNX file's name (``hit-edge run``'s default when None)."""
    return f"HiT (S) `{Path(model or paths.RUNTIME_ONNX).name}`"


def run_demo(cfg: DemoConfig) -> int:
    """The whole demo (module docstring); returns the exit code."""
    # before numba is imported (it reads the variable once); the children inherit it
    paths.use_user_numba_cache()
    from hit.data.loaders import load

    from .plot import TruthTable, pick_samples, plot_samples, summarize_errors

    t_all = time.monotonic()
    data = Path(cfg.data) if cfg.data is not None else paths.us101_extract()
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    print(f"[1/3] loading {data} ...", flush=True)
    tracks, _ = load(data)
    if len(tracks.sources) != 1:
        raise ConfigError(f"demo: {data} holds {len(tracks.sources)} sources; the demo replays one")
    periods = split_periods(tracks)
    if cfg.start_s is None:
        start_s, duration_s = default_clip(tracks, cfg.duration_s, periods)
    else:
        start_s, duration_s = cfg.start_s, cfg.duration_s
    clip, n_frames, t0 = write_clip(tracks, start_s, duration_s, out / "clip.npz")
    replay = ReplayPeriod.of(float(clip.t.min()) - t0, float(clip.t.max()) - t0, periods, cfg.start_s is None)
    period = float(np.median(np.diff(np.unique(clip.t)))) if n_frames > 1 else 0.1
    deadline_ms = 1e3 * period / cfg.speed
    print(f"      clip {replay.describe()}: {n_frames} frames, "
          f"{len(np.unique(clip.track_id))} vehicles, {len(clip)} rows -> {out / 'clip.npz'}", flush=True)
    truth = _Truth(TruthTable(tracks), tracks.sources[0])
    print(f"      featurizer kernels ready in {prewarm_featurizer():.1f} s (numba cache "
          f"{os.environ['NUMBA_CACHE_DIR']}; the first run on a machine compiles them)", flush=True)
    summary, samples = stream(cfg, out / "clip.npz", n_frames, deadline_ms, truth)
    summary["replayed"] = replay.as_dict()
    summary["prediction error vs the recording (m)"] = summarize_errors(samples)
    summary["config"] = {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(cfg).items()}
    print("[3/3] summary")
    print(format_summary(summary))
    picked = pick_samples(samples, cfg.n_plot)
    if picked and importlib.util.find_spec("matplotlib") is None:
        print("plot        skipped: matplotlib is not installed (pip install 'hit-edge[plots]')", file=sys.stderr)
    elif picked:
        png = plot_samples(picked, out / "predictions.png", t_origin=t0,
                           title=f"{_model_name(cfg.model)} on {data.name}, streamed over Zenoh\nreplayed "
                                 f"{replay.describe().split(' -- ')[0]}; t = seconds into the recording")
        summary["plotted objects"] = [{"track_id": s.track_id, "t_s": s.t_obj - t0} for s in picked]
        print(f"plot        {png}")
    else:
        print("plot        none: no object had a model prediction with 5 s of recorded future", file=sys.stderr)
    if "foxglove scene" in summary:
        print(f"scene       {summary['foxglove scene']}")
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=float) + "\n")
    print(f"summary     {out / 'summary.json'}; logs {out / 'runtime.log'}, {out / 'publisher.log'}")
    print(f"demo finished in {time.monotonic() - t_all:.1f} s")
    ok = summary["frames answered"] > 0 and summary["id mismatches"] == 0
    return 0 if ok else 1
