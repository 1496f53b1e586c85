"""`hit-edge run`: the streaming runtime -- track frames in, multimodal predictions out.

    hit-edge run --source zenoh|can|replay:PATH --sink zenoh|stdout|file:PATH [--config FILE]

Sources: ``zenoh`` subscribes to ``hit/tracks/**`` (as a client of the router at
``--connect``, or a peer); ``can`` reads an ARS408 radar on a python-can bus
(``--can-interface``, ``--can-channel``, ``--can-bitrate``); ``replay:PATH`` plays a recording
(NGSIM CSV, .npz tracks, SUMO FCD, ARS408 CAN log ``.log .asc .blf .trc``) as fast as
possible, every frame answered and published (the loop waits for the sink), or at the
recorded pace with ``--realtime`` (then, like live sources, only the newest waiting frame is
answered). The ARS408 (``can`` and CAN logs) is decoded with ``--dbc`` for the radar's
``--sensor-id`` (docs/can.md). Sinks: ``zenoh`` publishes on ``hit/predictions/<source>`` and
``hit/diagnostics/<node>``; ``stdout`` writes JSON lines; ``file:PATH`` writes wire messages
(``.jsonl`` JSON lines, otherwise length-prefixed binary; see docs/wire-format.md).
Shards and failover (``--shard NAME``, repeatable; ``--role active|standby``; Zenoh only):
the runtime serves only ``hit/tracks/NAME/**`` and publishes on ``hit/predictions/NAME/<source>``
while it holds the shard's liveliness token; a standby takes over when that token goes
(``edge/failover.py``, docs/scale-out.md).

ROS 2 / Autoware (the ``[ros2]`` extra, docs/ros2.md): ``--source ros2`` reads
``autoware_perception_msgs/TrackedObjects`` as rmw_zenoh carries them (``--ros-in-topic``,
``--ros-domain-id``, ``--ros-distro``), ``--sink ros2`` answers PredictedObjects
(``--ros-out-topic``); ``--source rosbag:BAG`` / ``--sink rosbag:OUT`` read and write rosbag2 bags.

The model: ``--model FILE.onnx`` (an export of a checkpoint: ``python -m quant.export`` /
``python -m quant.int8``), else the config's ``model`` part, else the shipped runtime default
``hit/weights/hit-s-scene-strided-int8.onnx`` (the strided scene-level HiT (S) variant: each agent
encoded once per frame, 4 history steps per encoder GRU step and 5 points per decoder GRU step, see
``hit.model``; 25 %-pruned, int8 (the method `hit-edge profile` chose on validation, static Percentile), the 3 most probable modes decoded; ``hit/weights/MODEL_CARD.md``)
if present, else constant velocity for every object (said on stderr). A summary goes to stderr at the end.
"""
from __future__ import annotations

import argparse
import contextlib
import signal
import sys
import threading
from dataclasses import replace
from pathlib import Path

import numpy as np

from hit import paths
from hit.errors import ConfigError

