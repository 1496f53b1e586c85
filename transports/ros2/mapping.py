"""Autoware objects <-> the runtime's frames.

**In** (``TrackedObjectsDecoder``): one ``TrackedObjects`` message -> one ``TrackFrame`` and the
``FrameContext`` the answer needs (ids, classification, shape, initial state of every object).

=================================  ==============================================================
Autoware field                      hit-edge column
=================================  ==============================================================
``header.stamp``                    frame ``t`` (float64 s since the epoch)
``object_id`` (16-byte UUID)        ``track_id``: a stable int64 per UUID (``UuidTable``, from 0)
``pose.position.x, .y``             ``x, y`` (metres, the message's frame, normally ``map``)
``pose.orientation`` (yaw)          ``heading`` (rad)
``twist.linear.x, .y``              ``vx, vy`` rotated from the object's frame into the map frame
``acceleration.linear.x, .y``       ``ax, ay`` rotated the same way
``classification`` (most probable)  ``cls`` (CAR -> CAR; TRUCK, BUS, TRAILER -> TRUCK;
                                    MOTORCYCLE; BICYCLE; PEDESTRIAN; others -> UNKNOWN)
``shape.dimensions.x, .y``          ``length, width`` (metres; 0 -> NaN, unknown)
=================================  ==============================================================

Autoware gives the twist and acceleration of a tracked object in the object's own frame
(``x`` forward along its orientation), so they are rotated by the yaw into the map frame.

**Out** (``PredictedObjectsEncoder``): one ``PredictionFrame`` + its ``FrameContext`` -> one
``PredictedObjects`` with one ``PredictedObject`` per input object, in input order: ``object_id``,
``existence_probability``, ``classification`` and ``shape`` copied from the input, the input's
pose / twist / acceleration as the initial kinematics, and one ``PredictedPath`` per decoded mode:
25 poses 0.2 s apart (``time_step``), each oriented along the path (the yaw of the step into it;
kept from the previous pose where the step is shorter than 1 mm), ``confidence`` = the mode's
probability renormalised over the decoded modes (they sum to 1). An object the model does not
answer gets one constant-velocity path of confidence 1, counted by reason in ``counts``
(``cv: class not served`` for classes outside ``MappingConfig.served_labels``, ``cv: absurd
covariance``, ``cv: not predicted``).

PredictedPath has no covariance, so the per-point Gaussian goes into a second message of the same
frame (``path_sigma``): a ``std_msgs/Float32MultiArray`` of shape (objects, paths, 25, 3) holding
(sigma_x m, sigma_y m, rho) for the same objects and paths in the same order; paths past an
object's count and constant-velocity answers are 0.

**Wire twins.** Both directions work on ``types.TRACKED_OBJECTS_WIRE`` /
``types.PREDICTED_OBJECTS_WIRE``: the same CDR bytes as the Autoware types (PredictedPath always
has 25 poses here), the fixed-size nested structs as flat fields (UUID ``uint8[16]``; pose, twist and
acceleration with covariance one ``float64[127]``, see ``TrackedObjectsDecoder``; Vector3
``float64[3]``; Duration two integers), so ``rosbags`` reads and writes numpy arrays instead of some
15 000 small message objects per 64-object frame. Anything
reading the bytes with the Autoware definitions gets the same message.

**Bad input** is counted by reason in ``counts`` (a Counter) and never raises: a duplicate
``object_id`` in one message (the later one dropped), a non-finite position (dropped), non-finite
velocity / acceleration or a negative, non-finite or huge position variance (``absurd
covariance``: left out of the model's input, answered by constant velocity), a UUID whose class
changes between messages (``uuid changed class: track restarted``: a new track id, so the
runtime starts its history afresh).
"""
from __future__ import annotations

import math
import uuid as uuidlib
from collections import Counter, OrderedDict
from dataclasses import dataclass, field

import numpy as np

from hit.config_checks import check_fields, checked
from hit.schema import ObjectClass

from ..frames import DT_S, HORIZON, PredictionFrame, TrackFrame
from . import types as rtypes

