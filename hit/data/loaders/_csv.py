"""Strict, fast CSV reading for the loaders: numbers in, clear errors out.

What is *fatal* (``DataFormatError`` naming file, 1-based line, column, reason) and
what is *content* (the row is kept here as NaN and the loader skips and counts it):

fatal (the file is not what it claims to be)
    * not UTF-8 text, NUL bytes;
    * an empty file, or a header that lacks a required column;
    * a row whose field count differs from the header's (a truncated last line
      is this case: ``row has 7 fields, header has 12 (file truncated?)``);
    * a cell that is not a number where a number is expected (``expected a number,
      got 'abc'``), or not an integer where an integer is expected.

content (returned as NaN; the loader decides and counts)
    * an empty cell, ``nan`` / ``NaN``, ``inf``: the loader skips rows with such a
      value in a required column as "missing or NaN value in column 'X'".

Blank lines are ignored and counted by the loader as "blank line".

``bad_lines="skip"`` turns the fatal *line* problems into content: a line that is not UTF-8,
holds a NUL byte, has the wrong number of fields or a cell that is not a number (an integer)
is left out of the table and listed in ``CsvTable.malformed`` as (line, reason, detail), the
reason one of ``MALFORMED_REASONS``; the rest of the file is read. Clean chunks take the same
vectorised path as with ``"error"``; only a chunk with a bad line is re-parsed line by line.
``stop_after_bad=True`` stops reading after the chunk of the first bad line (a caller that
will fail on it need not read the rest). Problems of the whole file (empty, header, gzip
stream) stay fatal.

Fields are split on ``,`` without quoting: none of the supported formats (NGSIM,
highD) quotes fields, and a stray quote then shows up as a bad number on its own
line instead of silently swallowing the following lines. A ``\\r\\n`` line end is
accepted. A cut that happens to fall exactly inside the last field of the last line
(the row still has all its fields) cannot be told from a short number; such a file
is read, with ``last_line_unterminated`` set so the loader can note it.

The file is read in chunks of lines (bounded memory for multi-GB NGSIM files), with
a tqdm bar over bytes for large files. A name ending in ``.gz`` is read through gzip
(``us101.csv.gz``); a broken or truncated gzip stream is fatal like a truncated file.
"""
from __future__ import annotations

import gzip
import os
import zlib
from dataclasses import dataclass, field
from itertools import islice
from pathlib import Path
from typing import Sequence

import numpy as np
from tqdm import tqdm

from hit.errors import ConfigError, DataFormatError

CHUNK_LINES = 200_000
PROGRESS_MIN_BYTES = 64 * 2**20

#: reasons of the lines ``read_csv(bad_lines="skip")`` leaves out (``CsvTable.malformed``)
NOT_UTF8 = "malformed line: not UTF-8 text"
NUL_BYTE = "malformed line: NUL byte (binary garbage?)"
FIELD_COUNT = "malformed line: wrong number of fields"
NOT_A_NUMBER = "malformed line: not a number"
NOT_AN_INTEGER = "malformed line: not an integer"
MALFORMED_REASONS = (NOT_UTF8, NUL_BYTE, FIELD_COUNT, NOT_A_NUMBER, NOT_AN_INTEGER)


@dataclass
class CsvTable:
    """Columns read from one CSV file.

    ``cols`` maps each requested column name (as the caller spelled it) to a 1-D
    array over the data rows: float64 for numeric columns (NaN where the cell was
    empty or NaN), ``str`` arrays for text columns. ``line`` holds the 1-based file
    line number of each row (int64). Optional columns absent from the header are
    missing from ``cols``. ``malformed``: lines left out by ``bad_lines="skip"``, as
    (1-based line, reason from ``MALFORMED_REASONS``, detail) in file order.
    """

    path: Path
    header: list[str]
    line: np.ndarray
    cols: dict[str, np.ndarray]
    blank_lines: int = 0
    first_blank_line: int | None = None
    last_line_unterminated: bool = False
    malformed: list[tuple[int, str, str]] = field(default_factory=list)
    rows: int = field(init=False)

    def __post_init__(self) -> None:
        self.rows = int(self.line.shape[0])

    def __len__(self) -> int:
        return self.rows

    def has(self, name: str) -> bool:
        return name in self.cols


#: what a broken gzip stream raises while it is read
GZIP_ERRORS = (EOFError, gzip.BadGzipFile, zlib.error)


def open_binary(path: Path):
    """``path`` opened for binary reading, through gzip when its name ends in ``.gz``.
    Raises ``DataFormatError`` when it cannot be opened."""
    try:
        return gzip.open(path, "rb") if path.name.lower().endswith(".gz") else open(path, "rb")
    except OSError as exc:
        raise DataFormatError(path, f"cannot open ({exc.strerror or exc})") from exc


