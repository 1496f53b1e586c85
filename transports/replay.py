"""Replay sources: recorded files played as track frames, at recorded pace or as fast as
possible.

- ``TracksReplaySource``: any file ``hit.data.loaders.load`` reads (NGSIM CSV, highD,
  SUMO FCD, our ``.npz``) -- rows grouped into one frame per (source, timestamp), frames in
  time order; or a ``Tracks`` given directly. Malformed lines of NGSIM and SUMO FCD files are
  skipped and counted (``strict`` raises instead); see the class docstring.
- ``CanLogReplaySource``: a CAN log python-can reads (chosen by suffix: candump ``.log``,
  ``.asc``, ``.blf``, ``.trc``), decoded by ``Ars408Decoder``: one frame per complete radar
  cycle. Malformed lines of the text formats are skipped and counted (``strict`` raises
  instead); see the class docstring.
- ``open_replay(path, ...)`` picks one by suffix (CAN log suffixes -> CAN, else Tracks).

Pacing (``ReplayConfig.realtime``): frame k is released at ``start + (t_k - t_0) / speed``
wall-clock seconds, like python-can's ``MessageSync``, but ``recv(timeout)`` never waits
past its timeout (it returns None and releases the frame on a later call). With
``realtime=False`` frames come as fast as they are asked for. Timestamps in the frames are
the recorded ones.
"""
from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hit.config_checks import check_fields, checked
from hit.errors import ConfigError, DataFormatError
from hit.schema import Tracks

from .base import Source, checked_replace
from .can_ars408 import Ars408Config, Ars408Decoder, CycleQueue
from .frames import TrackFrame

CAN_LOG_SUFFIXES = (".log", ".asc", ".blf", ".trc")


@dataclass(frozen=True)
class ReplayConfig:
    """realtime: release frames at recorded pace; speed: pace factor (2.0 = twice as fast);
    max_frames: stop after this many frames (None: the whole file); strict: a malformed line
    (or unreadable record) of a CAN log, an NGSIM CSV or a SUMO FCD file raises
    ``DataFormatError`` naming the file, the line and why, instead of being skipped and counted
    (``CanLogReplaySource``, ``TracksReplaySource``; highD and ``.npz`` files have no lenient
    mode: their loaders' errors are fatal either way)."""

    realtime: bool = False
    speed: float = checked(1.0, gt=0)
    max_frames: int | None = checked(None, ge=0, optional=True)
    strict: bool = False

    def __post_init__(self) -> None:
        check_fields(self)


class _Pacer:
    """Maps data time (s) to wall-clock release time; waits, bounded by a deadline."""

    def __init__(self, config: ReplayConfig):
        self.config = config
        self._t0: float | None = None
        self._w0 = 0.0

    def ready(self, t_data: float, deadline: float | None) -> bool:
        """Wait until ``t_data`` is due; False if ``deadline`` (monotonic s) came first."""
        if not self.config.realtime:
            return True
        now = time.monotonic()
        if self._t0 is None:
            self._t0, self._w0 = t_data, now
        due = self._w0 + (t_data - self._t0) / self.config.speed
        if due <= now:
            return True
        if deadline is not None and deadline < due:
            time.sleep(max(0.0, deadline - now))
            return False
        time.sleep(due - now)
        return True


def _deadline(timeout: float | None) -> float | None:
    return None if timeout is None else time.monotonic() + timeout


class _CountsMalformed:
    """What both replay sources do with a malformed line they skip: count it in ``dropped``
    under its reason, log it rate-limited with its line number (``Source.drop``), and keep the
    line numbers and errors of the first ``MAX_MALFORMED_EXAMPLES`` in ``malformed_lines``
    [(line, "what")]."""

    MAX_MALFORMED_EXAMPLES = 10
    malformed_lines: list[tuple[int, str]]

    def _count_malformed(self, reason: str, line: int, what: str) -> None:
        if len(self.malformed_lines) < self.MAX_MALFORMED_EXAMPLES:
            self.malformed_lines.append((line, what))
        self.drop(reason, 1, f"line {line}: {what}")


#: loader formats (``hit.data.loaders.FORMATS``) with a lenient ``bad_lines`` mode
LENIENT_FORMATS = ("ngsim", "ngsim_us101_extract", "sumo_fcd")


