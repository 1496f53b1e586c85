"""Sinks that write wire messages to a file or stdout, and a reader for such files.

- ``FileSink(path)``: ``.jsonl`` / ``.json`` -> one JSON wire message per line; any other
  suffix -> binary wire messages, each preceded by its length as a little-endian u32
  (``docs/wire-format.md``, "Files"). Each message is flushed to the OS as it is written,
  (unbuffered), so a write error surfaces at the message that hit it and a killed process
  loses at most that message. A write error (``ENOSPC`` disk full, ``EIO``, ``EDQUOT``, ...) is never
  swallowed: it is counted in ``dropped["write failed: <errno name>"]`` and raised as a
  ``SinkWriteError`` naming the file, the errno and how many messages were written; the sink
  refuses every later message the same way (a file sink that lost a message is no record).
  In the runtime that stops ``hit-edge run`` with that error on stderr, exit code 1
  (``edge.loop`` re-raises its publisher thread's failure); under ``hit-edge supervise`` the
  run is restarted with backoff. The message that failed may be partly written: the
  reader (``read_frames``) reports such a tail as truncated.
- ``StdoutSink()``: JSON lines on standard output.
- ``read_frames(path)``: the frames of such a file, in order (DecodeError on a defect).
"""
from __future__ import annotations

import errno
import struct
import sys
from collections.abc import Iterator
from pathlib import Path

from hit.errors import DataFormatError, DecodeError, HitEdgeError

from . import wire
from .base import OutFrame, Sink

_LEN = struct.Struct("<I")


def _is_json_path(path: Path) -> bool:
    return path.suffix.lower() in (".jsonl", ".json")


class SinkWriteError(HitEdgeError):
    """Writing to a file sink failed: ``path``, ``errno`` (an int, e.g. ``errno.ENOSPC``) and
    ``written`` (messages written before) are kept; the OSError is the cause."""

    def __init__(self, path, err: OSError, written: int):
        self.path, self.errno, self.written = str(path), err.errno, written
        name = errno.errorcode.get(err.errno, "?") if err.errno is not None else "?"
        super().__init__(f"{path}: write failed after {written} messages: [Errno {err.errno}] {name}: "
                         f"{err.strerror or err}")


class FileSink(Sink):
    """Appends wire messages to ``path`` (JSON lines or length-prefixed binary, by suffix),
    one unbuffered write per message; a write error raises ``SinkWriteError`` (module docstring)."""

    def __init__(self, path, name: str | None = None):
        self.path = Path(path)
        super().__init__(name or f"file:{self.path}")
        self._json = _is_json_path(self.path)
        self._fh = None
        self.error: SinkWriteError | None = None     # the first write error; later sends re-raise it
        self.written = 0                             # messages written whole

    def _open(self) -> None:
        try:
            self._fh = open(self.path, "ab", buffering=0)     # unbuffered: one write per message
        except OSError as exc:
            raise DataFormatError(self.path, f"cannot open for writing: {exc}") from exc

    def _failed(self, exc: OSError) -> SinkWriteError:
        name = errno.errorcode.get(exc.errno, "OSError") if exc.errno is not None else "OSError"
        self.drop(f"write failed: {name}", detail=str(exc))
        if self.error is None:
            self.error = SinkWriteError(self.path, exc, self.written)
        return self.error

    def _send(self, frame: OutFrame) -> None:
        if self.error is not None:
            self.drop(f"write failed: {errno.errorcode.get(self.error.errno, 'OSError')}")
            raise self.error
        if self._json:
            data = wire.encode_json(frame) + b"\n"
        else:
            body = wire.encode_binary(frame)
            data = _LEN.pack(len(body)) + body
        view = memoryview(data)
        try:
            while view:                          # a raw write may take part of the bytes
                view = view[self._fh.write(view):]
        except OSError as exc:
            raise self._failed(exc) from exc
        self.written += 1

    def _close(self) -> None:
        if self._fh is None:
            return
        try:
            self._fh.close()
        except OSError as exc:
            if self.error is None:                   # not seen by a send: raise it here
                raise self._failed(exc) from exc
            # else: the same failure, already raised by the send that hit it


class StdoutSink(Sink):
    """JSON wire messages, one per line, on standard output (flushed per message)."""

    def __init__(self, name: str = "stdout", stream=None):
        super().__init__(name)
        self._stream = stream

    def _send(self, frame: OutFrame) -> None:
        out = self._stream or sys.stdout
        out.write(wire.encode_json(frame).decode("utf-8") + "\n")
        out.flush()


def read_frames(path) -> Iterator[wire.Frame]:
    """Frames of a file written by ``FileSink`` (format by suffix)."""
    path = Path(path)
    if _is_json_path(path):
        with open(path, "rb") as fh:
            for line_no, line in enumerate(fh, 1):
                if line.strip():
                    try:
                        yield wire.decode_json(line)
                    except DecodeError as exc:
                        raise DataFormatError(path, str(exc), line=line_no) from exc
        return
    with open(path, "rb") as fh:
        k = 0
        while True:
            head = fh.read(_LEN.size)
            if not head:
                return
            if len(head) < _LEN.size:
                raise DataFormatError(path, f"message {k}: truncated length prefix")
            (n,) = _LEN.unpack(head)
            if n > wire.HEADER.size + wire.MAX_BODY_BYTES:
                raise DataFormatError(path, f"message {k}: length {n} exceeds the wire maximum")
            data = fh.read(n)
            if len(data) < n:
                raise DataFormatError(path, f"message {k}: truncated, {len(data)} of {n} bytes")
            try:
                yield wire.decode_binary(data)
            except DecodeError as exc:
                raise DataFormatError(path, f"message {k}: {exc}") from exc
            k += 1
