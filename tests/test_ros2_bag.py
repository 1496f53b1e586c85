"""rosbag2: the real ARS408 CAN log converted into a TrackedObjects bag, replayed through
``hit-edge run --source rosbag: --sink rosbag:``, the written PredictedObjects bag read back with
``rosbags``; sqlite3 storage; bad input in a bag; and the Foxglove MCAP scene read with ``mcap``."""
from __future__ import annotations

import subprocess
import sys
import time

import numpy as np
import pytest

pytest.importorskip("rosbags")

from hit import paths  # noqa: E402
from transports.frames import DT_S, HORIZON, MAX_MODES, PredictionFrame, TrackFrame  # noqa: E402
from transports.ros2 import types  # noqa: E402
from transports.ros2.bag import RosbagSink, RosbagSource, convert_recording  # noqa: E402
from transports.replay import open_replay  # noqa: E402
from transports.ros2.zenoh_ros import PREDICTED_TOPIC, SIGMA_TOPIC, TRACKED_TOPIC  # noqa: E402

ARS408_CYCLES = 515        # complete object-list cycles in the shipped log (hit.paths.ars408_log)


def _read(bag) -> dict[str, list]:
    from rosbags.rosbag2 import Reader

    out: dict[str, list] = {}
    with Reader(bag) as reader:
        for conn, ts, raw in reader.messages():
            out.setdefault(conn.topic, []).append((conn.msgtype, ts, raw))
    return out


@pytest.fixture(scope="module")
def ars408_bag(tmp_path_factory):
    out = tmp_path_factory.mktemp("bags") / "ars408-tracked"
    proc = subprocess.run([sys.executable, "-m", "hit.cli", "bag", "convert", str(paths.ars408_log()), str(out),
                           "--no-progress"], capture_output=True, text=True, timeout=300, cwd=paths.REPO_ROOT)
    assert proc.returncode == 0, proc.stderr
    assert f"wrote {ARS408_CYCLES} TrackedObjects messages" in proc.stderr
    with open_replay(paths.ars408_log()) as src:
        frames = list(src)
    return out, frames


def test_the_converted_ars408_bag_holds_every_radar_cycle(ars408_bag):
    bag, frames = ars408_bag
    got = _read(bag)
    assert list(got) == [TRACKED_TOPIC]
    msgs = got[TRACKED_TOPIC]
    assert len(msgs) == len(frames) == ARS408_CYCLES
    for (msgtype, ts, raw), f in zip(msgs, frames):
        assert msgtype == types.TRACKED_OBJECTS
        m = types.deserialize(raw, types.TRACKED_OBJECTS)
        assert len(m.objects) == len(f)
        assert ts == m.header.stamp.sec * 10**9 + m.header.stamp.nanosec
        xs = sorted(o.kinematics.pose_with_covariance.pose.position.x for o in m.objects)
        np.testing.assert_allclose(xs, np.sort(f.tracks.x), atol=1e-9)


def test_the_bag_replays_through_the_runtime_and_its_answers_read_back(ars408_bag, tmp_path):
    bag, frames = ars408_bag
    out = tmp_path / "predicted"
    proc = subprocess.run([sys.executable, "-m", "hit.cli", "run", "--source", f"rosbag:{bag}",
                           "--sink", f"rosbag:{out}", "--model", str(paths.FP32_ONNX)],
                          capture_output=True, text=True, timeout=600, cwd=paths.REPO_ROOT)
    assert proc.returncode == 0, proc.stderr
    assert f"answered {ARS408_CYCLES} of {ARS408_CYCLES} frames" in proc.stderr, proc.stderr
    got = _read(out)
    assert sorted(got) == [PREDICTED_TOPIC, SIGMA_TOPIC]
    tracked = [types.deserialize(raw, types.TRACKED_OBJECTS) for _, _, raw in _read(bag)[TRACKED_TOPIC]]
    preds, sigmas = got[PREDICTED_TOPIC], got[SIGMA_TOPIC]
    assert len(preds) == len(sigmas) == ARS408_CYCLES
    n_model = 0
    for (msgtype, _, raw), (_, _, sraw), src in zip(preds, sigmas, tracked):
        assert msgtype == types.PREDICTED_OBJECTS
        m = types.deserialize(raw, types.PREDICTED_OBJECTS)
        s = types.deserialize(sraw, types.PATH_SIGMA)
        assert (m.header.stamp.sec, m.header.stamp.nanosec) == (src.header.stamp.sec, src.header.stamp.nanosec)
        assert [bytes(o.object_id.uuid) for o in m.objects] == [bytes(o.object_id.uuid) for o in src.objects]
        for o in m.objects:
            paths_ = o.kinematics.predicted_paths
            assert abs(sum(p.confidence for p in paths_) - 1.0) <= 1e-6
            assert all(len(p.path) == HORIZON for p in paths_)
            n_model += len(paths_) > 1
        assert [d.size for d in s.layout.dim][0] == len(m.objects)
    assert n_model > 0