class TracksReplaySource(_CountsMalformed, Source):
    """Frames from a loader-readable file (``path``) or a ``Tracks`` (``tracks=``).

    One frame per (source, t); frames ordered by t (ties by source name index); each
    source numbers its frames 0, 1, 2, ...; a repeated track_id at one (source, t) keeps the
    first row and counts the others in ``dropped``. ``load_report`` holds the loader's
    report after ``open()``.

    **Malformed lines.** NGSIM CSV and SUMO FCD files (``LENIENT_FORMATS``) are loaded with
    ``bad_lines="skip"``: a malformed line (NGSIM: wrong field count, a non-number, a missing /
    NaN / inf value, a negative id; SUMO: a ``<vehicle>`` with a missing or non-numeric
    attribute; a truncated or malformed XML file ends the readable part, every record before
    the break is replayed and the break counted once) is skipped, counted in ``dropped``
    under the loader's reason, logged rate-limited with its line number, the first
    ``MAX_MALFORMED_EXAMPLES`` kept in ``malformed_lines``; every other line is replayed.
    Every other row the loader skipped (duplicate (id, time), out of order, blank line,
    ``<person>``) is counted in ``dropped`` under the loader's reason too, so ``dropped`` holds
    all that the file had and the replay does not. ``strict`` (``ReplayConfig``) loads with
    ``bad_lines="strict"``: the first malformed line raises ``DataFormatError`` naming the file,
    the line and why (``hit.data.loaders._common``).
    """

    def __init__(self, path=None, *, tracks: Tracks | None = None, config: ReplayConfig | None = None,
                 fmt: str = "auto", loader_options: dict | None = None, **overrides):
        if (path is None) == (tracks is None):
            raise ConfigError("TracksReplaySource needs exactly one of path or tracks")
        self.config = checked_replace(config or ReplayConfig(), overrides, "TracksReplaySource")
        super().__init__(f"replay:{path}" if path is not None else "replay:tracks")
        self.path = None if path is None else Path(path)
        self._tracks, self._fmt, self._loader_options = tracks, fmt, dict(loader_options or {})
        self.load_report = None
        self.malformed_lines: list[tuple[int, str]] = []
        self._pacer = _Pacer(self.config)
        self._bounds: np.ndarray = np.zeros(0, np.int64)
        self._next = 0
        self._sent = 0
        self._seq: dict[str, int] = {}

    def _open(self) -> None:
        if self._tracks is None:
            from hit.data.loaders import detect_format, load

            fmt = detect_format(self.path) if self._fmt == "auto" and self.path.exists() else self._fmt
            options = dict(self._loader_options)
            if fmt in LENIENT_FORMATS:
                options.setdefault("bad_lines", "strict" if self.config.strict else "skip")
            self._tracks, self.load_report = load(self.path, fmt, **options)
            self._count_skipped(self.load_report)
        tr = self._tracks
        order = np.lexsort((tr.track_id, tr.source, tr.t))
        tr = tr.take(order)
        n = len(tr)
        same_key = np.zeros(max(n - 1, 0), bool)
        if n > 1:
            same_key = (np.diff(tr.t) == 0) & (np.diff(tr.source) == 0)
            dup = same_key & (np.diff(tr.track_id) == 0)
            if dup.any():
                keep = np.concatenate([[True], ~dup])
                self.drop("duplicate track_id at one timestamp (later rows dropped)", int(dup.sum()))
                tr = tr.take(keep)
                n = len(tr)
                same_key = (np.diff(tr.t) == 0) & (np.diff(tr.source) == 0)
        starts = np.concatenate([[0], np.nonzero(~same_key)[0] + 1]) if n else np.zeros(0, np.int64)
        self._bounds = np.concatenate([starts, [n]]).astype(np.int64)
        self._tracks = tr

    def _count_skipped(self, report) -> None:
        """Every row the loader skipped into ``dropped``: malformed lines one by one (with their
        line numbers), the other reasons in one count each (with their first line)."""
        listed = Counter()
        for line, reason, detail in getattr(report, "malformed", ()):
            self._count_malformed(reason, line, detail)
            listed[reason] += 1
        for reason, n in report.skipped.items():
            rest = n - listed[reason]
            if rest > 0:
                first = report.examples.get(reason)
                self.drop(reason, rest, None if first is None else f"first at line {first}")

    @property
    def n_frames(self) -> int:
        """Frames in the file (after ``open()``), before ``max_frames``."""
        return max(len(self._bounds) - 1, 0)

    @property
    def exhausted(self) -> bool:
        limit = self.config.max_frames
        return self._opened and (self._next >= self.n_frames or (limit is not None and self._sent >= limit))

    def _recv(self, timeout: float | None) -> TrackFrame | None:
        if self.exhausted:
            return None
        a, b = int(self._bounds[self._next]), int(self._bounds[self._next + 1])
        tr = self._tracks
        t = float(tr.t[a])
        if not self._pacer.ready(t, _deadline(timeout)):
            return None
        self._next += 1
        self._sent += 1
        rows = tr.take(slice(a, b))
        name = tr.sources[int(tr.source[a])]
        seq = self._seq.get(name, 0)
        self._seq[name] = seq + 1
        return TrackFrame(name, t, seq, rows)


