"""The one small transport interface, and the name -> back-end registry.

A ``Source`` yields ``TrackFrame``s: ``open()``, ``recv(timeout) -> TrackFrame | None``
(None when nothing arrived within ``timeout`` seconds, or when a finite source is
exhausted -- then ``exhausted`` is True), ``close()``; a context manager and an iterator
(iteration ends when the source is exhausted). A ``Sink`` takes frames: ``send(frame)``
with a ``PredictionFrame``, ``Diagnostics`` or ``TrackFrame`` (a replay publisher is a sink
of track frames). Both count what they drop, by reason, in ``dropped`` (a Counter), and
what they passed in ``counts``.

Back-ends are registered by name as (module, factory) and imported lazily, so a missing
driver fails only for that back-end, with ``hit.errors.TransportUnavailable`` (as
python-can's interface table does).
"""
from __future__ import annotations

import dataclasses
import importlib
import logging
import threading
import time
from abc import ABC, abstractmethod
from collections import Counter, deque
from collections.abc import Iterator, Mapping
from typing import TypeVar

from hit.errors import ConfigError, DecodeError, HitEdgeError, TransportUnavailable

from . import wire
from .ratelimit import RateLimitedLog
from .frames import Diagnostics, PredictionFrame, TrackFrame

OutFrame = PredictionFrame | Diagnostics | TrackFrame
_Cfg = TypeVar("_Cfg")


def checked_replace(cfg: _Cfg, overrides: Mapping[str, object], where: str) -> _Cfg:
    """``dataclasses.replace(cfg, **overrides)`` for a (frozen) config dataclass instance, but
    an override that is not a field of ``cfg`` raises ``ConfigError`` naming it, ``where``
    (who was given it) and the valid field names, instead of a bare TypeError."""
    known = [f.name for f in dataclasses.fields(cfg)]
    bad = sorted(set(overrides) - set(known))
    if bad:
        raise ConfigError(f"{where}: unknown option{'s' if len(bad) > 1 else ''} {bad} for "
                          f"{type(cfg).__name__}; valid: {sorted(known)}")
    return dataclasses.replace(cfg, **overrides) if overrides else cfg


class DropOldestQueue:
    """A bounded, thread-safe FIFO (at most ``maxsize`` items) that never blocks a producer:
    ``put`` on a full queue drops the *oldest* item (in a streaming loop the newest state
    matters) and returns False so the caller can count the drop; ``get(timeout)`` waits on
    a condition up to a deadline. ``what`` names the queue in errors."""

    def __init__(self, maxsize: int = 256, what: str = "DropOldestQueue"):
        if maxsize < 1:
            raise ConfigError(f"{what} maxsize must be >= 1, got {maxsize}")
        self.maxsize = maxsize
        self._items: deque = deque()
        self._cond = threading.Condition()

    def put(self, item) -> bool:
        """Append; returns False if the oldest item had to be dropped to make room."""
        with self._cond:
            lost = len(self._items) >= self.maxsize
            if lost:
                self._items.popleft()
            self._items.append(item)
            self._cond.notify()
            return not lost

    def get(self, timeout: float | None):
        """The oldest item, or None after ``timeout`` s (None: wait forever; 0: poll)."""
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._cond:
            while not self._items:
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    return None
                self._cond.wait(left)
            return self._items.popleft()

    def __len__(self) -> int:
        with self._cond:
            return len(self._items)

    def first_accepted(self, timeout: float | None, accept):
        """The first ``accept(item)`` that is not None, taking items in order until ``timeout``
        s have passed (None: wait forever): how a source turns queued payloads into a frame,
        skipping the ones it rejects (``accept`` counts those). None at the deadline."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            item = self.get(None if deadline is None else max(0.0, deadline - time.monotonic()))
            if item is None:
                return None
            out = accept(item)
            if out is not None:
                return out


class _Endpoint:
    """Shared open/close state and drop accounting."""

    kind = "endpoint"

    def __init__(self, name: str):
        self.name = name
        self.log = RateLimitedLog(logging.getLogger(f"hit_edge.{self.kind}"))   # every drop, rate-limited
        self.dropped: Counter = Counter()
        self.drop_examples: dict[str, str] = {}
        self.counts: Counter = Counter()
        self._opened = False
        self._closed = False
        self._lock = threading.Lock()

    def drop(self, reason: str, n: int = 1, detail: str | None = None) -> None:
        """Count ``n`` dropped items for ``reason`` (a short fixed phrase); the first
        ``detail`` (e.g. the error message) per reason is kept in ``drop_examples``; logged
        rate-limited (``transports.ratelimit``, logger ``hit_edge.source`` / ``hit_edge.sink``)."""
        with self._lock:
            self.dropped[reason] += n
            if detail is not None and reason not in self.drop_examples:
                self.drop_examples[reason] = detail
        self.log.warn(f"{self.kind} {self.name!r} dropped: {reason}", n, detail or "")

    @property
    def is_open(self) -> bool:
        return self._opened and not self._closed

    def open(self):
        """Open the back-end (idempotent); returns self."""
        if self._closed:
            raise HitEdgeError(f"{self.kind} {self.name!r} was closed; make a new one")
        if not self._opened:
            self._open()
            self._opened = True
        return self

    def close(self) -> None:
        """Release the back-end (idempotent)."""
        if self._opened and not self._closed:
            self._closed = True
            self._close()
        self._closed = True

    def _require_open(self, what: str) -> None:
        if not self.is_open:
            state = "closed" if self._closed else "not opened"
            raise HitEdgeError(f"{self.kind} {self.name!r}: {what} on a {state} {self.kind} (use open() or `with`)")

    def _open(self) -> None:  # back-ends override
        pass

    def _close(self) -> None:  # back-ends override
        pass

    def __enter__(self):
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()


class Source(_Endpoint, ABC):
    """Yields track frames. Back-ends implement ``_recv(timeout)``."""

    kind = "source"

    @property
    def exhausted(self) -> bool:
        """True once a finite source (a replay) has nothing more to give."""
        return False

    def recv(self, timeout: float | None = None) -> TrackFrame | None:
        """The next frame, or None if none within ``timeout`` s (None: wait; 0: poll) or when
        exhausted."""
        self._require_open("recv")
        if timeout is not None and timeout < 0:
            raise ConfigError(f"source {self.name!r}: recv timeout must be >= 0 s or None, got {timeout}")
        frame = self._recv(timeout)
        if frame is not None:
            self.counts["frames"] += 1
            self.counts["objects"] += len(frame)
        return frame

    @abstractmethod
    def _recv(self, timeout: float | None) -> TrackFrame | None:
        ...

    def _accept(self, item) -> TrackFrame | None:
        """``item`` (a frame object or wire bytes) as a track frame, or None after counting
        why it was dropped: "undecodable payload" (bytes that ``wire.decode`` rejects; the
        first error is kept in ``drop_examples``) or "not a track frame" (another kind). Rows
        repeating a track_id in one frame are dropped, the frame kept (``wire.decode`` repairs)."""
        if isinstance(item, (bytes, bytearray, memoryview)):
            repairs: Counter = Counter()
            try:
                item = wire.decode(item, repairs=repairs)
            except DecodeError as exc:
                self.drop("undecodable payload", detail=str(exc))
                return None
            for reason, n in repairs.items():
                self.drop(reason, n)
        if isinstance(item, TrackFrame):
            return item
        self.drop("not a track frame", detail=type(item).__name__)
        return None

    def _recv_from(self, queue: DropOldestQueue, timeout: float | None) -> TrackFrame | None:
        """The next acceptable track frame from ``queue`` within ``timeout`` s (see
        ``_accept``), or None."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            left = None if deadline is None else max(0.0, deadline - time.monotonic())
            item = queue.get(left)
            if item is None:
                return None
            frame = self._accept(item)
            if frame is not None:
                return frame

    def __iter__(self) -> Iterator[TrackFrame]:
        """Frames until the source is exhausted (blocks on live sources)."""
        while not self.exhausted:
            frame = self.recv(timeout=1.0)
            if frame is not None:
                yield frame


