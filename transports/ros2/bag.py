"""rosbag2 recordings: TrackedObjects in (``rosbag:PATH`` source), PredictedObjects out
(``rosbag:PATH`` sink), and any supported recording converted into a TrackedObjects bag.

A bag is a rosbag2 directory (``metadata.yaml`` + one storage file), read and written with
``rosbags.rosbag2`` (storage ``mcap`` or ``sqlite3``; the reader detects which). Messages are the
CDR of ``transports.ros2.types``; the bag's message timestamps are the header stamps (ns).

- ``RosbagSource``: every TrackedObjects message of ``topic`` in log-time order, as
  ``TrackFrame``\\ s (finite: ``exhausted`` after the last); undecodable messages are counted in
  ``dropped`` (``malformed CDR``), never raised.
- ``RosbagSink``: one PredictedObjects message per ``PredictionFrame`` on ``out_topic`` (and the
  path sigma on ``sigma_topic``); ``TrackFrame``\\ s as TrackedObjects on ``in_topic``.
- ``convert_recording``: NGSIM CSV, SUMO FCD, ``.npz`` tracks or an ARS408 CAN log (whatever
  ``transports.replay.open_replay`` plays) -> a TrackedObjects bag.
"""
from __future__ import annotations

from collections import Counter
from pathlib import Path

from hit.errors import ConfigError, DecodeError, TransportUnavailable

from ..base import OutFrame, Sink, Source
from ..frames import Diagnostics, PredictionFrame, TrackFrame
from . import types as rtypes
from .mapping import MappingConfig, PredictedObjectsEncoder, TrackedObjectsDecoder, TrackedObjectsEncoder
from .zenoh_ros import PREDICTED_TOPIC, SIGMA_TOPIC, TRACKED_TOPIC, ContextStore

STORAGES = ("mcap", "sqlite3")


def _rosbag2():
    try:
        from rosbags import rosbag2
    except ImportError as exc:
        raise TransportUnavailable(f"rosbag2 files need the 'rosbags' package (pip install 'hit-edge[ros2]'): "
                                   f"{exc}") from exc
    return rosbag2


class RosbagSource(Source):
    """TrackedObjects of ``topic`` from the bag at ``path`` (a rosbag2 directory)."""

    def __init__(self, path, *, topic: str = TRACKED_TOPIC, distro: str = "jazzy",
                 mapping: MappingConfig | None = None, contexts: ContextStore | None = None):
        super().__init__(f"rosbag:{path}")
        self.path = Path(path)
        self.topic = topic
        self.distro = rtypes.check_distro(distro)
        self.contexts = contexts or ContextStore()
        self.mapper = TrackedObjectsDecoder(mapping, self.counts)
        self._reader = self._messages = None
        self._done = False
        self._seq = 0

    @property
    def exhausted(self) -> bool:
        return self._done

    def _open(self) -> None:
        rosbag2 = _rosbag2()
        if not self.path.exists():
            raise ConfigError(f"--source rosbag:{self.path}: no such bag (a rosbag2 directory)")
        try:
            self._reader = rosbag2.Reader(self.path)
            self._reader.open()
        except Exception as exc:        # rosbags raises ReaderError and others for a bad directory
            raise ConfigError(f"--source rosbag:{self.path}: not a readable rosbag2 bag: {exc}") from exc
        conns = [c for c in self._reader.connections if c.topic == self.topic]
        if not conns:
            topics = sorted({f"{c.topic} ({c.msgtype})" for c in self._reader.connections})
            raise ConfigError(f"bag {self.path} has no topic {self.topic!r}; it has {topics}")
        wrong = [c.msgtype for c in conns if c.msgtype != rtypes.TRACKED_OBJECTS]
        if wrong:
            raise ConfigError(f"bag {self.path}: topic {self.topic!r} carries {wrong[0]}, not {rtypes.TRACKED_OBJECTS}")
        self._messages = self._reader.messages(connections=conns)

    def _close(self) -> None:
        if self._reader is not None:
            self._reader.close()

    def mapping_report(self) -> list[str]:
        """One line of the mapping's counts by reason (none when nothing was odd)."""
        odd = {k: v for k, v in self.counts.items() if k not in ("frames", "objects")}
        return [f"bag input {self.topic}: {odd}"] if odd else []

    def _recv(self, timeout: float | None) -> TrackFrame | None:
        for _conn, _ts, raw in self._messages:
            try:
                msg = rtypes.deserialize(raw, rtypes.TRACKED_OBJECTS_WIRE, self.distro)
            except DecodeError as exc:
                self.drop("malformed CDR", detail=str(exc))
                continue
            frame, ctx = self.mapper.decode(msg, self.topic, self._seq)
            self._seq += 1
            self.contexts.put(frame.source, frame.seq, ctx)
            return frame
        self._done = True
        return None