class _NumberedLines:
    """A text file's lines as an iterator, numbered from 1 as they are read (``lineno``: the
    number of the last line handed out, i.e. the one a python-can reader is parsing)."""

    def __init__(self, fh):
        self._fh = fh
        self.lineno = 0

    def __iter__(self):
        return self

    def __next__(self) -> str:
        line = next(self._fh)
        self.lineno += 1
        return line

    def close(self) -> None:
        self._fh.close()


def _resumable_text_reader(suffix: str, lines: _NumberedLines):
    """python-can's reader for a text log (``.log`` CanutilsLogReader, ``.asc`` ASCReader,
    ``.trc`` TRCReader) over ``lines``, made resumable: a parse error ends python-can's
    generator, and ``iter(reader)`` again continues with the next line, keeping the header
    state (ASC base and start time, TRC version and columns) read once at the start."""
    import can

    base = {".log": can.CanutilsLogReader, ".asc": can.ASCReader, ".trc": can.TRCReader}[suffix]

    class Resumable(base):
        header_read = False

        def _extract_header(self):
            if self.header_read:
                return None
            first = super()._extract_header()
            self.header_read = True
            return first

    reader = Resumable(lines)
    if suffix == ".log":
        reader.header_read = True    # candump logs have no header
    return reader


class CanLogReplaySource(_CountsMalformed, Source):
    """Frames from an ARS408 CAN log (read by python-can), one per complete radar cycle.

    ``radar``: the decoder's ``Ars408Config`` (its DBC and the sensor id the log was recorded
    from; default: the shipped DBC, sensor id 0); a missing or non-ARS408 DBC, or one without
    the messages of that sensor id, raises ConfigError here, before the log is opened.
    ``decoder`` is the ``Ars408Decoder`` (it counts its drops into this source's
    ``dropped``; its ``stats`` are this source's). Cycles are closed by the next 0x60A, by
    ``cycle_timeout_s`` of silence in the log's clock, or at the end of the log. Decoded
    cycles wait in a ``CycleQueue`` of ``READY_CYCLES`` (``recv`` drains it before reading
    more of the log, so it holds at most 2 and never drops in practice).

    **Malformed lines.** Text logs (candump ``.log``, ``.asc``, ``.trc``) are read line by line
    with python-can's own parsers; a line the parser raises on is skipped, counted in
    ``dropped[MALFORMED_LINE]``, logged rate-limited with its line number (``drop``), and the
    line numbers and errors of the first ``MAX_MALFORMED_EXAMPLES`` are kept in
    ``malformed_lines`` [(line, "Type: message")]; every other line is still replayed. What
    python-can itself accepts is not a malformed line: lines the ASC / TRC readers ignore
    (comments, unknown events; TRC logs its own warning for short lines), and a candump line
    whose data has an odd number of hex digits (python-can reads the last digit as a byte;
    the decoder then sees a wrong frame and drops what it cannot use by its own reasons).
    A broken header (ASC / TRC) raises ``DataFormatError``: without it no line can be read.
    Bytes that are not UTF-8 are read as U+FFFD, so such a line is malformed, not fatal.
    Binary ``.blf``: records are not lines; a corrupt record ends the readable part of the
    file (python-can cannot find the next record): it is counted once in
    ``dropped[UNREADABLE_RECORD]`` and the replay ends cleanly there, after the messages
    before it. ``strict`` (``ReplayConfig``) raises ``DataFormatError`` instead, naming the
    file and, for text logs, the line.
    """

    READY_CYCLES = 64
    MALFORMED_LINE = "CAN log line skipped: malformed"
    UNREADABLE_RECORD = "CAN log record unreadable: rest of the file skipped"

    def __init__(self, path, *, radar: Ars408Config | None = None, config: ReplayConfig | None = None,
                 **overrides):
        self.config = checked_replace(config or ReplayConfig(), overrides, "CanLogReplaySource")
        super().__init__(f"replay:{path}")
        self.path = Path(path)
        self.decoder = Ars408Decoder(radar or Ars408Config(), dropped=self.dropped, drop_examples=self.drop_examples)
        self._pacer = _Pacer(self.config)
        self._reader = None
        self._lines: _NumberedLines | None = None
        self._iter = None
        self.malformed_lines: list[tuple[int, str]] = []
        self._held = None
        self._ready = CycleQueue(self, self.READY_CYCLES)
        self._eof = False
        self._seq = 0

    def _open(self) -> None:
        import can

        if not self.path.is_file():
            raise DataFormatError(self.path, "no such CAN log file")
        suffix = self.path.suffix.lower()
        if suffix in (".log", ".asc", ".trc"):
            self._lines = _NumberedLines(open(self.path, encoding="utf-8", errors="replace"))
            self._reader = _resumable_text_reader(suffix, self._lines)
        else:
            try:
                self._reader = can.LogReader(str(self.path))
            except ValueError as exc:
                raise DataFormatError(self.path, f"python-can cannot read this log type: {exc}") from exc
        self._iter = iter(self._reader)

    def _close(self) -> None:
        if self._reader is not None and hasattr(self._reader, "stop"):
            self._reader.stop()
        elif self._lines is not None:
            self._lines.close()

    @property
    def exhausted(self) -> bool:
        limit = self.config.max_frames
        return self._opened and ((self._eof and not self._ready) or (limit is not None and self._seq >= limit))

    def _next_message(self):
        if self._held is not None:
            msg, self._held = self._held, None
            return msg
        while True:
            try:
                return next(self._iter)
            except StopIteration:
                return None
            except Exception as exc:  # a reader's parse error (python-can raises what the line gives)
                if not self._skip_malformed(exc):
                    return None
                self._iter = iter(self._reader)     # resume after the bad line

    def _skip_malformed(self, exc: Exception) -> bool:
        """Count (or, strict, raise for) the reader's parse error ``exc``; True if reading can
        go on with the next line, False if the readable part of the file ended (binary log)."""
        what = f"{type(exc).__name__}: {exc}"
        if isinstance(exc, OSError):     # the file, not a line: no line after it to go on with
            raise DataFormatError(self.path, f"CAN log unreadable: {what}") from exc
        if self._lines is None:      # binary: no next record to find
            if self.config.strict:
                raise DataFormatError(self.path, f"CAN log record unreadable: {what}") from exc
            self.drop(self.UNREADABLE_RECORD, 1, what)
            return False
        line = self._lines.lineno
        if self.config.strict or not self._reader.header_read:
            reason = "malformed CAN log line" if self._reader.header_read else "CAN log header unreadable"
            raise DataFormatError(self.path, f"{reason} ({what})", line=line) from exc
        self._count_malformed(self.MALFORMED_LINE, line, what)
        return True

    def _recv(self, timeout: float | None) -> TrackFrame | None:
        deadline = _deadline(timeout)
        while not self._ready and not self._eof:
            msg = self._next_message()
            if msg is None:
                self._eof = True
                self._ready.extend(self.decoder.close_cycle("end of log"))
                break
            if not self._pacer.ready(msg.timestamp, deadline):
                self._held = msg
                return None
            self._ready.extend(self.decoder.expire(msg.timestamp))
            self._ready.extend(self.decoder.feed(msg))
        if not self._ready or self.exhausted:
            return None
        cyc = self._ready.get(0)
        frame = TrackFrame(self.decoder.config.source, cyc.t, self._seq, cyc.tracks)
        self._seq += 1
        return frame


def open_replay(path, **options) -> Source:
    """A replay source for ``path``: CAN logs (``.log .asc .blf .trc``) -> ``CanLogReplaySource``,
    anything else -> ``TracksReplaySource``. Options go to the chosen class."""
    suffix = Path(path).suffix.lower()
    if suffix in CAN_LOG_SUFFIXES:
        return CanLogReplaySource(path, **options)
    return TracksReplaySource(path, **options)