from .config import EdgeConfig, ModelConfig, load_config


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--source", required=True, metavar="zenoh|can|replay:PATH", help="where track frames come from")
    p.add_argument("--sink", required=True, metavar="zenoh|stdout|file:PATH", help="where predictions go")
    p.add_argument("--config", metavar="FILE", help="JSON edge config (parts budget/grid/model/cv/loop/sanitize)")
    p.add_argument("--model", metavar="FILE.onnx", help="ONNX model (overrides the config)")
    p.add_argument("--cv", action="store_true", help="constant velocity for every object (no model)")
    p.add_argument("--connect", default="tcp/127.0.0.1:7447",
                   help="zenoh endpoint tcp/127.0.0.1:PORT, or tls/127.0.0.1:PORT with --tls-ca (docs/security.md)")
    p.add_argument("--zenoh-mode", choices=("client", "peer"), default="client")
    p.add_argument("--wire-format", choices=("binary", "json"), default="binary", help="zenoh payloads")
    from transports.zenoh_io import add_tls_arguments

    add_tls_arguments(p)
    from transports.ros2.options import add_ros2_arguments

    add_ros2_arguments(p)
    p.add_argument("--can-interface", default="virtual",
                   help="python-can interface: virtual (in-process), slcan (USB-serial adapters), socketcan, "
                        "pcan, kvaser, ... (default: %(default)s)")
    p.add_argument("--can-channel", default="hit-ars408",
                   help="python-can channel: a serial device for slcan (/dev/ttyACM0), an interface name for "
                        "socketcan (can0) (default: %(default)s)")
    p.add_argument("--can-bitrate", type=int, default=None, metavar="BIT/S",
                   help="CAN bitrate in bit/s set on the adapter (the ARS408 uses 500000); default: the "
                        "adapter's own setting")
    p.add_argument("--dbc", default=None, metavar="PATH",
                   help="ARS408 DBC used to decode --source can and CAN-log replays (.log/.asc/.blf/.trc); "
                        "default: the shipped sensor-0 DBC data/ars408/ARS408_id0.old.dbc")
    p.add_argument("--sensor-id", type=int, default=None, metavar="N",
                   help="the ARS408's configured sensor id, 0..7 (default 0); its CAN ids are the sensor-0 ids "
                        "+ 0x10*N (Obj_0_Status 0x60A -> 0x61A for N=1): a DBC that defines the ids of "
                        "sensor N is used as it is, a sensor-0 DBC is shifted by 0x10*N")
    p.add_argument("--realtime", action="store_true", help="replay at the recorded pace")
    p.add_argument("--speed", type=float, default=1.0, help="replay pace factor with --realtime")
    p.add_argument("--strict-input", action="store_true",
                   help="replays of CAN logs, NGSIM CSVs and SUMO FCD files: stop with an error naming the file, "
                        "the line and why at the first malformed line (default: skip it, count it by reason, e.g. "
                        "'CAN log line skipped: malformed', 'malformed line: wrong number of fields'; "
                        "CAN logs: docs/can.md)")
    p.add_argument("--max-frames", type=int, default=None, help="stop after answering this many frames")
    p.add_argument("--idle-timeout", type=float, default=None, metavar="S",
                   help="stop after S seconds without a frame (live sources)")
    p.add_argument("--deadline-ms", type=float, default=None, help="per-frame deadline (overrides the config)")
    p.add_argument("--no-diagnostics", action="store_true", help="do not publish per-frame diagnostics")
    p.add_argument("--accept-source", action="append", default=None, metavar="NAME",
                   help="accept track frames only from source NAME (repeatable; default: any source); "
                        "others are dropped before any work, counted as 'frames dropped: unknown source' "
                        "(sanitize.sources; docs/security.md, Runtime checks)")
    p.add_argument("--max-source-rate", type=float, default=None, metavar="HZ",
                   help="per-source input rate limit, frames/s (token bucket, burst sanitize.rate_burst); "
                        "frames over it are dropped, counted as 'frames dropped: source rate limit' "
                        "(default: off)")
    g = p.add_argument_group("shards and failover (Zenoh; docs/scale-out.md)")
    g.add_argument("--shard", action="append", default=None, metavar="NAME",
                   help="serve only shard NAME (one key chunk): track frames on hit/tracks/NAME/**, predictions "
                        "on hit/predictions/NAME/<source>; repeatable (one process serving several shards, each "
                        "with its own track buffers); the active runtime of a shard holds the liveliness token "
                        "hit/runtime/NAME/active/<zid>; needs --source zenoh --sink zenoh (default: no shards: "
                        "every frame on hit/tracks/**, predictions on hit/predictions/<source>)")
    g.add_argument("--role", choices=("active", "standby"), default="active",
                   help="with --shard: active claims each shard nobody holds at start (a shard already held "
                        "makes it standby); standby subscribes and computes but publishes a shard only once "
                        "its active token goes (the process died, its session closed, its link dropped); "
                        "the runtime that took over stays active (default: %(default)s)")
    g.add_argument("--standby-claim-delay", type=float, default=1.0, metavar="S",
                   help="--role standby: seconds to wait at start (and after a zenoh link loss) before "
                        "claiming a shard that nobody holds (default: %(default)s)")


def radar_config(args):
    """The ``transports.can_ars408.Ars408Config`` of ``--dbc`` / ``--sensor-id`` (defaults: the
    shipped DBC, sensor id 0). A bad sensor id raises ConfigError here (the field's rule, with
    the flag and what the id is); a missing or non-ARS408 DBC when the source builds its decoder
    (still before anything is opened)."""
    from transports.can_ars408 import Ars408Config

    try:
        return Ars408Config(dbc_path=args.dbc, sensor_id=0 if args.sensor_id is None else args.sensor_id)
    except ConfigError as exc:      # only sensor_id of the fields set here has a rule
        raise ConfigError(f"{exc} (--sensor-id: the sensor id the ARS408 is configured with; its CAN ids "
                          "shift by 0x10 per id)") from exc


