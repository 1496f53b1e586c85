"""Three processes over Zenoh as rmw_zenoh carries Autoware's objects: a TrackedObjects publisher
(the US-101 clip as CDR on the rmw_zenoh key, with attachments) -> ``hit-edge run --source ros2
--sink ros2`` -> a subscriber decoding every PredictedObjects message with ``rosbags``.

The router is embedded in the test process on a free port; the three others are its clients
(multicast scouting off: ``ZenohConfig``). Every process has a deadline and is killed if it
outlives it. The runtime answers every frame (``loop.answer="every"``) so the check is exact.
"""
from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from hit import paths
from transports.zenoh_io import EmbeddedRouter, pick_free_port
from process_helpers import answer_every_config, kill_all, us101_clip

pytest.importorskip("rosbags")

N_FRAMES = 60
CLIP_START_S = 420.0

PUBLISHER = textwrap.dedent("""
    import sys, time
    from transports.replay import TracksReplaySource
    from transports.zenoh_io import ZenohConfig
    from transports.ros2.zenoh_ros import Ros2Config, Ros2Sink

    endpoint, clip = sys.argv[1], sys.argv[2]
    cfg = Ros2Config(zenoh=ZenohConfig(mode="client", connect=(endpoint,), listen=()))
    with Ros2Sink(cfg) as sink, TracksReplaySource(clip) as src:
        if not sink.wait_for_subscribers(60.0):
            sys.exit("no subscriber matched the TrackedObjects key")
        n = 0
        for frame in src:
            sink.send(frame)
            n += 1
            time.sleep(0.05)
    print(f"published {n} frames", flush=True)
""")

SUBSCRIBER = textwrap.dedent("""
    import json, sys, threading, time
    from transports.zenoh_io import ZenohConfig, open_session
    from transports.ros2 import keys, types
    from transports.ros2.zenoh_ros import Ros2Config

    endpoint, n = sys.argv[1], int(sys.argv[2])
    cfg = Ros2Config(zenoh=ZenohConfig(mode="client", connect=(endpoint,), listen=()))
    key = cfg.key(cfg.out_topic, types.PREDICTED_OBJECTS)
    lock, items = threading.Lock(), []
    def on_sample(s):
        att = s.attachment
        with lock:
            items.append((str(s.key_expr), s.payload.to_bytes(), None if att is None else att.to_bytes()))
    out, seqs = [], []
    with open_session(cfg.zenoh) as session:
        sub = session.declare_subscriber(key, on_sample)
        print("ready", flush=True)
        t_end, last = time.monotonic() + 150.0, None
        while time.monotonic() < t_end and len(out) < n:
            with lock:
                batch, items[:] = list(items), []
            for k, payload, att in batch:
                msg = types.deserialize(payload, types.PREDICTED_OBJECTS)
                seqs.append(keys.decode_attachment(att).sequence_number)
                out.append({"key": k, "stamp": [msg.header.stamp.sec, msg.header.stamp.nanosec],
                            "frame_id": msg.header.frame_id,
                            "ids": [bytes(o.object_id.uuid).hex() for o in msg.objects],
                            "conf_sums": [float(sum(p.confidence for p in o.kinematics.predicted_paths))
                                          for o in msg.objects],
                            "n_paths": [len(o.kinematics.predicted_paths) for o in msg.objects],
                            "n_poses": sorted({len(p.path) for o in msg.objects for p in o.kinematics.predicted_paths}),
                            "step_ns": sorted({p.time_step.sec * 10**9 + p.time_step.nanosec
                                               for o in msg.objects for p in o.kinematics.predicted_paths})})
                last = time.monotonic()
            if last is not None and time.monotonic() - last > 20.0:
                break
            time.sleep(0.01)
        sub.undeclare()
    print(json.dumps({"messages": out, "seqs": seqs}), flush=True)
""")


@pytest.fixture(scope="module")
def clip(tmp_path_factory, us101_path):
    """N_FRAMES frames of the US-101 extract from CLIP_START_S, as an .npz the publisher plays,
    and the frames a local replay of it yields (what the runtime must answer)."""
    return us101_clip(us101_path, CLIP_START_S, N_FRAMES, tmp_path_factory.mktemp("ros2_roundtrip"))


def test_tracked_objects_in_predicted_objects_out_three_processes(clip, tmp_path):
    from transports.ros2.mapping import track_uuid

    clip_path, frames = clip
    cfg = answer_every_config(tmp_path / "edge.json", paths.RUNTIME_ONNX)
    sub = rt = pub = None
    with EmbeddedRouter(pick_free_port()) as router:
        ep = router.endpoint
        try:
            sub = subprocess.Popen([sys.executable, "-c", SUBSCRIBER, ep, str(N_FRAMES)], stdout=subprocess.PIPE,
                                   stderr=subprocess.PIPE, text=True, cwd=paths.REPO_ROOT)
            assert sub.stdout.readline().strip() == "ready", sub.stderr.read()
            rt = subprocess.Popen([sys.executable, "-m", "hit.cli", "run", "--source", "ros2", "--sink", "ros2",
                                   "--connect", ep, "--zenoh-mode", "client", "--config", str(cfg),
                                   "--idle-timeout", "8"],
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=paths.REPO_ROOT)
            pub = subprocess.Popen([sys.executable, "-c", PUBLISHER, ep, str(clip_path)], stdout=subprocess.PIPE,
                                   stderr=subprocess.PIPE, text=True, cwd=paths.REPO_ROOT)
            pub_out, pub_err = pub.communicate(timeout=150)
            sub_out, sub_err = sub.communicate(timeout=180)
            _, rt_err = rt.communicate(timeout=60)
        finally:
            kill_all(pub, sub, rt)
    assert pub.returncode == 0, pub_err + pub_out
    assert f"published {N_FRAMES} frames" in pub_out
    assert sub.returncode == 0, sub_err
    assert rt.returncode == 0, rt_err
    assert f"answered {N_FRAMES} of {N_FRAMES} frames" in rt_err, rt_err

    got = json.loads(sub_out.strip().splitlines()[-1])
    msgs = got["messages"]
    assert len(msgs) == N_FRAMES
    assert got["seqs"] == list(range(1, N_FRAMES + 1))       # the runtime's publisher attachment counts from 1
    assert {m["key"] for m in msgs} == {
        "0/perception/object_recognition/objects/autoware_perception_msgs::msg::dds_::PredictedObjects_/"
        "RIHS01_b63151309c3323bb6e3f09c54b3358aa53a8e66937a1cde15c5d5ede1ef80a08"}
    n_multi = 0
    for f, m in zip(frames, msgs):
        sec = int(np.floor(f.t))
        assert m["stamp"][0] == sec and abs(m["stamp"][1] * 1e-9 - (f.t - sec)) < 1e-6
        assert m["frame_id"] == "map"
        want = [track_uuid(f.source, int(t)).hex() for t in f.tracks.track_id]
        assert m["ids"] == want                                # one PredictedObject per input object, in order
        assert all(abs(s - 1.0) <= 1e-6 for s in m["conf_sums"]), m["conf_sums"]
        assert all(k >= 1 for k in m["n_paths"])
        assert m["n_poses"] == [25] and m["step_ns"] == [200_000_000]
        n_multi += sum(k > 1 for k in m["n_paths"])
    assert n_multi > 0.3 * sum(len(f) for f in frames)       # the model answers (several modes), not only CV