def read_header(path) -> list[str]:
    """The first line of ``path`` split on commas (stripped, BOM removed); [] if empty."""
    path = Path(path)
    try:
        with open_binary(path) as f:
            first = f.readline(1 << 20)
    except GZIP_ERRORS as exc:
        raise DataFormatError(path, f"broken gzip stream ({exc})") from exc
    except OSError as exc:
        raise DataFormatError(path, f"cannot open ({exc.strerror or exc})") from exc
    try:
        text = first.decode("utf-8")
    except UnicodeDecodeError:
        return []
    text = text.lstrip("\ufeff").rstrip("\r\n")
    return [h.strip() for h in text.split(",")] if text.strip() else []


def read_csv(
    path,
    numeric: Sequence[str] = (),
    integer: Sequence[str] = (),
    text: Sequence[str] = (),
    optional: Sequence[str] = (),
    progress: bool | None = None,
    bad_lines: str = "error",
    stop_after_bad: bool = False,
) -> CsvTable:
    """Read the named columns of a headed CSV file.

    ``numeric`` columns become float64, ``integer`` columns float64 holding whole
    numbers (checked; NaN allowed), ``text`` columns str. Header names are matched
    case-insensitively after stripping spaces. Names listed in ``optional`` may be
    missing from the header. ``progress=None`` shows a bar for files over 64 MiB.
    Raises ``DataFormatError`` for the fatal problems listed in the module docstring;
    ``bad_lines="skip"`` lists bad lines in ``CsvTable.malformed`` instead (module docstring).
    """
    if bad_lines not in ("error", "skip"):
        raise ConfigError(f"bad_lines must be 'error' or 'skip', got {bad_lines!r}")
    path = Path(path)
    kinds = {**{n: "float" for n in numeric}, **{n: "int" for n in integer}, **{n: "str" for n in text}}
    try:
        size = os.path.getsize(path)
    except OSError as exc:
        raise DataFormatError(path, f"cannot open ({exc.strerror or exc})") from exc
    try:
        with open_binary(path) as f:
            return _read_open_csv(path, f, size, kinds, optional, progress, bad_lines == "skip", stop_after_bad)
    except GZIP_ERRORS as exc:
        raise DataFormatError(path, f"broken gzip stream ({exc})") from exc


def _read_open_csv(path: Path, f, size: int, kinds: dict[str, str], optional: Sequence[str],
                   progress: bool | None, skip_bad: bool = False, stop_after_bad: bool = False) -> CsvTable:
    """``read_csv`` on the open binary file ``f`` (``size``: its size on disk, for the bar);
    ``skip_bad``: ``bad_lines="skip"``."""
    head_raw = f.readline()
    if not head_raw.strip():
        raise DataFormatError(path, "empty file, expected a header line", line=1)
    head = _decode(path, head_raw, 1).lstrip("\ufeff").rstrip("\r\n")
    header = [h.strip() for h in head.split(",")]
    lookup = {h.lower(): i for i, h in enumerate(header)}
    index: dict[str, int] = {}
    missing = []
    for name in kinds:
        i = lookup.get(name.lower())
        if i is None:
            if name not in optional:
                missing.append(name)
        else:
            index[name] = i
    if missing:
        raise DataFormatError(path, f"header lacks column(s) {missing}; header is {header}", line=1)
    n_fields = len(header)

    parts: dict[str, list[np.ndarray]] = {n: [] for n in index}
    lines_parts: list[np.ndarray] = []
    blank = 0
    first_blank = None
    unterminated = False
    malformed: list[tuple[int, str, str]] = []
    line_no = 2  # file line of the next raw line
    show = (size >= PROGRESS_MIN_BYTES) if progress is None else progress
    total = None if path.name.lower().endswith(".gz") else size    # gzip: decompressed bytes, total unknown
    with tqdm(total=total, unit="B", unit_scale=True, desc=f"read {path.name}", disable=not show,
              leave=False) as bar:
        bar.update(len(head_raw))
        while True:
            raw = list(islice(f, CHUNK_LINES))
            if not raw:
                break
            bar.update(sum(map(len, raw)))
            if not raw[-1].endswith(b"\n"):
                unterminated = True
            if skip_bad:
                got = _skip_bad_chunk(path, raw, line_no, n_fields, index, kinds, unterminated)
                for name, arr in got.cols.items():
                    parts[name].append(arr)
                lines_parts.append(got.line)
                malformed.extend(got.malformed)
                blank += got.blank
                if first_blank is None:
                    first_blank = got.first_blank
                line_no += len(raw)
                if stop_after_bad and malformed:
                    break
                continue
            chunk_text = _decode_chunk(path, raw, line_no)
            lines = chunk_text.replace("\r\n", "\n").split("\n")
            if chunk_text.endswith("\n"):
                lines.pop()  # the empty string after the final line end
            if "\x00" in chunk_text:
                i = next(k for k, s in enumerate(lines) if "\x00" in s)
                raise DataFormatError(path, "NUL byte in text (binary garbage?)", line=line_no + i)
            rows = [s.split(",") for s in lines]
            nf = np.fromiter(map(len, rows), dtype=np.int64, count=len(rows))
            line_nums = np.arange(line_no, line_no + len(rows), dtype=np.int64)
            bad = np.nonzero(nf != n_fields)[0]
            if bad.size:
                is_blank = np.array([nf[i] == 1 and not rows[i][0].strip() for i in bad], dtype=bool)
                if is_blank.any():
                    blank += int(is_blank.sum())
                    if first_blank is None:
                        first_blank = int(line_nums[bad[is_blank][0]])
                bad_rows = bad[~is_blank]
                if bad_rows.size:
                    first_bad = int(bad_rows[0])
                    # report the earliest problem: check the numbers of the rows before it first
                    good_before = [k for k in range(first_bad) if nf[k] == n_fields]
                    _convert_all(path, [rows[k] for k in good_before], line_nums[good_before], index, kinds)
                    last = (line_no + len(rows) - 1 == line_nums[first_bad]) and unterminated
                    hint = " (file truncated?)" if last else ""
                    raise DataFormatError(
                        path, f"row has {nf[first_bad]} fields, header has {n_fields}{hint}",
                        line=int(line_nums[first_bad]),
                    )
                keep = np.ones(len(rows), dtype=bool)
                keep[bad] = False
                rows = [r for r, k in zip(rows, keep) if k]
                line_nums = line_nums[keep]
            converted = _convert_all(path, rows, line_nums, index, kinds)
            for name, arr in converted.items():
                parts[name].append(arr)
            lines_parts.append(line_nums)
            line_no += len(lines)
    cols = {}
    for name in index:
        if parts[name]:
            cols[name] = np.concatenate(parts[name])
        else:
            cols[name] = np.zeros(0, dtype=np.str_ if kinds[name] == "str" else np.float64)
    line_arr = np.concatenate(lines_parts) if lines_parts else np.zeros(0, np.int64)
    return CsvTable(path=path, header=header, line=line_arr, cols=cols, blank_lines=blank,
                    first_blank_line=first_blank, last_line_unterminated=unterminated, malformed=malformed)


