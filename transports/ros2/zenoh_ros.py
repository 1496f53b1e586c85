"""The ``ros2`` source and sink: Autoware's objects over Zenoh as rmw_zenoh carries them.

``Ros2Source`` subscribes to the TrackedObjects topic's data key (``keys.topic_key``; every type /
hash chunk under the topic is received so that a wrong one is counted, not silently missed) and
yields one ``TrackFrame`` per message (``mapping.TrackedObjectsDecoder``). ``Ros2Sink`` publishes
one PredictedObjects message per ``PredictionFrame`` (``mapping.PredictedObjectsEncoder``) on the
output topic, the per-point Gaussian on the side topic (``Ros2Config.sigma_topic``), and -- as a
replay publisher -- ``TrackFrame``\\ s as TrackedObjects on the input topic. Every sample carries
the publisher attachment (``keys.encode_attachment``). Both declare the liveliness tokens of a
node and of their subscription / publishers, so ``ros2 node list`` / ``ros2 topic list`` on an
rmw_zenoh system see them.

Source and sink of one ``hit-edge run`` share one ``RosNode`` (one Zenoh session, one node
token) and a ``ContextStore``: the source files each message's ``FrameContext`` under its frame's
(source, seq), the sink takes it back to copy ids, classes and shapes into the answer.

Bad input is counted in ``dropped`` by reason (``type hash mismatch``, ``type name mismatch``,
``malformed CDR``, ``attachment unknown``) or, where the message is still usable, in ``counts``
(``attachment missing: message used``; the mapping's reasons, see ``mapping``).
"""
from __future__ import annotations

import threading
import time
from collections import Counter, OrderedDict
from dataclasses import dataclass, field

from hit.config_checks import check_fields, checked
from hit.errors import DecodeError

from ..base import DropOldestQueue, OutFrame, Sink, Source, checked_replace
from ..frames import Diagnostics, PredictionFrame, TrackFrame
from ..zenoh_io import ZenohConfig, open_session, wait_matching
from . import keys
from . import types as rtypes
from .options import PREDICTED_TOPIC, TRACKED_TOPIC, sigma_topic
from .mapping import (FrameContext, MappingConfig, PredictedObjectsEncoder, TrackedObjectsDecoder,
                      TrackedObjectsEncoder)

#: the side topic of the per-point Gaussian (next to Autoware's output topic)
SIGMA_TOPIC = PREDICTED_TOPIC + "/path_sigma"


@dataclass(frozen=True)
class Ros2Config:
    """How to meet ROS 2 over Zenoh.

    zenoh: the session (``ZenohConfig``: loopback endpoints, client of the router); domain_id:
    ``ROS_DOMAIN_ID`` (0..232); distro: ``jazzy`` (RIHS01 type hashes in keys) or ``humble``
    (``TypeHashNotSupported``); in_topic / out_topic: TrackedObjects in, PredictedObjects out;
    sigma_topic: the per-point (sigma_x, sigma_y, rho) side topic (``std_msgs/Float32MultiArray``;
    None: not published); node_name / namespace: the node in the ROS graph; qos: of every endpoint
    (Autoware's: reliable, volatile, keep last 1); mapping: ``MappingConfig``; queue_size: received
    messages buffered (oldest dropped past it).
    """

    zenoh: ZenohConfig = field(default_factory=ZenohConfig)
    domain_id: int = checked(0, integer=True, ge=0, le=232)
    distro: str = checked("jazzy", choices=rtypes.DISTROS)
    in_topic: str = TRACKED_TOPIC
    out_topic: str = PREDICTED_TOPIC
    sigma_topic: str | None = SIGMA_TOPIC
    node_name: str = "hit_edge_prediction"
    namespace: str = ""
    qos: keys.QosProfile = field(default_factory=keys.QosProfile)
    mapping: MappingConfig = field(default_factory=MappingConfig)
    queue_size: int = checked(64, integer=True, ge=1)

    def __post_init__(self) -> None:
        check_fields(self)
        for name in ("in_topic", "out_topic"):
            object.__setattr__(self, name, keys.check_topic(getattr(self, name)))
        if self.sigma_topic is not None:
            object.__setattr__(self, "sigma_topic", keys.check_topic(self.sigma_topic))

    def key(self, topic: str, typename: str) -> str:
        """The data key expression of ``topic`` carrying ``typename`` in this domain and distro."""
        chunk = keys.wire_hash(rtypes.type_hash(typename, self.distro), self.distro)
        return keys.topic_key(self.domain_id, topic, typename, chunk)


def ros2_config(args, zenoh_config: ZenohConfig) -> Ros2Config:
    """The ``Ros2Config`` of ``options.add_ros2_arguments``' options (``zenoh_config``: the session)."""
    return Ros2Config(zenoh=zenoh_config, domain_id=args.ros_domain_id, distro=args.ros_distro,
                      in_topic=args.ros_in_topic, out_topic=args.ros_out_topic, sigma_topic=sigma_topic(args))


