"""In-process back-end for tests and single-process pipelines: a bounded channel between a
sink and a source in the same process.

``InprocChannel(maxsize)`` holds items; ``InprocSink(channel)`` puts frames (optionally
through the wire format, to exercise it), ``InprocSource(channel)`` takes track frames.
A full channel drops the *oldest* item (the newest state matters in a streaming loop), and
the sink counts it as ``dropped["channel full: oldest dropped"]``; the sink never blocks.
"""
from __future__ import annotations

import threading
import time
from collections import deque

from hit.errors import ConfigError, DecodeError

from . import wire
from .base import OutFrame, Sink, Source
from .frames import TrackFrame


class InprocChannel:
    """A bounded, thread-safe FIFO of frames or wire bytes (at most ``maxsize`` items)."""

    def __init__(self, maxsize: int = 256):
        if maxsize < 1:
            raise ConfigError(f"InprocChannel maxsize must be >= 1, got {maxsize}")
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
        """The oldest item, or None after ``timeout`` s (None: wait forever)."""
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


class InprocSink(Sink):
    """Puts frames into ``channel``; ``wire_format`` "binary"/"json" encodes them first, None
    passes the objects."""

    def __init__(self, channel: InprocChannel, name: str = "inproc", wire_format: str | None = None):
        super().__init__(name)
        if wire_format not in (None, "binary", "json"):
            raise ConfigError(f"InprocSink wire_format must be None, 'binary' or 'json', got {wire_format!r}")
        self.channel, self.wire_format = channel, wire_format

    def _send(self, frame: OutFrame) -> None:
        item = frame if self.wire_format is None else wire.encode(frame, self.wire_format)
        if not self.channel.put(item):
            self.drop("channel full: oldest dropped")


class InprocSource(Source):
    """Takes track frames (objects or wire bytes) from ``channel``; other kinds and
    undecodable bytes are dropped and counted by reason."""

    def __init__(self, channel: InprocChannel, name: str = "inproc"):
        super().__init__(name)
        self.channel = channel

    def _recv(self, timeout: float | None) -> TrackFrame | None:
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            left = None if deadline is None else max(0.0, deadline - time.monotonic())
            item = self.channel.get(left)
            if item is None:
                return None
            if isinstance(item, (bytes, bytearray, memoryview)):
                try:
                    item = wire.decode(item)
                except DecodeError as exc:
                    self.drop("undecodable payload", detail=str(exc))
                    continue
            if isinstance(item, TrackFrame):
                return item
            self.drop("not a track frame", detail=type(item).__name__)