# autoware_perception_msgs/ObjectClassification labels
UNKNOWN, CAR, TRUCK, BUS, TRAILER, MOTORCYCLE, BICYCLE, PEDESTRIAN, ANIMAL = range(9)
#: Autoware label -> hit.schema.ObjectClass
LABEL_TO_CLASS = {CAR: ObjectClass.CAR, TRUCK: ObjectClass.TRUCK, BUS: ObjectClass.TRUCK,
                  TRAILER: ObjectClass.TRUCK, MOTORCYCLE: ObjectClass.MOTORCYCLE, BICYCLE: ObjectClass.BICYCLE,
                  PEDESTRIAN: ObjectClass.PEDESTRIAN}
#: hit.schema.ObjectClass -> Autoware label (recordings converted to TrackedObjects)
CLASS_TO_LABEL = {ObjectClass.UNKNOWN: UNKNOWN, ObjectClass.CAR: CAR, ObjectClass.TRUCK: TRUCK,
                  ObjectClass.MOTORCYCLE: MOTORCYCLE, ObjectClass.BICYCLE: BICYCLE,
                  ObjectClass.PEDESTRIAN: PEDESTRIAN}
#: the labels the shipped models answer: road vehicles, and UNKNOWN because the recordings they were
#: trained on (NGSIM US-101 extract, SUMO) carry no class -- every training object was UNKNOWN
VEHICLE_LABELS = (UNKNOWN, CAR, TRUCK, BUS, TRAILER, MOTORCYCLE)
#: namespace of the UUIDs given to track ids of recordings (uuid5 of "<source>/<track_id>")
TRACK_UUID_NAMESPACE = uuidlib.uuid5(uuidlib.NAMESPACE_URL, "urn:hit-edge:track")
#: the fields of one point of the side message, in order
SIGMA_FIELDS = ("sigma_x", "sigma_y", "rho")
#: the wire twins' flat kinematics: pose (7 + 36), twist (6 + 36), acceleration (6 + 36) float64
KINEMATICS_SIZE = 127
POSE, TWIST, ACCEL = slice(0, 43), slice(43, 85), slice(85, 127)


@dataclass(frozen=True)
class MappingConfig:
    """How Autoware objects map onto the runtime's frames.

    frame_id: the frame written in output headers when the input gives none (Autoware: ``map``);
    served_labels: Autoware labels the model answers (others -- bicycles, pedestrians, animals,
    hazards, drivable obstacles -- get constant velocity);
    max_position_std_m: a pose covariance whose x or y standard deviation exceeds this (metres),
    or is negative / non-finite, is absurd; max_tracks: UUIDs remembered (least recently seen
    forgotten past it); height_m: box height written for recordings without one (metres).
    """

    frame_id: str = "map"
    served_labels: tuple[int, ...] = VEHICLE_LABELS
    max_position_std_m: float = checked(100.0, gt=0, unit="m")
    max_tracks: int = checked(100_000, integer=True, ge=1)
    height_m: float = checked(1.5, ge=0, unit="m")

    def __post_init__(self) -> None:
        object.__setattr__(self, "served_labels", tuple(int(v) for v in self.served_labels))
        check_fields(self)


def stamp_of(t: float) -> tuple[int, int]:
    """(sec, nanosec) of ``t`` (float64 s): whole seconds down, nanoseconds rounded (< 1e9)."""
    sec = int(math.floor(t))
    return sec, min(int(round((t - sec) * 1e9)), 10**9 - 1)


def yaw_of(q) -> float:
    """Yaw (rad) of a ``geometry_msgs/Quaternion`` (message object)."""
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))