class Sink(_Endpoint, ABC):
    """Takes prediction frames, diagnostics (and track frames, for publishers)."""

    kind = "sink"

    def send(self, frame: OutFrame) -> None:
        """Publish ``frame``; never blocks on a slow consumer (a full queue drops, counted)."""
        self._require_open("send")
        if not isinstance(frame, (PredictionFrame, Diagnostics, TrackFrame)):
            raise HitEdgeError(f"sink {self.name!r}: cannot send {type(frame).__name__}")
        self._send(frame)
        self.counts[type(frame).__name__] += 1

    @abstractmethod
    def _send(self, frame: OutFrame) -> None:
        ...


# -- registry ---------------------------------------------------------------------------
#: source name -> (module, factory); factories take keyword options
SOURCES: dict[str, tuple[str, str]] = {
    "zenoh": ("transports.zenoh_io", "ZenohSource"),
    "can": ("transports.can_ars408", "CanSource"),
    "replay": ("transports.replay", "open_replay"),
    "inproc": ("transports.inproc", "InprocSource"),
    "ros2": ("transports.ros2.zenoh_ros", "Ros2Source"),
    "rosbag": ("transports.ros2.bag", "RosbagSource"),
}
#: sink name -> (module, factory)
SINKS: dict[str, tuple[str, str]] = {
    "zenoh": ("transports.zenoh_io", "ZenohSink"),
    "inproc": ("transports.inproc", "InprocSink"),
    "stdout": ("transports.file_io", "StdoutSink"),
    "file": ("transports.file_io", "FileSink"),
    "ros2": ("transports.ros2.zenoh_ros", "Ros2Sink"),
    "rosbag": ("transports.ros2.bag", "RosbagSink"),
}


def _factory(table: dict[str, tuple[str, str]], what: str, name: str):
    if name not in table:
        raise ConfigError(f"unknown {what} {name!r}; choose from {sorted(table)}")
    module, attr = table[name]
    try:
        mod = importlib.import_module(module)
    except ImportError as exc:
        raise TransportUnavailable(f"{what} {name!r} is unavailable: importing {module} failed "
                                   f"({exc}); install its driver package") from exc
    return getattr(mod, attr)


def make_source(name: str, **options) -> Source:
    """A (not yet opened) source back-end by registry name, built with ``options``."""
    return _factory(SOURCES, "source", name)(**options)


def make_sink(name: str, **options) -> Sink:
    """A (not yet opened) sink back-end by registry name, built with ``options``."""
    return _factory(SINKS, "sink", name)(**options)