class ContextStore:
    """The ``FrameContext`` of each received frame until its answer is sent, keyed by (source, seq);
    at most ``maxsize`` (the oldest forgotten: a live loop skips stale frames, their contexts go)."""

    def __init__(self, maxsize: int = 256):
        self.maxsize = maxsize
        self._items: OrderedDict[tuple[str, int], FrameContext] = OrderedDict()
        self._lock = threading.Lock()

    def put(self, source: str, seq: int, ctx: FrameContext) -> None:
        with self._lock:
            self._items[(source, seq)] = ctx
            while len(self._items) > self.maxsize:
                self._items.popitem(last=False)

    def pop(self, source: str, seq: int) -> FrameContext | None:
        with self._lock:
            return self._items.pop((source, seq), None)


class RosNode:
    """One Zenoh session with the liveliness token of one ROS node, shared by a source and a sink
    (opened by the first ``acquire``, closed by the last ``release``); hands out entity ids."""

    def __init__(self, config: Ros2Config, session=None):
        self.config = config
        self._session, self._own = session, session is None
        self._users = 0
        self._next_entity = 1
        self._token = None
        self.session_id = ""
        self._lock = threading.Lock()

    @property
    def session(self):
        return self._session

    def acquire(self) -> RosNode:
        with self._lock:
            if self._users == 0:
                if self._session is None:
                    self._session = open_session(self.config.zenoh)
                self.session_id = str(self._session.info.zid())
                c = self.config
                self._token = self._session.liveliness().declare_token(
                    keys.node_token(c.domain_id, self.session_id, 0, c.node_name, namespace=c.namespace))
            self._users += 1
        return self

    def entity(self, kind: str, topic: str, typename: str) -> tuple[str, object]:
        """Declare the liveliness token of a publisher (``MP``) or subscription (``MS``) of
        ``topic``; returns (its key, the token)."""
        c = self.config
        with self._lock:
            eid = self._next_entity
            self._next_entity += 1
        chunk = keys.wire_hash(rtypes.type_hash(typename, c.distro), c.distro)
        key = keys.entity_token(c.domain_id, self.session_id, 0, eid, kind, c.node_name, topic, typename, chunk, c.qos,
                                namespace=c.namespace)
        return key, self._session.liveliness().declare_token(key)

    def release(self) -> None:
        with self._lock:
            self._users -= 1
            if self._users > 0:
                return
            if self._token is not None:
                self._token.undeclare()
                self._token = None
            if self._own and self._session is not None:
                self._session.close()
                self._session = None


class Ros2Source(Source):
    """TrackedObjects from ``config.in_topic`` as ``TrackFrame``\\ s (source id: the topic name)."""

    def __init__(self, config: Ros2Config | None = None, *, node: RosNode | None = None, session=None,
                 contexts: ContextStore | None = None, **overrides):
        self.config = checked_replace(config or Ros2Config(), overrides, "Ros2Source")
        super().__init__(f"ros2:{self.config.in_topic}")
        self.node = node or RosNode(self.config, session)
        self.contexts = contexts or ContextStore()
        self.mapper = TrackedObjectsDecoder(self.config.mapping, self.counts)
        self.key = self.config.key(self.config.in_topic, rtypes.TRACKED_OBJECTS)
        self._type_chunk = tuple(self.key.split("/")[-2:])
        self._queue = DropOldestQueue(self.config.queue_size, what="Ros2Config.queue_size")
        self._sub = self._token = None
        self._seq = 0
        self.last_attachment: keys.Attachment | None = None

    def _on_sample(self, sample) -> None:      # zenoh thread: copy and queue only
        att = sample.attachment
        item = (str(sample.key_expr), sample.payload.to_bytes(), None if att is None else att.to_bytes())
        if not self._queue.put(item):
            self.drop("receive queue full: oldest dropped")

    def _open(self) -> None:
        rtypes.typestore(self.config.distro)
        self.node.acquire()
        c = self.config
        _, self._token = self.node.entity("MS", c.in_topic, rtypes.TRACKED_OBJECTS)
        topic_all = f"{c.domain_id}/{c.in_topic.strip('/')}/**"
        self._sub = self.node.session.declare_subscriber(topic_all, self._on_sample)

    def _close(self) -> None:
        if self._sub is not None:
            self._sub.undeclare()
        if self._token is not None:
            self._token.undeclare()
        self.node.release()

    def accept(self, key: str, payload: bytes, attachment: bytes | None) -> TrackFrame | None:
        """One received sample as a frame (its context filed), or None after counting why not."""
        got = keys.split_topic_key(key, self.config.in_topic)
        if got is None or got[0] != self._type_chunk[0]:
            self.drop("type name mismatch", detail=key)
            return None
        if got[1] != self._type_chunk[1]:
            self.drop("type hash mismatch", detail=f"{key} (expected {self._type_chunk[1]})")
            return None
        if attachment is None:
            self.counts["attachment missing: message used"] += 1
        else:
            try:
                self.last_attachment = keys.decode_attachment(attachment)
            except DecodeError as exc:
                self.drop("attachment unknown", detail=str(exc))
                return None
        try:
            msg = rtypes.deserialize(payload, rtypes.TRACKED_OBJECTS_WIRE, self.config.distro)
        except DecodeError as exc:
            self.drop("malformed CDR", detail=str(exc))
            return None
        frame, ctx = self.mapper.decode(msg, self.config.in_topic, self._seq)
        self._seq += 1
        self.contexts.put(frame.source, frame.seq, ctx)
        return frame

    def mapping_report(self) -> list[str]:
        """One line of the mapping's counts by reason (none when nothing was odd)."""
        odd = {k: v for k, v in self.counts.items() if k not in ("frames", "objects")}
        return [f"ROS input {self.config.in_topic}: {odd}"] if odd else []

    def _recv(self, timeout: float | None) -> TrackFrame | None:
        return self._queue.first_accepted(timeout, lambda item: self.accept(*item))


