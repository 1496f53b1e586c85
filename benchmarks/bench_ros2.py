"""What the ros2 path adds per frame over the native wire format, at 64 objects.

    .venv/bin/python benchmarks/bench_ros2.py [--objects 64] [--modes 3] [--frames 300]

Both paths do the transport work of one frame of ``hit-edge run`` around the runtime (the model
and featurizer are the same for both and not timed):

- native: ``wire.decode`` of the track frame's binary wire message + ``wire.encode`` of the
  prediction frame (what ``--source zenoh --sink zenoh`` do);
- ros2: the attachment decoded, ``rosbags`` CDR -> TrackedObjects, the mapping to a
  ``TrackFrame``; the ``PredictionFrame`` mapped to PredictedObjects + path sigma, both
  serialized by ``rosbags``, two attachments encoded (what ``--source ros2 --sink ros2`` do).

Input: ``--objects`` tracked objects (UNKNOWN class, served by the model) with ``--modes``
decoded modes each (the runtime default decodes 3). Per-frame figures (median, p99, ms) of
each path and of the difference are printed, all measured in this one run, as wall time and as
the thread's CPU time (``time.thread_time``: insensitive to other jobs on a shared machine).
"""
from __future__ import annotations

import argparse
import gc
import os
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from transports import wire  # noqa: E402
from transports.frames import DT_S, HORIZON, MAX_MODES, PredictionFrame, TrackFrame  # noqa: E402
from transports.ros2 import keys, mapping, types  # noqa: E402


def make_frame(n: int, seq: int, rng) -> TrackFrame:
    heading = rng.uniform(-np.pi, np.pi, n)
    v = rng.uniform(5, 30, n)
    return TrackFrame.from_rows("bench", 1_700_000_000.0 + 0.1 * seq, seq, track_id=np.arange(n),
                                x=rng.uniform(-200, 200, n), y=rng.uniform(-200, 200, n), vx=v * np.cos(heading),
                                vy=v * np.sin(heading), heading=heading, length=np.full(n, 4.5), width=np.full(n, 1.8))


def make_prediction(frame: TrackFrame, m: int, rng) -> PredictionFrame:
    n = len(frame)
    probs = np.zeros((n, MAX_MODES), np.float32)
    probs[:, :m] = rng.dirichlet(np.ones(m), n)
    pts = np.zeros((n, MAX_MODES, HORIZON, 5), np.float32)
    tk = DT_S * np.arange(1, HORIZON + 1)
    tr = frame.tracks
    for k in range(m):
        pts[:, k, :, 0] = tr.x[:, None] + tr.vx[:, None] * tk + k * 0.1 * tk ** 2
        pts[:, k, :, 1] = tr.y[:, None] + tr.vy[:, None] * tk
        pts[:, k, :, 2:4] = 0.3 + 0.2 * tk[:, None]
        pts[:, k, :, 4] = 0.1
    return PredictionFrame(frame.source, frame.t, frame.seq, track_id=tr.track_id, t_obj=tr.t,
                           cv_fallback=np.zeros(n, bool), n_modes=np.full(n, m), probs=probs, points=pts)


def ms(values) -> str:
    a = np.asarray(values) * 1e3
    return f"p50 {np.percentile(a, 50):7.3f}  p99 {np.percentile(a, 99):7.3f}"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--objects", type=int, default=64)
    p.add_argument("--modes", type=int, default=3)
    p.add_argument("--frames", type=int, default=300)
    a = p.parse_args(argv)
    rng = np.random.default_rng(0)
    t_enc = mapping.TrackedObjectsEncoder()
    frames = [make_frame(a.objects, k, rng) for k in range(a.frames)]
    preds = [make_prediction(f, a.modes, rng) for f in frames]
    native_in = [wire.encode(f) for f in frames]
    ros_in = [types.serialize(t_enc.encode(f), types.TRACKED_OBJECTS_WIRE) for f in frames]
    att = keys.encode_attachment(keys.Attachment(1, time.time_ns(), bytes(16)))
    decoder, encoder = mapping.TrackedObjectsDecoder(), mapping.PredictedObjectsEncoder()
    gid = bytes(16)

    def native(k):
        wire.decode(native_in[k])
        wire.encode(preds[k])

    def ros2(k):
        keys.decode_attachment(att)
        msg = types.deserialize(ros_in[k], types.TRACKED_OBJECTS_WIRE)
        _frame, ctx = decoder.decode(msg, "bench", k)
        out, sigma = encoder.encode(preds[k], ctx)     # the decoder's ids are 0..N-1 too (first sight order)
        types.serialize(out, types.PREDICTED_OBJECTS_WIRE)
        types.serialize(sigma, types.PATH_SIGMA)
        keys.encode_attachment(keys.Attachment(k + 1, time.time_ns(), gid))
        keys.encode_attachment(keys.Attachment(k + 1, time.time_ns(), gid))

    for fn in (native, ros2):            # warm-up (rosbags compiles its serializers on first use)
        for k in range(5):
            fn(k)
    frame0, _ = mapping.TrackedObjectsDecoder().decode(types.deserialize(ros_in[0], types.TRACKED_OBJECTS_WIRE),
                                                        "bench", 0)
    if not np.array_equal(frame0.tracks.track_id, preds[0].track_id):
        raise SystemExit("bench_ros2: the decoder's track ids do not match the predictions' (the check is void)")
    if encoder.counts:
        raise SystemExit(f"bench_ros2: objects fell back to constant velocity {dict(encoder.counts)}")
    times = {"native": [], "ros2": []}
    cpu = {"native": [], "ros2": []}
    gc.collect()
    for k in range(a.frames):            # interleaved: both see the same machine load
        for name, fn in (("native", native), ("ros2", ros2)):
            c0, t0 = time.thread_time(), time.perf_counter()
            fn(k)
            times[name].append(time.perf_counter() - t0)
            cpu[name].append(time.thread_time() - c0)
    diff = np.asarray(times["ros2"]) - np.asarray(times["native"])
    cpu_diff = np.asarray(cpu["ros2"]) - np.asarray(cpu["native"])
    size_native = np.mean([len(b) for b in native_in]) + np.mean([len(wire.encode(q)) for q in preds[:10]])
    size_ros = np.mean([len(b) for b in ros_in])
    print(f"{a.objects} objects, {a.modes} modes, {a.frames} frames (per frame, ms)")
    print(f"  native wire  decode+encode           {ms(times['native'])}")
    print(f"  ros2         decode+map+map+encode   {ms(times['ros2'])}")
    print(f"  added by ros2 (paired difference)    {ms(diff)}")
    print(f"  thread CPU: native {ms(cpu['native'])}; ros2 {ms(cpu['ros2'])}; added {ms(cpu_diff)}")
    print(f"  load average {' '.join(f'{v:.2f}' for v in os.getloadavg())} (2 shared cores: wall figures are noisy)")
    print(f"  message bytes: native in+out {size_native:.0f}; TrackedObjects in {size_ros:.0f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