class _BagWriter:
    """A rosbags rosbag2 ``Writer`` with one connection per topic."""

    def __init__(self, path: Path, storage: str, distro: str):
        rosbag2 = _rosbag2()
        if storage not in STORAGES:
            raise ConfigError(f"rosbag storage {storage!r}: choose one of {STORAGES}")
        if path.exists():
            raise ConfigError(f"bag {path} exists already (rosbag2 writes a new directory)")
        plugin = rosbag2.StoragePlugin.MCAP if storage == "mcap" else rosbag2.StoragePlugin.SQLITE3
        self.writer = rosbag2.Writer(path, version=9, storage_plugin=plugin)
        self.writer.open()
        self.store = rtypes.typestore(distro)
        self.distro = distro
        self._conns: dict[str, object] = {}

    def write(self, topic: str, typename: str, stamp_ns: int, data: bytes) -> None:
        conn = self._conns.get(topic)
        if conn is None:
            conn = self._conns[topic] = self.writer.add_connection(topic, typename, typestore=self.store)
        self.writer.write(conn, stamp_ns, data)

    def close(self) -> None:
        self.writer.close()


class RosbagSink(Sink):
    """PredictedObjects (and path sigma) into a new bag at ``path``; track frames as TrackedObjects."""

    def __init__(self, path, *, storage: str = "mcap", distro: str = "jazzy", in_topic: str = TRACKED_TOPIC,
                 out_topic: str = PREDICTED_TOPIC, sigma_topic: str | None = SIGMA_TOPIC,
                 mapping: MappingConfig | None = None, contexts: ContextStore | None = None):
        super().__init__(f"rosbag:{path}")
        self.path = Path(path)
        self.storage, self.distro = storage, rtypes.check_distro(distro)
        self.in_topic, self.out_topic, self.sigma_topic = in_topic, out_topic, sigma_topic
        self.mapping = mapping or MappingConfig()
        self.contexts = contexts
        self.mapping_counts: Counter = Counter()
        self._w = None

    def mapping_report(self) -> list[str]:
        """One line of the objects answered by constant velocity, by reason (none when none were)."""
        return [f"bag output {self.out_topic}: {dict(self.mapping_counts)}"] if self.mapping_counts else []

    def _open(self) -> None:
        self._w = _BagWriter(self.path, self.storage, self.distro)
        self._pred = PredictedObjectsEncoder(self.mapping, self.distro, self.mapping_counts)
        self._tracks = TrackedObjectsEncoder(self.mapping, self.distro)

    def _send(self, frame: OutFrame) -> None:
        d = self.distro
        if isinstance(frame, PredictionFrame):
            ctx = self.contexts.pop(frame.source, frame.seq) if self.contexts is not None else None
            if ctx is None and self.contexts is not None:
                self.mapping_counts["input message forgotten: ids from track ids"] += 1
            msg, sigma = self._pred.encode(frame, ctx)
            ns = max(0, msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec)
            self._w.write(self.out_topic, rtypes.PREDICTED_OBJECTS, ns, rtypes.serialize(msg, rtypes.PREDICTED_OBJECTS_WIRE, d))
            if self.sigma_topic is not None:
                self._w.write(self.sigma_topic, rtypes.PATH_SIGMA, ns, rtypes.serialize(sigma, rtypes.PATH_SIGMA, d))
        elif isinstance(frame, TrackFrame):
            msg = self._tracks.encode(frame)
            ns = max(0, msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec)
            self._w.write(self.in_topic, rtypes.TRACKED_OBJECTS, ns,
                          rtypes.serialize(msg, rtypes.TRACKED_OBJECTS_WIRE, d))
        elif isinstance(frame, Diagnostics):
            self.counts["diagnostics not written"] += 1

    def _close(self) -> None:
        if self._w is not None:
            self._w.close()


def convert_recording(src: Source, out, *, storage: str = "mcap", distro: str = "jazzy",
                      topic: str = TRACKED_TOPIC, progress: bool = True) -> int:
    """Write every frame of ``src`` (an opened-or-not finite source, e.g. ``open_replay``) as a
    TrackedObjects message on ``topic`` into a new bag at ``out``; returns the frames written."""
    from tqdm import tqdm

    n = 0
    sink = RosbagSink(out, storage=storage, distro=distro, in_topic=topic)
    with src, sink:
        for frame in tqdm(src, desc=f"TrackedObjects -> {out}", unit="frame", disable=not progress):
            sink.send(frame)
            n += 1
    return n
