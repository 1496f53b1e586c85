"""Move frames from a source to a sink: the replay publisher of the demo and of tests.

``publish(source, sink)`` forwards every track frame until the source is exhausted (or
``max_frames`` / ``idle_timeout_s``); both must be open. As a program::

    python -m transports.publish RECORDING --connect tcp/127.0.0.1:7447 [--realtime] [--speed 2]
        [--max-frames N] [--wire-format json] [--wait-subscriber 5]

publishes a recording (any ``open_replay`` file: NGSIM CSV, .npz, SUMO FCD, ARS408 CAN
log) on ``hit/tracks/<source>`` as a Zenoh client of the router at ``--connect`` (or as a
peer with ``--mode peer``), and prints what it sent and dropped.
"""
from __future__ import annotations

import argparse
import sys
import time
from collections import Counter

from hit.errors import HitEdgeError

from .base import Sink, Source
from .frames import TrackFrame


def publish(source: Source, sink: Sink, *, first: TrackFrame | None = None, max_frames: int | None = None,
            idle_timeout_s: float | None = None, progress: bool = False) -> Counter:
    """Forward track frames from ``source`` to ``sink``; returns counts (frames, objects).

    ``first``: a frame already taken from ``source`` (e.g. to learn the key to wait for a
    subscriber on); it is sent before the others and counts as one of ``max_frames``.
    Stops when the source is exhausted, after ``max_frames`` frames, or after
    ``idle_timeout_s`` s without a frame (live sources). ``progress``: a tqdm bar.
    """
    counts: Counter = Counter()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=max_frames, unit="frame", desc=f"publishing {source.name}")
    last = time.monotonic()
    try:
        while max_frames is None or counts["frames"] < max_frames:
            if first is not None:
                frame, first = first, None
            else:
                frame = source.recv(timeout=0.5)
            if frame is None:
                if source.exhausted:
                    break
                if idle_timeout_s is not None and time.monotonic() - last > idle_timeout_s:
                    break
                continue
            last = time.monotonic()
            sink.send(frame)
            counts["frames"] += 1
            counts["objects"] += len(frame)
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    return counts


def main(argv: list[str] | None = None) -> int:
    from .replay import open_replay
    from .zenoh_io import ZenohConfig, ZenohSink, add_tls_arguments, shard_tracks_prefix, tls_from_args

    p = argparse.ArgumentParser(prog="python -m transports.publish",
                                description="Publish a recording's track frames on Zenoh (loopback only).")
    p.add_argument("recording", help="NGSIM/highD CSV, SUMO FCD .xml, .npz tracks, or ARS408 CAN log (.log/.asc/.blf)")
    p.add_argument("--connect", default="tcp/127.0.0.1:7447", help="router endpoint tcp/127.0.0.1:PORT")
    p.add_argument("--mode", choices=("client", "peer"), default="client",
                   help="client of the router at --connect (default), or peer connecting to it")
    p.add_argument("--realtime", action="store_true", help="publish at the recorded pace")
    p.add_argument("--speed", type=float, default=1.0, help="pace factor with --realtime (2 = twice as fast)")
    p.add_argument("--max-frames", type=int, default=None, help="stop after this many frames")
    p.add_argument("--wire-format", choices=("binary", "json"), default="binary")
    p.add_argument("--wait-subscriber", type=float, default=0.0, metavar="S",
                   help="wait up to S seconds for a subscriber before publishing (0: do not wait)")
    p.add_argument("--progress", action="store_true", help="show a progress bar")
    p.add_argument("--shard", default=None, metavar="NAME",
                   help="publish on shard NAME's key, hit/tracks/NAME/<source>, for runtimes started with "
                        "--shard NAME (docs/scale-out.md; default: hit/tracks/<source>)")
    add_tls_arguments(p)
    args = p.parse_args(argv)
    try:
        shard = {} if args.shard is None else {"tracks_prefix": shard_tracks_prefix(args.shard)}
        zcfg = ZenohConfig(mode=args.mode, connect=(args.connect,), listen=(), wire_format=args.wire_format,
                           tls=tls_from_args(args), **shard)
        with open_replay(args.recording, realtime=args.realtime, speed=args.speed,
                         max_frames=args.max_frames) as source, ZenohSink(zcfg) as sink:
            first = None
            if args.wait_subscriber > 0:
                first = source.recv(timeout=5.0)
                if first is None:
                    print("the recording has no frames", file=sys.stderr)
                    return 1
                if not sink.wait_for_subscribers(sink.key_for(first), args.wait_subscriber):
                    print(f"no subscriber on {sink.key_for(first)} within {args.wait_subscriber} s", file=sys.stderr)
                    return 1
            counts = publish(source, sink, first=first, max_frames=args.max_frames, progress=args.progress)
    except HitEdgeError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    dropped = dict(source.dropped)
    print(f"published {counts['frames']} frames, {counts['objects']} objects; source dropped {dropped or 'nothing'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
