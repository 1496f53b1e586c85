"""TrackedObjects <-> TrackFrame and PredictionFrame -> PredictedObjects, through real CDR
(``rosbags``), and bad input counted by reason without a crash."""
from __future__ import annotations

import math
from collections import Counter

import numpy as np
import pytest

pytest.importorskip("rosbags")

from hit.schema import ObjectClass  # noqa: E402
from transports.frames import DT_S, HORIZON, MAX_MODES, PredictionFrame, TrackFrame  # noqa: E402
from transports.ros2 import keys, mapping, types  # noqa: E402
from transports.ros2.zenoh_ros import Ros2Config, Ros2Source  # noqa: E402


def _frame(t=1_700_000_000.25, seq=0, n=4, rng=None):
    rng = rng or np.random.default_rng(0)
    heading = rng.uniform(-math.pi, math.pi, n)
    speed = rng.uniform(1, 30, n)
    return TrackFrame.from_rows(
        "rec", t, seq, track_id=np.arange(10, 10 + n), x=rng.uniform(-100, 100, n), y=rng.uniform(-100, 100, n),
        vx=speed * np.cos(heading), vy=speed * np.sin(heading), ax=rng.normal(0, 1, n), ay=rng.normal(0, 1, n),
        heading=heading, length=np.r_[4.5, np.nan, 12.0, 5.0][:n], width=np.r_[1.8, np.nan, 2.5, 2.0][:n],
        cls=np.r_[int(ObjectClass.CAR), int(ObjectClass.UNKNOWN), int(ObjectClass.TRUCK),
                  int(ObjectClass.MOTORCYCLE)][:n])


def _real(msg, wire=types.TRACKED_OBJECTS_WIRE, real=types.TRACKED_OBJECTS):
    """A wire-twin message as the Autoware type (through its CDR bytes)."""
    return types.deserialize(types.serialize(msg, wire), real)


def _wire(msg, real=types.TRACKED_OBJECTS, wire=types.TRACKED_OBJECTS_WIRE):
    """An Autoware message as its wire twin (through its CDR bytes)."""
    return types.deserialize(types.serialize(msg, real), wire)


def test_recording_frame_survives_tracked_objects_cdr():
    f = _frame()
    msg = _real(mapping.TrackedObjectsEncoder().encode(f))
    assert msg.header.frame_id == "map" and msg.header.stamp.sec == 1_700_000_000
    assert msg.header.stamp.nanosec == 250_000_000
    got, ctx = mapping.TrackedObjectsDecoder().decode(_wire(msg), "in", 0)
    a, b = f.tracks, got.tracks
    for col in ("x", "y", "vx", "vy", "ax", "ay", "heading", "length", "width"):
        np.testing.assert_allclose(getattr(b, col), getattr(a, col), atol=1e-9, err_msg=col)
    assert b.cls.tolist() == a.cls.tolist()
    assert got.t == pytest.approx(f.t, abs=1e-9)
    # the twist on the wire is in the object's frame: forward speed, no sideways part
    tw = msg.objects[0].kinematics.twist_with_covariance.twist.linear
    assert tw.x == pytest.approx(math.hypot(a.vx[0], a.vy[0])) and tw.y == pytest.approx(0.0, abs=1e-9)
    assert [bytes(o.object_id.uuid) for o in msg.objects] == [mapping.track_uuid("rec", t) for t in a.track_id]
    assert [o.track_id for o in ctx.objects] == b.track_id.tolist() == [0, 1, 2, 3]


def test_uuids_keep_their_track_id_and_a_class_change_restarts_the_track():
    enc, dec = mapping.TrackedObjectsEncoder(), mapping.TrackedObjectsDecoder()
    f0 = _frame(seq=0)
    first, _ = dec.decode(_wire(_real(enc.encode(f0))), "in", 0)
    m1 = _real(enc.encode(_frame(t=f0.t + 0.1, seq=1)))
    m1.objects[2].classification[0].label = mapping.BUS     # the tracker relabels the truck a bus
    second, _ = dec.decode(_wire(m1), "in", 1)
    assert second.tracks.track_id.tolist()[:2] == first.tracks.track_id.tolist()[:2]
    assert second.tracks.track_id[2] not in first.tracks.track_id
    assert dec.counts["uuid changed class: track restarted"] == 1