@dataclass
class _Chunk:
    """One chunk read with ``bad_lines="skip"``: its good rows' columns and lines, its bad lines."""

    cols: dict[str, np.ndarray]
    line: np.ndarray
    malformed: list[tuple[int, str, str]]
    blank: int = 0
    first_blank: int | None = None


def _skip_bad_chunk(path: Path, raw: list[bytes], first_line: int, n_fields: int, index: dict[str, int],
                    kinds: dict[str, str], unterminated: bool) -> _Chunk:
    """The raw lines ``raw`` (file lines ``first_line``...) as a ``_Chunk``: the vectorised path of
    ``_read_open_csv`` when every line is good, else line by line, bad lines listed."""
    bad: dict[int, tuple[str, str]] = {}      # index in raw -> (reason, detail)
    try:
        text = b"".join(raw).decode("utf-8")
        lines = text.replace("\r\n", "\n").split("\n")
        if text.endswith("\n"):
            lines.pop()
    except UnicodeDecodeError:
        text = None
        lines = []
        for i, r in enumerate(raw):
            try:
                lines.append(r.decode("utf-8").rstrip("\n").removesuffix("\r"))
            except UnicodeDecodeError as exc:
                bad[i] = (NOT_UTF8, f"byte 0x{r[exc.start]:02x} at offset {exc.start} in the line")
                lines.append("")
    rows = [s.split(",") for s in lines]
    nf = np.fromiter(map(len, rows), dtype=np.int64, count=len(rows))
    blank_idx = []
    for i in np.nonzero(nf != n_fields)[0].tolist():
        if i in bad:
            continue
        if nf[i] == 1 and not rows[i][0].strip():
            blank_idx.append(i)
        else:
            cut = " (file truncated?)" if i == len(rows) - 1 and unterminated else ""
            bad[i] = (FIELD_COUNT, f"row has {nf[i]} fields, header has {n_fields}{cut}")
    if "\x00" in (text if text is not None else "".join(lines)):
        for i, s in enumerate(lines):
            if "\x00" in s:
                bad[i] = (NUL_BYTE, f"NUL byte at offset {s.index(chr(0))} in the line")
    skip = set(bad) | set(blank_idx)
    keep = [i for i in range(len(rows)) if i not in skip] if skip else range(len(rows))
    good = [rows[i] for i in keep] if skip else rows
    out = {}
    cell_bad: dict[int, tuple[str, str]] = {}     # index in good -> first bad cell
    for name, j in index.items():
        cells = [r[j] for r in good]
        try:
            out[name] = _convert(cells, kinds[name])
        except _BadCell:
            arr, errs = _convert_each(cells, kinds[name])
            out[name] = arr
            for k, (reason, why) in errs.items():
                cell_bad.setdefault(k, (reason, f"column {name!r}: {why}"))
    line_arr = first_line + (np.asarray(keep, dtype=np.int64) if skip else np.arange(len(rows), dtype=np.int64))
    if cell_bad:
        for k, what in cell_bad.items():
            bad[keep[k]] = what
        ok = np.ones(len(good), dtype=bool)
        ok[list(cell_bad)] = False
        out = {name: arr[ok] for name, arr in out.items()}
        line_arr = line_arr[ok]
    malformed = [(first_line + i, *bad[i]) for i in sorted(bad)]
    return _Chunk(out, line_arr, malformed, len(blank_idx), first_line + blank_idx[0] if blank_idx else None)