def test_sqlite3_storage_and_a_malformed_message_in_a_bag(tmp_path):
    """A bag with one broken message among good ones: the source counts it and goes on."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    bag = tmp_path / "mixed"
    frames = [TrackFrame.from_rows("rec", 100.0 + 0.1 * k, k, track_id=[1, 2], x=[0.0 + k, 5.0], y=[0.0, 3.0],
                                   vx=[10.0, 0.0], vy=[0.0, 1.0]) for k in range(3)]
    from transports.ros2.mapping import TrackedObjectsEncoder

    enc = TrackedObjectsEncoder()
    store = types.typestore("jazzy")
    with Writer(bag, version=9, storage_plugin=StoragePlugin.SQLITE3) as w:
        conn = w.add_connection(TRACKED_TOPIC, types.TRACKED_OBJECTS, typestore=store)
        for k, f in enumerate(frames):
            raw = types.serialize(enc.encode(f), types.TRACKED_OBJECTS_WIRE)
            w.write(conn, 10**9 * (k + 1), raw if k != 1 else raw[:37])
    with RosbagSource(bag) as src:
        got = list(src)
    assert [len(f) for f in got] == [2, 2]
    assert src.dropped["malformed CDR"] == 1
    assert src.exhausted


def test_a_bag_without_the_topic_is_refused_with_its_topics(tmp_path, ars408_bag):
    from hit.errors import ConfigError

    bag, _ = ars408_bag
    with pytest.raises(ConfigError, match="has no topic '/other'"):
        RosbagSource(bag, topic="/other").open()
    with pytest.raises(ConfigError, match="no such bag"):
        RosbagSource(tmp_path / "none").open()


def test_convert_then_replay_through_the_library_is_lossless(tmp_path):
    frames = [TrackFrame.from_rows("rec", 50.0 + 0.2 * k, k, track_id=[3, 4, 5], x=[1.0, 2.0, 3.0 + k],
                                   y=[4.0, 5.0, 6.0], vx=[1.0, 0.0, -2.0], vy=[0.5, 1.0, 0.0],
                                   length=[4.0, np.nan, 10.0], width=[2.0, np.nan, 2.5]) for k in range(5)]

    class _List:
        """A finite source of ``frames``."""

        def __init__(self):
            self.dropped = {}

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            pass

        def __iter__(self):
            return iter(frames)

    assert convert_recording(_List(), tmp_path / "b", progress=False) == 5
    with RosbagSource(tmp_path / "b") as src:
        got = list(src)
    assert len(got) == 5
    for a, b in zip(frames, got):
        assert b.t == pytest.approx(a.t, abs=1e-9)
        for col in ("x", "y", "vx", "vy", "length", "width"):
            np.testing.assert_allclose(getattr(b.tracks, col), getattr(a.tracks, col), atol=1e-9)


def _prediction(n=3, m=3, t=10.0, seq=0):
    probs = np.zeros((n, MAX_MODES), np.float32)
    probs[:, :m] = 1.0 / m
    points = np.zeros((n, MAX_MODES, HORIZON, 5), np.float32)
    tk = DT_S * np.arange(1, HORIZON + 1)
    for k in range(m):
        points[:, k, :, 0] = 10 * tk
        points[:, k, :, 1] = k * tk
        points[:, k, :, 2:4] = (0.5 + tk)[:, None]
    return PredictionFrame("rec", t, seq, track_id=np.arange(n), t_obj=np.full(n, t), cv_fallback=np.zeros(n, bool),
                           n_modes=np.full(n, m), probs=probs, points=points)


def test_the_foxglove_scene_opens_with_the_mcap_reader(tmp_path):
    pytest.importorskip("foxglove")
    from mcap.reader import make_reader

    from transports.ros2.foxglove import SceneWriter, ellipse

    path = tmp_path / "scene.mcap"
    with SceneWriter(path) as w:
        for k in range(4):
            w.write(_prediction(t=10.0 + 0.1 * k, seq=k), {0: (0.0, 0.0, 0.0, 4.5, 1.8)})
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert {s.name for s in summary.schemas.values()} == {"foxglove.SceneUpdate"}
        assert [c.topic for c in summary.channels.values()] == ["/hit_edge/predictions"]
        assert summary.statistics.message_count == 4
        times = [m.log_time for _, _, m in reader.iter_messages()]
    assert times == [int(round((10.0 + 0.1 * k) * 1e9)) for k in range(4)]
    # the 1-sigma ellipse: on it, x^T C^-1 x = 1
    sx, sy, rho = 2.0, 0.5, 0.6
    pts = ellipse(sx, sy, rho)
    cov = np.array([[sx * sx, rho * sx * sy], [rho * sx * sy, sy * sy]])
    np.testing.assert_allclose(np.einsum("ni,ij,nj->n", pts, np.linalg.inv(cov), pts), 1.0, rtol=1e-9)


def test_a_prediction_sink_bag_without_a_source_context(tmp_path):
    out = tmp_path / "pred"
    with RosbagSink(out, storage="sqlite3") as sink:
        sink.send(_prediction())
    got = _read(out)
    m = types.deserialize(got[PREDICTED_TOPIC][0][2], types.PREDICTED_OBJECTS)
    assert len(m.objects) == 3 and all(len(o.kinematics.predicted_paths) == 3 for o in m.objects)
    assert m.header.stamp.sec == 10


def _fcd_file(path, n_vehicles=5, n_steps=30):
    lines = ['<?xml version="1.0" encoding="UTF-8"?>', "<fcd-export>"]
    for k in range(n_steps):
        t = 0.1 * k
        lines.append(f'    <timestep time="{t:.2f}">')
        for v in range(n_vehicles):
            speed = 20.0 + v
            lines.append(f'        <vehicle id="flow.{v}" x="{10.0 + 15.0 * v + speed * t:.2f}" y="{-1.6 - 3.2 * (v % 3):.2f}" '
                         f'angle="90.00" type="car" speed="{speed:.2f}" pos="0" lane="E0_{v % 3}" slope="0.00"/>')
        lines.append("    </timestep>")
    lines.append("</fcd-export>")
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.mark.parametrize("kind", ["sumo-fcd", "ngsim-csv"])
def test_convert_other_recordings(kind, tmp_path, us101_path):
    """SUMO FCD and an NGSIM CSV convert through the CLI into as many TrackedObjects as the replay
    has frames, with the replay's object counts."""
    if kind == "sumo-fcd":
        src = _fcd_file(tmp_path / "fcd.xml")
    else:
        import gzip

        with gzip.open(us101_path, "rt") as f:
            head = [next(f) for _ in range(2001)]      # the header and 2000 rows
        src = tmp_path / "us101-head.csv"
        src.write_text("".join(head))
    with open_replay(src) as rp:
        frames = list(rp)
    out = tmp_path / "bag"
    proc = subprocess.run([sys.executable, "-m", "hit.cli", "bag", "convert", str(src), str(out), "--storage",
                           "sqlite3", "--no-progress"], capture_output=True, text=True, timeout=300,
                          cwd=paths.REPO_ROOT)
    assert proc.returncode == 0, proc.stderr
    msgs = _read(out)[TRACKED_TOPIC]
    assert len(msgs) == len(frames) > 10
    assert [len(types.deserialize(raw, types.TRACKED_OBJECTS).objects) for _, _, raw in msgs] == \
        [len(f) for f in frames]