def _reject_radar_options(args, spec: str) -> None:
    """``--dbc`` / ``--sensor-id`` given for a source that is no ARS408: ConfigError."""
    from transports.replay import CAN_LOG_SUFFIXES

    given = [opt for opt, v in (("--dbc", args.dbc), ("--sensor-id", args.sensor_id)) if v is not None]
    if given:
        verb = "apply" if len(given) > 1 else "applies"
        raise ConfigError(f"{' and '.join(given)} {verb} only to an ARS408 on CAN (--source can or a CAN log "
                          f"replay:PATH{'|'.join(CAN_LOG_SUFFIXES)}), not to --source {spec}")


def build_source(spec: str, args):
    """A (not opened) transports Source for ``spec``; returns (source, is_fast_replay)."""
    from transports.base import make_source
    from transports.replay import CAN_LOG_SUFFIXES

    if spec.startswith("replay:"):
        path = spec[len("replay:"):]
        if not path:
            raise ConfigError("--source replay:PATH needs a path")
        options = dict(realtime=args.realtime, speed=args.speed, strict=getattr(args, "strict_input", False))
        if Path(path).suffix.lower() in CAN_LOG_SUFFIXES:
            options["radar"] = radar_config(args)
        else:
            _reject_radar_options(args, spec)
        return make_source("replay", path=path, **options), not args.realtime
    if spec == "zenoh":
        from transports.zenoh_io import ZenohConfig, tls_from_args

        _reject_radar_options(args, spec)
        zc = ZenohConfig(mode=args.zenoh_mode, connect=(args.connect,), listen=(), wire_format=args.wire_format,
                         tls=tls_from_args(args), shards=tuple(getattr(args, "shard", None) or ()))
        return make_source("zenoh", config=zc), False
    if spec == "can":
        return make_source("can", interface=args.can_interface, channel=args.can_channel,
                           bitrate=args.can_bitrate, radar=radar_config(args)), False
    if spec == "ros2" or spec.startswith("rosbag:"):
        return _build_ros2_source(spec, args)
    raise ConfigError(f"--source {spec!r}: choose zenoh, can, replay:PATH, ros2 or rosbag:PATH")


def _build_ros2_source(spec: str, args):
    """The ``ros2`` (rmw_zenoh) or ``rosbag:PATH`` source (docs/ros2.md); returns (source, is_fast_replay)."""
    from transports.base import make_source

    _reject_radar_options(args, spec)
    if spec == "ros2":
        from transports.ros2.zenoh_ros import ros2_config
        from transports.zenoh_io import ZenohConfig, tls_from_args

        zc = ZenohConfig(mode=args.zenoh_mode, connect=(args.connect,), listen=(), tls=tls_from_args(args))
        return make_source("ros2", config=ros2_config(args, zc)), False
    path = spec[len("rosbag:"):]
    if not path:
        raise ConfigError("--source rosbag:PATH needs the path of a rosbag2 directory")
    return make_source("rosbag", path=path, topic=args.ros_in_topic, distro=args.ros_distro), True


def build_sink(spec: str, args, node: str, source=None):
    """A (not opened) transports Sink for ``spec``; a ``ros2`` / ``rosbag:`` sink shares the
    ``source``'s frame contexts (and, for ``ros2`` with a ``ros2`` source, its ROS node)."""
    from transports.base import make_sink

    if spec.startswith("file:"):
        path = spec[len("file:"):]
        if not path:
            raise ConfigError("--sink file:PATH needs a path")
        return make_sink("file", path=path)
    if spec == "stdout":
        return make_sink("stdout")
    if spec == "zenoh":
        from transports.zenoh_io import ZenohConfig, tls_from_args

        zc = ZenohConfig(mode=args.zenoh_mode, connect=(args.connect,), listen=(), wire_format=args.wire_format,
                         node=node, tls=tls_from_args(args))
        return make_sink("zenoh", config=zc)
    if spec == "ros2" or spec.startswith("rosbag:"):
        return _build_ros2_sink(spec, args, source)
    raise ConfigError(f"--sink {spec!r}: choose zenoh, stdout, file:PATH, ros2 or rosbag:PATH")