def _convert_each(cells: list[str], kind: str) -> tuple[np.ndarray, dict[int, tuple[str, str]]]:
    """Cell by cell (``_convert`` failed): the column, NaN where a cell is bad, and the bad
    cells {index: (reason, "expected ..., got ...")}."""
    out = np.empty(len(cells), dtype=np.float64)
    errs: dict[int, tuple[str, str]] = {}
    for i, c in enumerate(cells):
        try:
            out[i] = _convert_slow([c])[0]
        except _BadCell as bad:
            out[i] = np.nan
            errs[i] = (NOT_A_NUMBER, bad.reason)
            continue
        if kind == "int" and np.isfinite(out[i]) and out[i] != np.floor(out[i]):
            errs[i] = (NOT_AN_INTEGER, f"expected an integer, got {c.strip()!r}")
            out[i] = np.nan
    return out, errs


def _decode(path: Path, raw: bytes, line: int) -> str:
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise DataFormatError(path, f"not UTF-8 text (byte 0x{raw[exc.start]:02x} at offset {exc.start} in the line)",
                              line=line) from exc


def _decode_chunk(path: Path, raw: list[bytes], first_line: int) -> str:
    blob = b"".join(raw)
    try:
        return blob.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = first_line + blob.count(b"\n", 0, exc.start)
        start = blob.rfind(b"\n", 0, exc.start) + 1
        raise DataFormatError(
            path, f"not UTF-8 text (byte 0x{blob[exc.start]:02x} at offset {exc.start - start} in the line)",
            line=line,
        ) from exc


def _convert_all(path, rows, line_nums, index, kinds) -> dict[str, np.ndarray]:
    """Convert the wanted columns of ``rows``; on any bad cell raise for the earliest one."""
    out = {}
    failures = []
    for name, j in index.items():
        cells = [r[j] for r in rows]
        try:
            out[name] = _convert(cells, kinds[name])
        except _BadCell as bad:
            failures.append((bad.row, name, bad.reason))
    if failures:
        row, name, reason = min(failures, key=lambda f: f[0])
        raise DataFormatError(path, reason, line=int(line_nums[row]), column=name)
    return out


class _BadCell(Exception):
    def __init__(self, row: int, reason: str):
        super().__init__(reason)
        self.row = row
        self.reason = reason


def _convert(cells: list[str], kind: str) -> np.ndarray:
    if kind == "str":
        return np.array([c.strip() for c in cells], dtype=np.str_) if cells else np.zeros(0, np.str_)
    joined = "".join(cells)
    try:
        if "_" in joined or not joined.isascii():  # float() and numpy accept '1_000' and non-ASCII digits
            raise ValueError
        arr = np.array(cells, dtype=np.float64)
    except ValueError:
        arr = _convert_slow(cells)
    if kind == "int":
        finite = np.isfinite(arr)
        frac = np.zeros(arr.shape, dtype=bool)
        frac[finite] = arr[finite] != np.floor(arr[finite])
        if frac.any():
            i = int(np.argmax(frac))
            raise _BadCell(i, f"expected an integer, got {cells[i].strip()!r}")
    return arr


def _convert_slow(cells: list[str]) -> np.ndarray:
    """Cell by cell: empty -> NaN, otherwise float(); raise _BadCell at the first bad cell."""
    out = np.empty(len(cells), dtype=np.float64)
    for i, c in enumerate(cells):
        s = c.strip()
        if not s:
            out[i] = np.nan
            continue
        if "_" in s or not s.isascii():
            raise _BadCell(i, f"expected a number, got {c!r}")
        try:
            out[i] = float(s)
        except ValueError:
            raise _BadCell(i, f"expected a number, got {c!r}") from None
    return out