def _scene_updates(path):
    """The SceneUpdate messages of an MCAP file, decoded with the protobuf schema it carries."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        reader = make_reader(f)
        schema = next(iter(reader.get_summary().schemas.values()))
        pool = descriptor_pool.DescriptorPool()
        for fd in descriptor_pb2.FileDescriptorSet.FromString(schema.data).file:
            pool.Add(fd)
        cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))
        return [cls.FromString(m.data) for _, _, m in reader.iter_messages()]


def test_the_scene_has_an_entity_per_object_a_line_per_mode_and_the_ellipses(tmp_path):
    pytest.importorskip("foxglove")
    pytest.importorskip("google.protobuf")
    from transports.ros2.foxglove import SceneWriter

    pred = _prediction(n=3, m=3)
    probs = np.zeros((3, MAX_MODES), np.float32)
    probs[:, :3] = [0.6, 0.3, 0.1]
    pred = PredictionFrame(pred.source, pred.t, pred.seq, track_id=pred.track_id, t_obj=pred.t_obj,
                           cv_fallback=pred.cv_fallback, n_modes=pred.n_modes, probs=probs, points=pred.points)
    with SceneWriter(tmp_path / "s.mcap", min_alpha=0.15) as w:
        w.write(pred, {0: (0.0, 0.0, 0.0, 4.5, 1.8), 1: (0.0, 0.0, 0.0, float("nan"), float("nan"))})
    (update,) = _scene_updates(tmp_path / "s.mcap")
    assert [e.id for e in update.entities] == ["0", "1", "2"]
    strip, loop = 0, 1                                       # foxglove LinePrimitive.Type
    for e in update.entities:
        strips = [ln for ln in e.lines if ln.type == strip]
        loops = [ln for ln in e.lines if ln.type == loop]
        assert len(strips) == 3 and len(loops) == 9          # one per mode; 1/3/5 s per mode
        assert [round(ln.color.a, 6) for ln in strips] == [0.6, 0.3, 0.15]      # probability, at least min_alpha
        # an ellipse of the 5 s point of mode 1 circles that point
        centre = pred.points[int(e.id), 1, 24, :2]
        pts = np.array([[p.x, p.y] for p in loops[5].points])
        np.testing.assert_allclose(pts.mean(axis=0), centre, atol=1e-4)
    # a strip starts at the object's position where it is known, then runs through the 25 points
    assert [len(e.lines[0].points) for e in update.entities] == [26, 26, 25]
    assert [len(e.cubes) for e in update.entities] == [1, 0, 0]   # a box only where length and width are known


def test_the_demo_recorder_writes_each_answer_with_its_frame(tmp_path):
    pytest.importorskip("foxglove")
    pytest.importorskip("google.protobuf")
    from transports.ros2.foxglove import DemoRecorder
    from transports.zenoh_io import EmbeddedRouter, ZenohSink, open_session, pick_free_port

    with EmbeddedRouter(pick_free_port()) as router:
        cfg = router.client_config()
        with open_session(cfg) as session:
            rec = DemoRecorder(session, tmp_path / "demo.mcap")
            with ZenohSink(cfg) as sink:
                key = f"{cfg.predictions_prefix}/rec"
                assert sink.wait_for_subscribers(key, 10.0)
                for k in range(3):
                    frame = TrackFrame.from_rows("rec", 10.0 + 0.1 * k, k, track_id=[0, 1, 2], x=[5.0, 6.0, 7.0],
                                                 y=[1.0, 2.0, 3.0], vx=[1.0, 1.0, 1.0])
                    sink.send(frame)
                    sink.send(_prediction(t=frame.t, seq=k))
                for _ in range(200):            # the samples cross the router, then the worker thread
                    if rec.scene.messages == 3:
                        break
                    time.sleep(0.05)
            assert rec.close() == 3
    updates = _scene_updates(tmp_path / "demo.mcap")
    assert len(updates) == 3
    first = updates[0].entities[0].lines[0].points[0]
    assert (first.x, first.y) == (5.0, 1.0)                 # the strip starts at the object's position