def _prediction(frame: TrackFrame, n_modes=3, seed=1):
    rng = np.random.default_rng(seed)
    n = len(frame)
    probs = np.zeros((n, MAX_MODES), np.float32)
    probs[:, :n_modes] = rng.dirichlet(np.ones(n_modes), n) * 0.9          # cut modes: they sum to 0.9
    points = np.zeros((n, MAX_MODES, HORIZON, 5), np.float32)
    tk = DT_S * np.arange(1, HORIZON + 1)
    tr = frame.tracks
    for i in range(n):
        for k in range(n_modes):
            points[i, k, :, 0] = tr.x[i] + tr.vx[i] * tk + k
            points[i, k, :, 1] = tr.y[i] + tr.vy[i] * tk
            points[i, k, :, 2] = 0.1 * tk
            points[i, k, :, 3] = 0.2 * tk
            points[i, k, :, 4] = 0.3
    return PredictionFrame(frame.source, frame.t, frame.seq, track_id=tr.track_id, t_obj=tr.t,
                           cv_fallback=np.zeros(n, bool), n_modes=np.full(n, n_modes), probs=probs, points=points)


def test_predicted_objects_copy_the_input_and_carry_one_path_per_mode():
    f = _frame()
    dec = mapping.TrackedObjectsDecoder()
    tracked = _real(mapping.TrackedObjectsEncoder().encode(f))
    frame, ctx = dec.decode(_wire(tracked), "in", 0)
    counts = Counter()
    msg, sigma = mapping.PredictedObjectsEncoder(counts=counts).encode(_prediction(frame), ctx)
    msg = _real(msg, types.PREDICTED_OBJECTS_WIRE, types.PREDICTED_OBJECTS)
    sigma = types.deserialize(types.serialize(sigma, types.PATH_SIGMA), types.PATH_SIGMA)
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (tracked.header.stamp.sec, tracked.header.stamp.nanosec)
    assert len(msg.objects) == len(tracked.objects) == 4
    for src, out in zip(tracked.objects, msg.objects):
        assert bytes(out.object_id.uuid) == bytes(src.object_id.uuid)
        assert [c.label for c in out.classification] == [c.label for c in src.classification]
        assert out.shape.dimensions.x == src.shape.dimensions.x and out.shape.dimensions.y == src.shape.dimensions.y
        assert out.kinematics.initial_pose_with_covariance.pose.position.x == \
            src.kinematics.pose_with_covariance.pose.position.x
        paths = out.kinematics.predicted_paths
        assert len(paths) == 3
        assert sum(p.confidence for p in paths) == pytest.approx(1.0, abs=1e-6)
        yaw = mapping.yaw_of(src.kinematics.pose_with_covariance.pose.orientation)
        for k, p in enumerate(paths):
            assert len(p.path) == 25 and (p.time_step.sec, p.time_step.nanosec) == (0, 200_000_000)
            # mode k is the straight line along the velocity shifted k metres in x: after the first
            # step (which jumps sideways for k > 0) every pose faces along the velocity
            for pose in p.path[(k > 0):]:
                assert math.cos(mapping.yaw_of(pose.orientation) - yaw) == pytest.approx(1.0, abs=1e-6)
            if k > 0:
                first = p.path[0].position
                p0 = src.kinematics.pose_with_covariance.pose.position
                step_yaw = math.atan2(first.y - p0.y, first.x - p0.x)
                assert math.cos(mapping.yaw_of(p.path[0].orientation) - step_yaw) == pytest.approx(1.0, abs=1e-6)
    assert not counts
    dims = [(d.label, d.size) for d in sigma.layout.dim]
    assert dims == [("object", 4), ("path", 3), ("point", 25), ("sigma_x,sigma_y,rho", 3)]
    arr = np.asarray(sigma.data).reshape(4, 3, 25, 3)
    tk = DT_S * np.arange(1, HORIZON + 1)
    np.testing.assert_allclose(arr[2, 1, :, 0], 0.1 * tk, rtol=1e-6)
    np.testing.assert_allclose(arr[2, 1, :, 2], 0.3, rtol=1e-6)