def _build_ros2_sink(spec: str, args, source):
    from transports.base import make_sink
    from transports.ros2.options import sigma_topic

    contexts = getattr(source, "contexts", None)
    if spec == "ros2":
        from transports.ros2.zenoh_ros import ros2_config
        from transports.zenoh_io import ZenohConfig, tls_from_args

        zc = ZenohConfig(mode=args.zenoh_mode, connect=(args.connect,), listen=(), tls=tls_from_args(args))
        node = getattr(source, "node", None) if type(source).__name__ == "Ros2Source" else None
        cfg = node.config if node is not None else ros2_config(args, zc)
        return make_sink("ros2", config=cfg, node=node, contexts=contexts)
    path = spec[len("rosbag:"):]
    if not path:
        raise ConfigError("--sink rosbag:PATH needs the path of a new rosbag2 directory")
    return make_sink("rosbag", path=path, storage=args.ros_bag_storage, distro=args.ros_distro,
                     in_topic=args.ros_in_topic, out_topic=args.ros_out_topic, sigma_topic=sigma_topic(args),
                     contexts=contexts)


def resolve_config(args) -> EdgeConfig:
    cfg = load_config(args.config) if args.config else EdgeConfig()
    if args.cv:
        cfg = replace(cfg, model=ModelConfig(kind="cv"))
    elif args.model:
        cfg = replace(cfg, model=replace(cfg.model, kind="onnx", onnx_path=str(args.model)))
    elif cfg.model.kind == "cv" and not args.config and paths.RUNTIME_ONNX.is_file():
        cfg = replace(cfg, model=replace(cfg.model, kind="onnx", onnx_path=str(paths.RUNTIME_ONNX)))
    san = cfg.sanitize
    if getattr(args, "accept_source", None):
        san = replace(san, sources=tuple(dict.fromkeys(args.accept_source)))
    if getattr(args, "max_source_rate", None) is not None:
        san = replace(san, max_rate_hz=args.max_source_rate)
    cfg = replace(cfg, sanitize=san)
    loop = cfg.loop
    if args.deadline_ms is not None:
        loop = replace(loop, deadline_ms=args.deadline_ms)
    if args.idle_timeout is not None:
        loop = replace(loop, idle_timeout_s=args.idle_timeout)
    return replace(cfg, loop=loop)


def summary(loop) -> str:
    """One paragraph: frames, objects, latency p50/p99/max, deadline misses, drops."""
    s = loop.stats
    lat = np.asarray(loop.processing_ms, np.float64)
    p50, p99, mx = (np.percentile(lat, [50, 99, 100]) if lat.size else (np.nan,) * 3)
    rt = loop.runtime.stats
    return (f"answered {s['frames answered']} of {s['frames received']} frames "
            f"({s['stale frames dropped']} stale dropped), objects received {s['objects received']}, "
            f"predicted {s['objects predicted']} (model {rt['model predictions']}, cv {rt['cv predictions']}); "
            f"processing ms p50 {p50:.2f} p99 {p99:.2f} max {mx:.2f}; deadline misses {s['deadline misses']}; "
            f"answers dropped (slow sink) {s['answers dropped: sink slow']}; "
            f"frames dropped (unknown source {s['frames dropped: unknown source']}, rate limit "
            f"{s['frames dropped: source rate limit']}, quarantined {s['frames dropped: source quarantined']}); "
            f"track restarts "
            f"{dict(loop.runtime.buffers.restarts) or 'none'}")


def main(cfg: EdgeConfig, source, sink, *, max_frames: int | None = None, send_diagnostics: bool = True,
         runtime=None):
    """Run the loop over open-able ``source`` and ``sink``; returns the finished ``StreamingLoop``.
    ``runtime``: what answers the frames (default ``EdgeRuntime(cfg)``; ``--shard`` passes an
    ``edge.failover.ShardRuntimes``, one runtime per shard)."""
    from .loop import StreamingLoop
    from .runtime import EdgeRuntime

    runtime = EdgeRuntime(cfg) if runtime is None else runtime
    if cfg.loop.warmup:
        runtime.warmup()     # before subscribing: a live source's first frames never wait behind the JIT
    with source, sink:
        loop = StreamingLoop(source, sink, runtime, max_frames=max_frames, send_diagnostics=send_diagnostics)
        with _stop_on_sigterm(loop):
            try:
                loop.run()
            except KeyboardInterrupt:
                pass
    return loop


