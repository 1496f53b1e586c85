"""In-process back-end for tests and single-process pipelines: a bounded channel between a
sink and a source in the same process.

``InprocChannel(maxsize)`` holds items; ``InprocSink(channel)`` puts frames (optionally
through the wire format, to exercise it), ``InprocSource(channel)`` takes track frames.
A full channel drops the *oldest* item (the newest state matters in a streaming loop), and
the sink counts it as ``dropped["channel full: oldest dropped"]``; the sink never blocks.
"""
from __future__ import annotations

from hit.errors import ConfigError

from . import wire
from .base import DropOldestQueue, OutFrame, Sink, Source
from .frames import TrackFrame


class InprocChannel(DropOldestQueue):
    """A bounded, thread-safe FIFO of frames or wire bytes (at most ``maxsize`` items); a
    ``DropOldestQueue``."""

    def __init__(self, maxsize: int = 256):
        super().__init__(maxsize, what="InprocChannel")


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
        return self._recv_from(self.channel, timeout)