def test_unserved_classes_and_absurd_covariances_get_constant_velocity_and_say_so():
    f = _frame()
    flat = mapping.TrackedObjectsEncoder().encode(f)
    flat.objects[0].classification[0].label = mapping.PEDESTRIAN
    flat.objects[1].kinematics[7 + 0] = 1e9     # pose covariance[0] (x): a 31 km standard deviation
    flat.objects[3].kinematics[7 + 7] = -1.0    # pose covariance[7] (y)
    tracked = _real(flat)
    assert tracked.objects[1].kinematics.pose_with_covariance.covariance[0] == 1e9
    dec = mapping.TrackedObjectsDecoder()
    frame, ctx = dec.decode(_wire(tracked), "in", 0)
    assert len(frame) == 2           # the pedestrian stays as a neighbour; the absurd two are left out
    assert dec.counts == Counter({"cv: class not served": 1, "cv: absurd covariance": 2})
    counts = Counter()
    msg, _ = mapping.PredictedObjectsEncoder(counts=counts).encode(_prediction(frame), ctx)
    msg = _real(msg, types.PREDICTED_OBJECTS_WIRE, types.PREDICTED_OBJECTS)
    paths = [o.kinematics.predicted_paths for o in msg.objects]
    assert [len(p) for p in paths] == [1, 1, 3, 1]
    assert all(p[0].confidence == 1.0 for p in (paths[0], paths[1], paths[3]))
    ped = tracked.objects[0].kinematics
    v = math.hypot(ped.twist_with_covariance.twist.linear.x, ped.twist_with_covariance.twist.linear.y)
    p0, p_last = ped.pose_with_covariance.pose.position, paths[0][0].path[-1].position
    assert math.hypot(p_last.x - p0.x, p_last.y - p0.y) == pytest.approx(v * DT_S * HORIZON, rel=1e-9)


def test_without_a_context_the_objects_come_from_the_prediction():
    f = _frame()
    msg, _ = mapping.PredictedObjectsEncoder().encode(_prediction(f), None)
    msg = _real(msg, types.PREDICTED_OBJECTS_WIRE, types.PREDICTED_OBJECTS)
    assert [bytes(o.object_id.uuid) for o in msg.objects] == [mapping.track_uuid("prediction", t)
                                                              for t in f.tracks.track_id]
    assert all(abs(sum(p.confidence for p in o.kinematics.predicted_paths) - 1) < 1e-6 for o in msg.objects)


def _source():
    return Ros2Source(Ros2Config())


def _payload():
    return types.serialize(mapping.TrackedObjectsEncoder().encode(_frame()), types.TRACKED_OBJECTS_WIRE)


def _attachment():
    return keys.encode_attachment(keys.Attachment(1, 2, bytes(16)))