class UuidTable:
    """Object UUIDs -> stable int64 track ids (0, 1, 2, ... in order of first sight) and their class.
    At most ``max_tracks`` are kept; the least recently seen is forgotten past it."""

    def __init__(self, max_tracks: int, counts: Counter):
        self.max_tracks = max_tracks
        self.counts = counts
        self._ids: OrderedDict[bytes, tuple[int, int]] = OrderedDict()
        self._next = 0

    def lookup(self, key: bytes, label: int) -> int:
        """The track id of UUID ``key`` seen with ``label``; a new id when the UUID is new or its
        label changed (counted ``uuid changed class: track restarted``)."""
        got = self._ids.get(key)
        if got is not None and got[1] == label:
            self._ids.move_to_end(key)
            return got[0]
        if got is not None:
            self.counts["uuid changed class: track restarted"] += 1
        tid = self._next
        self._next += 1
        self._ids[key] = (tid, label)
        self._ids.move_to_end(key)
        while len(self._ids) > self.max_tracks:
            self._ids.popitem(last=False)
            self.counts["uuid table full: oldest forgotten"] += 1
        return tid


@dataclass
class ObjectContext:
    """One input object as the answer needs it: ``msg`` (the ``TrackedObjectFlat``; None for an
    object known only from a prediction), its ``track_id``, ``label``, map-frame state ``x, y, z``
    (m), ``yaw`` (rad), ``vx, vy`` (m/s) and ``cv_reason`` (None: the model's answer is used; else
    why constant velocity answers)."""

    msg: object
    track_id: int
    label: int
    x: float
    y: float
    z: float
    yaw: float
    vx: float
    vy: float
    cv_reason: str | None = None


@dataclass
class FrameContext:
    """The input message's header (``stamp`` sec / nanosec, ``frame_id``) and its objects in order."""

    sec: int
    nanosec: int
    frame_id: str
    objects: list[ObjectContext] = field(default_factory=list)


def _yaws(q: np.ndarray) -> np.ndarray:
    """(N,) yaw (rad) of (N, 4) quaternions (x, y, z, w); non-finite -> 0."""
    x, y, z, w = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    yaw = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return np.where(np.isfinite(yaw), yaw, 0.0)


def _label(classification) -> int:
    """The most probable label of a classification list (UNKNOWN when empty)."""
    if not len(classification):
        return UNKNOWN
    return int(max(classification, key=lambda c: c.probability).label)


