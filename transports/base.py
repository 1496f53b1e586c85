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

import importlib
import threading
from abc import ABC, abstractmethod
from collections import Counter
from collections.abc import Iterator

from hit.errors import ConfigError, HitEdgeError, TransportUnavailable

from .frames import Diagnostics, PredictionFrame, TrackFrame

OutFrame = PredictionFrame | Diagnostics | TrackFrame


class _Endpoint:
    """Shared open/close state and drop accounting."""

    kind = "endpoint"

    def __init__(self, name: str):
        self.name = name
        self.dropped: Counter = Counter()
        self.drop_examples: dict[str, str] = {}
        self.counts: Counter = Counter()
        self._opened = False
        self._closed = False
        self._lock = threading.Lock()

    def drop(self, reason: str, n: int = 1, detail: str | None = None) -> None:
        """Count ``n`` dropped items for ``reason`` (a short fixed phrase); the first
        ``detail`` (e.g. the error message) per reason is kept in ``drop_examples``."""
        with self._lock:
            self.dropped[reason] += n
            if detail is not None and reason not in self.drop_examples:
                self.drop_examples[reason] = detail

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
}
#: sink name -> (module, factory)
SINKS: dict[str, tuple[str, str]] = {
    "zenoh": ("transports.zenoh_io", "ZenohSink"),
    "inproc": ("transports.inproc", "InprocSink"),
    "stdout": ("transports.file_io", "StdoutSink"),
    "file": ("transports.file_io", "FileSink"),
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