def test_bad_samples_are_counted_by_reason_never_raised():
    src = _source()
    key = src.key
    wrong_hash = key.rsplit("/", 1)[0] + "/RIHS01_" + "0" * 64
    humble = key.rsplit("/", 1)[0] + "/TypeHashNotSupported"
    wrong_type = key.replace("TrackedObjects_", "DetectedObjects_")
    good = _payload()
    assert src.accept(wrong_hash, good, _attachment()) is None
    assert src.accept(humble, good, _attachment()) is None
    assert src.accept(wrong_type, good, _attachment()) is None
    assert src.accept(key, good[:len(good) // 2], _attachment()) is None
    assert src.accept(key, b"\x00\x01", _attachment()) is None
    assert src.accept(key, good, b"\x01\x02\x03") is None
    assert src.dropped == Counter({"type hash mismatch": 2, "type name mismatch": 1, "malformed CDR": 2,
                                   "attachment unknown": 1})
    frame = src.accept(key, good, None)                 # usable data without an attachment: used, counted
    assert frame is not None and len(frame) == 4
    assert src.counts["attachment missing: message used"] == 1
    assert src.contexts.pop(frame.source, frame.seq) is not None


def test_corrupted_cdr_never_crashes_the_source():
    src = _source()
    good = bytearray(_payload())
    rng = np.random.default_rng(3)
    n_frames = 0
    for _ in range(300):
        bad = bytearray(good)
        for pos in rng.integers(4, len(bad), 3):
            bad[pos] = int(rng.integers(0, 256))
        cut = int(rng.integers(4, len(bad) + 1))
        frame = src.accept(src.key, bytes(bad[:cut]), _attachment())
        n_frames += frame is not None
    assert src.dropped["malformed CDR"] + n_frames == 300
    assert src.dropped["malformed CDR"] > 0


def _random_autoware_messages(rng, n_msgs=5):
    """TrackedObjects and PredictedObjects built from the Autoware types themselves, with what the
    flat twins must carry: several classifications, footprints, 1..9 paths of 25 poses, odd frame ids."""
    T = types.typestore("jazzy").types
    a = "autoware_perception_msgs/msg/"
    g = "geometry_msgs/msg/"

    def pose():
        return T[g + "Pose"](position=T[g + "Point"](**dict(zip("xyz", rng.normal(0, 50, 3)))),
                             orientation=T[g + "Quaternion"](**dict(zip("xyzw", rng.normal(0, 1, 4)))))

    def vec():
        return T[g + "Vector3"](**dict(zip("xyz", rng.normal(0, 5, 3))))

    def common():
        classes = [T[a + "ObjectClassification"](label=int(rng.integers(0, 12)), probability=float(rng.random()))
                   for _ in range(int(rng.integers(0, 4)))]
        shape = T[a + "Shape"](type=int(rng.integers(0, 3)), footprint=T[g + "Polygon"](points=[
            T[g + "Point32"](x=float(rng.normal()), y=float(rng.normal()), z=0.0) for _ in range(int(rng.integers(0, 5)))]),
            dimensions=vec())
        return T["unique_identifier_msgs/msg/UUID"](uuid=rng.integers(0, 256, 16).astype(np.uint8)), classes, shape

    def header(k):
        return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=int(rng.integers(0, 2**31)),
                                                                              nanosec=int(rng.integers(0, 10**9))),
                                        frame_id="m" * k)

    out = []
    for k in range(n_msgs):
        tracked, predicted = [], []
        for _ in range(int(rng.integers(0, 6))):
            uid, classes, shape = common()
            pwc = T[g + "PoseWithCovariance"](pose=pose(), covariance=rng.normal(size=36))
            twc = T[g + "TwistWithCovariance"](twist=T[g + "Twist"](linear=vec(), angular=vec()), covariance=rng.normal(size=36))
            awc = T[g + "AccelWithCovariance"](accel=T[g + "Accel"](linear=vec(), angular=vec()), covariance=rng.normal(size=36))
            tracked.append(T[a + "TrackedObject"](object_id=uid, existence_probability=float(rng.random()),
                                                  classification=classes, kinematics=T[a + "TrackedObjectKinematics"](
                pose_with_covariance=pwc, twist_with_covariance=twc, acceleration_with_covariance=awc,
                orientation_availability=int(rng.integers(0, 3)), is_stationary=bool(rng.integers(0, 2))), shape=shape))
            paths = [T[a + "PredictedPath"](path=[pose() for _ in range(HORIZON)], time_step=T[
                "builtin_interfaces/msg/Duration"](sec=int(rng.integers(-5, 5)), nanosec=int(rng.integers(0, 10**9))),
                confidence=float(rng.random())) for _ in range(int(rng.integers(0, MAX_MODES + 1)))]
            predicted.append(T[a + "PredictedObject"](object_id=uid, existence_probability=float(rng.random()),
                                                      classification=classes, kinematics=T[a + "PredictedObjectKinematics"](
                initial_pose_with_covariance=pwc, initial_twist_with_covariance=twc,
                initial_acceleration_with_covariance=awc, predicted_paths=paths), shape=shape))
        out.append((T[a + "TrackedObjects"](header=header(k), objects=tracked),
                    T[a + "PredictedObjects"](header=header(k + 3), objects=predicted)))
    return out