class TrackedObjectsDecoder:
    """TrackedObjects (read as the wire twin ``types.TRACKED_OBJECTS_WIRE``) -> (``TrackFrame``,
    ``FrameContext``); keeps the UUID table. The flat ``kinematics`` (127 float64) is laid out as
    [0:43] pose_with_covariance (position x y z, orientation x y z w, covariance[36]), [43:85]
    twist_with_covariance and [85:127] acceleration_with_covariance (linear x y z, angular x y z,
    covariance[36])."""

    def __init__(self, config: MappingConfig | None = None, counts: Counter | None = None):
        self.config = config or MappingConfig()
        self.counts = counts if counts is not None else Counter()
        self.table = UuidTable(self.config.max_tracks, self.counts)
        self._served = frozenset(self.config.served_labels)

    def decode(self, msg, source: str, seq: int) -> tuple[TrackFrame, FrameContext]:
        """The frame (objects the model may use) and the context (every object to answer)."""
        stamp = msg.header.stamp
        t = float(stamp.sec) + float(stamp.nanosec) * 1e-9
        ctx = FrameContext(int(stamp.sec), int(stamp.nanosec), msg.header.frame_id or self.config.frame_id)
        objs = msg.objects
        n = len(objs)
        if n:
            K = np.stack([o.kinematics for o in objs]).astype(np.float64, copy=False)
            dims = np.stack([o.dimensions for o in objs]).astype(np.float64, copy=False)
        else:
            K, dims = np.zeros((0, KINEMATICS_SIZE)), np.zeros((0, 3))
        P, V, A = K[:, POSE], K[:, TWIST], K[:, ACCEL]
        with np.errstate(invalid="ignore", over="ignore"):
            yaw = _yaws(P[:, 3:7])
            c, s = np.cos(yaw), np.sin(yaw)
            vx, vy = c * V[:, 0] - s * V[:, 1], s * V[:, 0] + c * V[:, 1]
            ax, ay = c * A[:, 0] - s * A[:, 1], s * A[:, 0] + c * A[:, 1]
            max_var = self.config.max_position_std_m ** 2
            var_ok = (P[:, 7] >= 0) & (P[:, 7] <= max_var) & (P[:, 14] >= 0) & (P[:, 14] <= max_var)
        pos_ok = np.isfinite(P[:, :3]).all(axis=1)
        vel_ok = np.isfinite(vx) & np.isfinite(vy)
        keep = np.zeros(n, bool)
        tids = np.zeros(n, np.int64)
        labels = np.zeros(n, np.int64)
        seen: set[bytes] = set()
        state = np.stack([P[:, 0], P[:, 1], P[:, 2], yaw, vx, vy], axis=1).tolist() if n else []
        pos_l, vel_l, var_l = pos_ok.tolist(), vel_ok.tolist(), var_ok.tolist()
        lookup, served, counts, append = self.table.lookup, self._served, self.counts, ctx.objects.append
        for i, obj in enumerate(objs):
            key = obj.object_id.tobytes()
            if key in seen:
                counts["duplicate object_id: dropped"] += 1
                continue
            seen.add(key)
            if not pos_l[i]:
                counts["non-finite position: dropped"] += 1
                continue
            cl = obj.classification
            label = int(cl[0].label) if len(cl) == 1 else _label(cl)
            tid = lookup(key, label)
            tids[i], labels[i] = tid, label
            x, y, z, h, u, v = state[i]
            reason = None
            if not vel_l[i]:
                u = v = 0.0
                reason = "cv: non-finite velocity"
            elif not var_l[i]:
                reason = "cv: absurd covariance"
            else:
                keep[i] = True
                if label not in served:
                    reason = "cv: class not served"
            if reason is not None:
                counts[reason] += 1
            append(ObjectContext(obj, tid, label, x, y, z, h, u, v, reason))
        cls = np.array([int(LABEL_TO_CLASS.get(int(lb), ObjectClass.UNKNOWN)) for lb in labels[keep]], np.int16)
        length, width = dims[keep, 0], dims[keep, 1]
        frame = TrackFrame.from_rows(
            source, t, seq, track_id=tids[keep], x=P[keep, 0], y=P[keep, 1], vx=vx[keep], vy=vy[keep],
            ax=np.where(np.isfinite(ax[keep]), ax[keep], 0.0), ay=np.where(np.isfinite(ay[keep]), ay[keep], 0.0),
            heading=yaw[keep], length=np.where(length > 0, length, np.nan), width=np.where(width > 0, width, np.nan),
            cls=cls)
        return frame, ctx


def path_yaws(x0: np.ndarray, y0: np.ndarray, xs: np.ndarray, ys: np.ndarray, yaw0: np.ndarray) -> np.ndarray:
    """(P, 25) float64 yaw (rad) of each point of P paths (``xs``, ``ys``: (P, 25) m) starting at
    (``x0``, ``y0``) (P,): the direction of the step into the point; where a step is shorter than
    1 mm the previous yaw is kept (``yaw0`` (P,) before the first)."""
    dx = np.empty_like(xs, dtype=np.float64)
    dy = np.empty_like(ys, dtype=np.float64)
    dx[:, 0], dy[:, 0] = xs[:, 0] - x0, ys[:, 0] - y0
    dx[:, 1:], dy[:, 1:] = xs[:, 1:] - xs[:, :-1], ys[:, 1:] - ys[:, :-1]
    yaw = np.arctan2(dy, dx)
    still = dx * dx + dy * dy < 1e-6
    if not still.any():
        return yaw
    yaw = np.concatenate([yaw0[:, None], yaw], axis=1)                           # (P, 26)
    valid = np.concatenate([np.ones((len(x0), 1), bool), ~still], axis=1)
    idx = np.maximum.accumulate(np.where(valid, np.arange(yaw.shape[1]), 0), axis=1)
    return np.take_along_axis(yaw, idx, axis=1)[:, 1:]


