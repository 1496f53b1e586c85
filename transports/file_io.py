"""Sinks that write wire messages to a file or stdout, and a reader for such files.

- ``FileSink(path)``: ``.jsonl`` / ``.json`` -> one JSON wire message per line; any other
  suffix -> binary wire messages, each preceded by its length as a little-endian u32
  (``docs/wire-format.md``, "Files").
- ``StdoutSink()``: JSON lines on standard output.
- ``read_frames(path)``: the frames of such a file, in order (DecodeError on a defect).
"""
from __future__ import annotations

import struct
import sys
from collections.abc import Iterator
from pathlib import Path

from hit.errors import DataFormatError, DecodeError

from . import wire
from .base import OutFrame, Sink

_LEN = struct.Struct("<I")


def _is_json_path(path: Path) -> bool:
    return path.suffix.lower() in (".jsonl", ".json")


class FileSink(Sink):
    """Appends wire messages to ``path`` (JSON lines or length-prefixed binary, by suffix)."""

    def __init__(self, path, name: str | None = None):
        self.path = Path(path)
        super().__init__(name or f"file:{self.path}")
        self._json = _is_json_path(self.path)
        self._fh = None

    def _open(self) -> None:
        try:
            self._fh = open(self.path, "ab")
        except OSError as exc:
            raise DataFormatError(self.path, f"cannot open for writing: {exc}") from exc

    def _send(self, frame: OutFrame) -> None:
        if self._json:
            self._fh.write(wire.encode_json(frame) + b"\n")
        else:
            data = wire.encode_binary(frame)
            self._fh.write(_LEN.pack(len(data)) + data)

    def _close(self) -> None:
        if self._fh is not None:
            self._fh.close()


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