def test_wire_twins_are_byte_identical_to_the_autoware_types():
    """The flat twins the runtime (de)serializes give and read exactly the Autoware CDR bytes."""
    rng = np.random.default_rng(11)
    for tracked, predicted in _random_autoware_messages(rng, 12):
        for msg, real, wire in ((tracked, types.TRACKED_OBJECTS, types.TRACKED_OBJECTS_WIRE),
                                (predicted, types.PREDICTED_OBJECTS, types.PREDICTED_OBJECTS_WIRE)):
            raw = types.serialize(msg, real)
            twin = types.deserialize(raw, wire)
            assert types.serialize(twin, wire) == raw
            assert types.serialize(types.deserialize(raw, real), real) == raw
        for o, t in zip(tracked.objects, types.deserialize(types.serialize(tracked, types.TRACKED_OBJECTS),
                                                           types.TRACKED_OBJECTS_WIRE).objects):
            p = o.kinematics.pose_with_covariance
            assert t.kinematics[0] == p.pose.position.x and t.kinematics[6] == p.pose.orientation.w
            np.testing.assert_array_equal(t.kinematics[7:43], p.covariance)
            np.testing.assert_array_equal(t.kinematics[85:88], [getattr(o.kinematics.acceleration_with_covariance.accel
                                                                        .linear, a) for a in "xyz"])
            assert t.dimensions[1] == o.shape.dimensions.y and len(t.footprint) == len(o.shape.footprint.points)


def test_an_answer_without_modes_or_a_missing_answer_becomes_constant_velocity():
    f = _frame()
    frame, ctx = mapping.TrackedObjectsDecoder().decode(_wire(_real(mapping.TrackedObjectsEncoder().encode(f))),
                                                        "in", 0)
    full = _prediction(frame)
    n_modes = full.n_modes.astype(np.int64).copy()
    n_modes[1] = 0
    pred = PredictionFrame(full.source, full.t, full.seq, track_id=full.track_id[:3], t_obj=full.t_obj[:3],
                           cv_fallback=full.cv_fallback[:3], n_modes=n_modes[:3], probs=full.probs[:3],
                           points=full.points[:3])                 # object 3 not answered at all
    counts = Counter()
    msg, _ = mapping.PredictedObjectsEncoder(counts=counts).encode(pred, ctx)
    msg = _real(msg, types.PREDICTED_OBJECTS_WIRE, types.PREDICTED_OBJECTS)
    assert [len(o.kinematics.predicted_paths) for o in msg.objects] == [3, 1, 3, 1]
    assert counts == Counter({"cv: answered without modes": 1, "cv: not predicted": 1})
    start = msg.objects[1].kinematics.initial_pose_with_covariance.pose.position
    first = msg.objects[1].kinematics.predicted_paths[0].path[0].position
    speed = math.hypot(frame.tracks.vx[1], frame.tracks.vy[1])
    assert math.hypot(first.x - start.x, first.y - start.y) == pytest.approx(speed * DT_S, rel=1e-9)