def flat_kinematics(x: float, y: float, z: float, yaw: float, speed: float) -> np.ndarray:
    """(127,) float64 flat kinematics: the pose at (x, y, z) facing ``yaw``, forward ``speed``
    (m/s), no acceleration, covariances 0."""
    out = np.zeros(KINEMATICS_SIZE, np.float64)
    out[:3] = (x, y, z)
    out[5], out[6] = math.sin(yaw / 2.0), math.cos(yaw / 2.0)
    out[TWIST.start] = speed
    return out


class PredictedObjectsEncoder:
    """``PredictionFrame`` (+ ``FrameContext``) -> (PredictedObjects as the wire twin
    ``types.PREDICTED_OBJECTS_WIRE``, path sigma ``Float32MultiArray``)."""

    def __init__(self, config: MappingConfig | None = None, distro: str = "jazzy", counts: Counter | None = None):
        self.config = config or MappingConfig()
        self.distro = distro
        self.counts = counts if counts is not None else Counter()
        T = rtypes.typestore(distro).types
        w = f"{rtypes.WIRE_PACKAGE}/msg/"
        self._t = {name: T[full] for name, full in (
            ("Time", "builtin_interfaces/msg/Time"), ("Header", "std_msgs/msg/Header"),
            ("Path", w + "PredictedPath25"), ("Obj", w + "PredictedObjectFlat"), ("Objs", w + "PredictedObjectsFlat"),
            ("Class", "autoware_perception_msgs/msg/ObjectClassification"),
            ("MultiArray", "std_msgs/msg/Float32MultiArray"), ("Layout", "std_msgs/msg/MultiArrayLayout"),
            ("Dim", "std_msgs/msg/MultiArrayDimension"))}
        step_ns = int(round(DT_S * 1e9))
        self._step = (step_ns // 10**9, step_ns % 10**9)
        self._tk = DT_S * np.arange(1, HORIZON + 1)

    def encode(self, pred: PredictionFrame, ctx: FrameContext | None):
        """(PredictedObjectsFlat message, Float32MultiArray of (objects, paths, 25, 3) sigma_x,
        sigma_y, rho). Without a context (a source that is not ROS) the objects are those of
        ``pred``: UUIDs from their track ids (``track_uuid("prediction", id)``), class UNKNOWN, no
        shape, the initial pose extrapolated back one step from the first point of the first mode."""
        T = self._t
        row = {int(t): i for i, t in enumerate(pred.track_id.tolist())}
        if ctx is None:
            ctx = self._context_of(pred)
        objs = ctx.objects
        n = len(objs)
        r = np.array([row.get(o.track_id, -1) for o in objs], np.int64)
        given = np.array([o.cv_reason is not None for o in objs], bool)
        missing = (r < 0) & ~given
        if missing.any():
            self.counts["cv: not predicted"] += int(missing.sum())
        rr = np.maximum(r, 0)
        has_pred = len(pred) > 0
        modes = pred.n_modes[rr].astype(np.int64) if has_pred else np.zeros(n, np.int64)
        empty = (r >= 0) & ~given & (modes == 0)
        if empty.any():
            self.counts["cv: answered without modes"] += int(empty.sum())
        cv = given | (r < 0) | empty
        state = np.array([(o.x, o.y, o.z, o.yaw, o.vx, o.vy) for o in objs], np.float64).reshape(n, 6)
        m = np.where(cv, 1, modes)
        total = int(m.sum())
        owner = np.repeat(np.arange(n), m)
        q = np.arange(total) - np.repeat(np.cumsum(m) - m, m)
        cv_p = cv[owner]
        ro = rr[owner]
        X = state[owner, 0, None] + state[owner, 4, None] * self._tk
        Y = state[owner, 1, None] + state[owner, 5, None] * self._tk
        confidence = np.ones(total)
        sig = np.zeros((n, int(m.max()) if n else 0, HORIZON, 3), np.float32)
        if has_pred and not cv_p.all():
            mp = ~cv_p
            pts = pred.points[ro[mp], q[mp]]                                   # (K, 25, 5)
            X[mp], Y[mp] = pts[:, :, 0], pts[:, :, 1]
            sig[owner[mp], q[mp]] = pts[:, :, 2:5]
            probs = pred.probs[ro[mp], q[mp]].astype(np.float64)
            tot = pred.probs[ro[mp]].astype(np.float64).sum(axis=1)            # padding past n_modes is 0
            ok = (tot > 0) & np.isfinite(tot)
            confidence[mp] = np.where(ok, probs / np.where(ok, tot, 1.0), 1.0 / m[owner[mp]])
        yaw = path_yaws(state[owner, 0], state[owner, 1], X, Y, state[owner, 3])
        poses = np.zeros((total, HORIZON, 7), np.float64)
        poses[:, :, 0], poses[:, :, 1], poses[:, :, 2] = X, Y, state[owner, 2][:, None]
        poses[:, :, 5], poses[:, :, 6] = np.sin(yaw / 2.0), np.cos(yaw / 2.0)
        flat = poses.reshape(total, HORIZON * 7)
        sec, nsec = self._step
        Path = T["Path"]                        # fields: pose_count, poses, time_step_sec, _nanosec, confidence
        every = [Path(HORIZON, row, sec, nsec, c) for row, c in zip(flat, confidence.tolist())]
        out = []
        k = 0
        for o, mj in zip(objs, m.tolist()):
            out.append(self._object(o, every[k:k + mj]))
            k += mj
        header = T["Header"](stamp=T["Time"](sec=ctx.sec, nanosec=ctx.nanosec), frame_id=ctx.frame_id)
        return T["Objs"](header=header, objects=out), self._sigma_msg(sig)

    def _object(self, o: ObjectContext, paths: list):
        T = self._t
        src = o.msg
        if src is None:
            return T["Obj"](object_id=np.frombuffer(track_uuid("prediction", o.track_id), np.uint8),
                            existence_probability=1.0, classification=[T["Class"](label=o.label, probability=1.0)],
                            initial_kinematics=flat_kinematics(o.x, o.y, o.z, o.yaw, math.hypot(o.vx, o.vy)),
                            predicted_paths=paths, shape_type=0, footprint=[], dimensions=np.zeros(3))
        return T["Obj"](object_id=src.object_id, existence_probability=src.existence_probability,
                        classification=src.classification, initial_kinematics=src.kinematics,
                        predicted_paths=paths, shape_type=src.shape_type, footprint=src.footprint,
                        dimensions=src.dimensions)

    def _context_of(self, pred: PredictionFrame) -> FrameContext:
        ctx = FrameContext(*stamp_of(pred.t), self.config.frame_id)
        for i in range(len(pred)):
            p = pred.points[i, 0]
            x1, y1 = float(p[0, 0]), float(p[0, 1])
            dx, dy = (float(p[1, 0]) - x1, float(p[1, 1]) - y1) if HORIZON > 1 else (0.0, 0.0)
            yaw = math.atan2(dy, dx) if math.hypot(dx, dy) >= 1e-3 else 0.0
            ctx.objects.append(ObjectContext(None, int(pred.track_id[i]), UNKNOWN, x1 - dx, y1 - dy, 0.0, yaw,
                                             dx / DT_S, dy / DT_S))
        return ctx

    def _sigma_msg(self, arr: np.ndarray):
        """The Float32MultiArray of ``arr`` (objects, paths, 25, 3) float32."""
        T = self._t
        shape = arr.shape
        strides = [int(np.prod(shape[d:])) for d in range(4)]
        dims = [T["Dim"](label=label, size=int(size), stride=int(stride)) for label, size, stride in
                zip(("object", "path", "point", ",".join(SIGMA_FIELDS)), shape, strides)]
        return T["MultiArray"](layout=T["Layout"](dim=dims, data_offset=0), data=arr.reshape(-1))


def track_uuid(source: str, track_id: int) -> bytes:
    """A stable 16-byte UUID for ``track_id`` of ``source`` (uuid5 in ``TRACK_UUID_NAMESPACE``)."""
    return uuidlib.uuid5(TRACK_UUID_NAMESPACE, f"{source}/{int(track_id)}").bytes


class TrackedObjectsEncoder:
    """``TrackFrame`` -> TrackedObjects as the wire twin ``types.TRACKED_OBJECTS_WIRE``
    (recordings and replays as Autoware's tracker output).

    Each track id becomes a stable UUID (``track_uuid(frame.source, track_id)``); ``cls`` one
    classification of probability 1; position and heading (yaw) the pose, velocity and
    acceleration rotated into the object's frame; ``length, width`` the box (NaN -> 0), height
    ``MappingConfig.height_m``; pose covariance diag 0.1 m^2 (x, y) and 0.01 rad^2 (yaw), twist
    0.1 (m/s)^2; ``is_stationary`` below 0.1 m/s; orientation AVAILABLE."""

    def __init__(self, config: MappingConfig | None = None, distro: str = "jazzy"):
        self.config = config or MappingConfig()
        T = rtypes.typestore(distro).types
        w = f"{rtypes.WIRE_PACKAGE}/msg/"
        self._obj, self._objs = T[w + "TrackedObjectFlat"], T[w + "TrackedObjectsFlat"]
        self._class = T["autoware_perception_msgs/msg/ObjectClassification"]
        self._header, self._time = T["std_msgs/msg/Header"], T["builtin_interfaces/msg/Time"]
        self._uuids: dict[tuple[str, int], np.ndarray] = {}

    def _uuid(self, source: str, track_id: int) -> np.ndarray:
        got = self._uuids.get((source, track_id))
        if got is None:
            if len(self._uuids) > 100_000:
                self._uuids.clear()
            got = self._uuids[(source, track_id)] = np.frombuffer(track_uuid(source, track_id), np.uint8)
        return got

    def encode(self, frame: TrackFrame, frame_id: str | None = None):
        tr = frame.tracks
        n = len(tr)
        yaw = np.where(np.isfinite(tr.heading), tr.heading, 0.0)
        c, s = np.cos(yaw), np.sin(yaw)
        K = np.zeros((n, KINEMATICS_SIZE))
        P, V, A = K[:, POSE], K[:, TWIST], K[:, ACCEL]                       # views into K
        P[:, 0], P[:, 1], P[:, 5], P[:, 6] = tr.x, tr.y, np.sin(yaw / 2.0), np.cos(yaw / 2.0)
        P[:, 7 + 0] = P[:, 7 + 7] = 0.1
        P[:, 7 + 35] = 0.01
        V[:, 0], V[:, 1] = c * tr.vx + s * tr.vy, -s * tr.vx + c * tr.vy
        V[:, 6 + 0] = V[:, 6 + 7] = 0.1
        A[:, 0], A[:, 1] = c * tr.ax + s * tr.ay, -s * tr.ax + c * tr.ay
        D = np.zeros((n, 3))
        D[:, 0] = np.where(np.isfinite(tr.length), tr.length, 0.0)
        D[:, 1] = np.where(np.isfinite(tr.width), tr.width, 0.0)
        D[:, 2] = self.config.height_m
        still = np.hypot(tr.vx, tr.vy) < 0.1
        known = ObjectClass._value2member_map_
        objs = []
        for i in range(n):
            ci = int(tr.cls[i])
            label = CLASS_TO_LABEL.get(ObjectClass(ci) if ci in known else ObjectClass.UNKNOWN, UNKNOWN)
            objs.append(self._obj(object_id=self._uuid(frame.source, int(tr.track_id[i])), existence_probability=1.0,
                                  classification=[self._class(label=label, probability=1.0)],
                                  kinematics=K[i], orientation_availability=2,
                                  is_stationary=bool(still[i]), shape_type=0, footprint=[], dimensions=D[i]))
        sec, nanosec = stamp_of(frame.t)
        header = self._header(stamp=self._time(sec=sec, nanosec=nanosec), frame_id=frame_id or self.config.frame_id)
        return self._objs(header=header, objects=objs)