class _Publisher:
    """A zenoh publisher of one topic with its liveliness token, gid and sequence counter."""

    def __init__(self, node: RosNode, topic: str, typename: str):
        self.key = node.config.key(topic, typename)
        token_key, self.token = node.entity("MP", topic, typename)
        self.gid = keys.gid_of(token_key)
        self.pub = node.session.declare_publisher(self.key)
        self.seq = 0

    def put(self, payload: bytes) -> None:
        self.seq += 1
        att = keys.encode_attachment(keys.Attachment(self.seq, time.time_ns(), self.gid))
        self.pub.put(payload, attachment=att)

    def undeclare(self) -> None:
        self.pub.undeclare()
        self.token.undeclare()


class Ros2Sink(Sink):
    """PredictedObjects on ``out_topic`` (+ path sigma on ``sigma_topic``), TrackedObjects on
    ``in_topic`` for track frames; diagnostics are not published on ROS (counted
    ``diagnostics not published``)."""

    def __init__(self, config: Ros2Config | None = None, *, node: RosNode | None = None, session=None,
                 contexts: ContextStore | None = None, **overrides):
        self.config = checked_replace(config or Ros2Config(), overrides, "Ros2Sink")
        super().__init__(f"ros2:{self.config.out_topic}")
        self.node = node or RosNode(self.config, session)
        self.contexts = contexts
        self.mapping_counts: Counter = Counter()
        self._pubs: dict[str, _Publisher] = {}
        self._encoder = self._tracks = None
        self._lock = threading.Lock()

    def _open(self) -> None:
        d = self.config.distro
        self._encoder = PredictedObjectsEncoder(self.config.mapping, d, self.mapping_counts)
        self._tracks = TrackedObjectsEncoder(self.config.mapping, d)
        self.node.acquire()

    def publisher(self, topic: str, typename: str) -> _Publisher:
        """The (cached) publisher of ``topic``."""
        with self._lock:
            pub = self._pubs.get(topic)
            if pub is None:
                pub = self._pubs[topic] = _Publisher(self.node, topic, typename)
            return pub

    def wait_for_subscribers(self, timeout: float, topic: str | None = None) -> bool:
        """Block until a subscriber matches the TrackedObjects key of ``topic`` (default
        ``in_topic``) (True) or ``timeout`` s pass (False)."""
        return wait_matching(self.publisher(topic or self.config.in_topic, rtypes.TRACKED_OBJECTS).pub, timeout)

    def mapping_report(self) -> list[str]:
        """One line of the objects answered by constant velocity, by reason (none when none were)."""
        return [f"ROS output {self.config.out_topic}: {dict(self.mapping_counts)}"] if self.mapping_counts else []

    def encode(self, frame: PredictionFrame) -> tuple[bytes, bytes]:
        """(PredictedObjects CDR, path sigma CDR) of ``frame`` with its filed context."""
        ctx = self.contexts.pop(frame.source, frame.seq) if self.contexts is not None else None
        if ctx is None and self.contexts is not None:
            self.mapping_counts["input message forgotten: ids from track ids"] += 1
        msg, sigma = self._encoder.encode(frame, ctx)
        d = self.config.distro
        return rtypes.serialize(msg, rtypes.PREDICTED_OBJECTS_WIRE, d), rtypes.serialize(sigma, rtypes.PATH_SIGMA, d)

    def _send(self, frame: OutFrame) -> None:
        c = self.config
        if isinstance(frame, PredictionFrame):
            objects, sigma = self.encode(frame)
            self.publisher(c.out_topic, rtypes.PREDICTED_OBJECTS).put(objects)
            if c.sigma_topic is not None:
                self.publisher(c.sigma_topic, rtypes.PATH_SIGMA).put(sigma)
        elif isinstance(frame, TrackFrame):
            payload = rtypes.serialize(self._tracks.encode(frame), rtypes.TRACKED_OBJECTS_WIRE, c.distro)
            self.publisher(c.in_topic, rtypes.TRACKED_OBJECTS).put(payload)
        elif isinstance(frame, Diagnostics):
            self.counts["diagnostics not published"] += 1

    def _close(self) -> None:
        for pub in self._pubs.values():
            pub.undeclare()
        self._pubs.clear()
        self.node.release()