@contextlib.contextmanager
def _stop_on_sigterm(loop):
    """SIGTERM (systemd, ``hit-edge supervise``, ``kill``) ends the loop as Ctrl-C does: the frame
    in hand is finished, the sinks are flushed and closed, and the summary is printed. Only in
    the main thread (where Python runs signal handlers); elsewhere nothing is installed."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, lambda signum, frame: loop.stop())
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def run(args) -> int:
    cfg = resolve_config(args)
    source, fast_replay = build_source(args.source, args)
    if cfg.model.kind == "cv":
        print("hit-edge run: no model given (--model FILE.onnx); constant velocity for every object",
              file=sys.stderr)
    if fast_replay:
        cfg = replace(cfg, loop=replace(cfg.loop, answer="every", publish_full="wait"))
    sink = build_sink(args.sink, args, cfg.loop.node, source=source)
    if getattr(args, "role", "active") != "active" and not getattr(args, "shard", None):
        raise ConfigError(f"--role {args.role} needs --shard NAME (roles are per shard)")
    runtime = None
    if getattr(args, "shard", None):
        from .failover import FailoverConfig, ShardRuntimes, failover_sink

        sink = failover_sink(sink, source, FailoverConfig(tuple(args.shard), role=args.role,
                                                          standby_claim_delay_s=args.standby_claim_delay))
        runtime = ShardRuntimes(cfg, sink.failover.shards, source.shard_of)
    loop = main(cfg, source, sink, max_frames=args.max_frames, send_diagnostics=not args.no_diagnostics,
                runtime=runtime)
    print(f"hit-edge run: {summary(loop)}", file=sys.stderr)
    if getattr(args, "shard", None):
        from .failover import report

        withheld = {k: v for k, v in sink.counts.items() if "withheld" in k}
        for line in report(sink.roles) + [f"answers withheld (standby) {withheld or 'none'}"]:
            print(f"hit-edge run: {line}", file=sys.stderr)
    if source.dropped:
        print(f"hit-edge run: source dropped {dict(source.dropped)}", file=sys.stderr)
    outages = source_outages(source.counts)
    if outages:
        print(f"hit-edge run: source outages {outages}", file=sys.stderr)
    for line in radar_report(getattr(source, "decoder", None)):
        print(f"hit-edge run: {line}", file=sys.stderr)
    for end in (source, sink):          # ROS 2 back-ends: objects mapped by reason (docs/ros2.md)
        for line in getattr(end, "mapping_report", lambda: [])():
            print(f"hit-edge run: {line}", file=sys.stderr)
    return 0


def radar_report(decoder) -> list[str]:
    """Lines about an ARS408 decoder's ignored CAN ids (none for other sources); when it decoded
    no cycle but saw the object list of another sensor id, which ``--sensor-id`` to try."""
    if decoder is None or not decoder.ignored_ids:
        return []
    from transports.can_ars408 import ID_STATUS, SENSOR_ID_STEP, SENSOR_IDS

    sensor_id = decoder.config.sensor_id
    lines = [f"CAN ids ignored (not in the DBC for sensor id {sensor_id}) {dict(decoder.ignored_ids)}"]
    if not decoder.stats["cycles complete"]:
        seen = [k for k in SENSOR_IDS if f"{ID_STATUS + SENSOR_ID_STEP * k:#x}" in decoder.ignored_ids]
        hint = "; the bus carries the object list of " + ", ".join(
            f"sensor id {k} (--sensor-id {k})" for k in seen) if seen else ""
        lines.append(f"no ARS408 object-list cycle decoded for sensor id {sensor_id}{hint}")
    return lines


#: source counters that say the input was interrupted (Zenoh link / frame gaps, CAN bus loss)
OUTAGE_COUNTS = ("link lost", "link restored", "input gaps", "frames missed", "input gap ms",
                 "bus lost", "bus reconnected", "reconnect attempts failed")


def source_outages(counts) -> dict[str, int]:
    """The interruption counters of a source's ``counts`` that are non-zero, in ``OUTAGE_COUNTS`` order."""
    return {k: int(counts[k]) for k in OUTAGE_COUNTS if counts.get(k)}
