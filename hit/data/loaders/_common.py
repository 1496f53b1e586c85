"""Shared loader steps: the report, row cleaning (NaN, duplicates, order), track splitting.

Every loader turns its file into flat per-row arrays, then calls these in order:

1. ``drop_nonfinite``  rows with a missing/NaN/inf value in a required column are
   skipped, counted per column ("missing or NaN value in column 'X'").
2. ``clean_order``     sorts rows by (key, t); a second row with the same key and time
   is skipped as "duplicate (id, time)" (the first one in file order is kept); with
   ``strict_order`` a row whose time is earlier than an earlier-in-file row of the
   same key is skipped as "out of order (time goes back within the track)".
3. ``split_tracks``    a key whose rows have a time gap longer than ``split_gap_s`` (or
   whose ``breaks`` marker changes) is split into several tracks; the first keeps
   the key as track id, the k-th reuse gets ``key + k * stride`` (see ``id_stride``).

The skipped-row counts carry the 1-based file line of the first example.

Malformed lines (``bad_lines``, the NGSIM and SUMO FCD loaders). ``BAD_LINES``: "error" (the
default) -- a line that breaks the file's structure (wrong field count, a non-number; an XML
record without a required attribute) raises ``DataFormatError``, a missing / NaN / inf value
in a required column is skipped and counted; "skip" -- every malformed line (those, and a
missing / NaN / inf value or a negative id) is skipped, counted by reason and listed in
``SourceLoadReport.malformed`` with its line, and the rest of the file is read; "strict" --
the first malformed line (in file order) raises ``DataFormatError`` naming file, line and
reason (``raise_first_malformed``). Duplicate, out-of-order and blank lines are content in
every mode (skipped and counted as above).
"""
from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hit.errors import ConfigError, DataFormatError
from hit.schema import LoadReport, Tracks

#: the ``bad_lines`` modes of the NGSIM and SUMO FCD loaders (module docstring)
BAD_LINES = ("error", "skip", "strict")


@dataclass
class SourceLoadReport(LoadReport):
    """``LoadReport`` plus what a loader kept but wants a person to know.

    ``flagged``: rows kept with a caveat, by reason (e.g. "position is the front bumper:
    no length"), with ``flag_examples`` (first line). ``notes``: free-text remarks
    (clock form, id splits). ``track_ids``: source object id (str, as written in the
    file) -> int64 track id, for sources whose ids are not plain integers (SUMO).
    ``split_tracks``: number of extra tracks made by splitting reused ids. ``malformed``:
    the lines skipped as malformed (``bad_lines`` "skip" / "strict"), as (1-based line,
    reason, detail) in file order; each is also counted in ``skipped`` under its reason.
    """

    flagged: Counter = field(default_factory=Counter)
    flag_examples: dict[str, int] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    track_ids: dict[str, int] = field(default_factory=dict)
    split_tracks: int = 0
    malformed: list[tuple[int, str, str]] = field(default_factory=list)

    def skip_malformed(self, line: int, reason: str, detail: str) -> None:
        """Count one malformed line under ``reason`` and list it (line, reason, detail)."""
        self.skip(reason, 1, line)
        self.malformed.append((int(line), reason, detail))

    def flag(self, reason: str, count: int = 1, line: int | None = None) -> None:
        if count <= 0:
            return
        self.flagged[reason] += int(count)
        if line is not None and reason not in self.flag_examples:
            self.flag_examples[reason] = int(line)

    def summary(self) -> str:
        parts = [super().summary()]
        for reason, n in sorted(self.flagged.items()):
            ex = f" (first at line {self.flag_examples[reason]})" if reason in self.flag_examples else ""
            parts.append(f"  kept {n} rows with caveat: {reason}{ex}")
        parts.extend(f"  note: {n}" for n in self.notes)
        return "\n".join(parts)


def source_name(path) -> str:
    """File name without directory, ``.gz`` and the format suffix: ``fcd.xml.gz`` -> ``fcd``."""
    name = Path(path).name
    if name.endswith(".gz"):
        name = name[:-3]
    return Path(name).stem


def check_bad_lines(bad_lines: str) -> None:
    """ConfigError unless ``bad_lines`` is one of ``BAD_LINES``."""
    if bad_lines not in BAD_LINES:
        raise ConfigError(f"bad_lines must be one of {list(BAD_LINES)}, got {bad_lines!r}")


def drop_nonfinite(cols: dict[str, np.ndarray], required: list[str], line: np.ndarray,
                   report: LoadReport, labels: dict[str, str] | None = None, listing: bool = False) -> np.ndarray:
    """Boolean keep-mask over rows: False where a required column is not finite.

    Each skipped row is counted once, under the first required column (in ``required``
    order) that is bad; ``labels`` maps a key of ``cols`` to the name the file uses.
    ``listing`` (a ``SourceLoadReport`` read with ``bad_lines`` "skip" / "strict"): each
    skipped row is also listed in ``report.malformed`` with its line.
    """
    labels = labels or {}
    n = line.shape[0]
    keep = np.ones(n, dtype=bool)
    for name in required:
        bad = keep & ~np.isfinite(cols[name])
        if bad.any():
            label = labels.get(name, name)
            reason = f"missing or NaN value in column {label!r}"
            if listing:
                for i in np.nonzero(bad)[0].tolist():
                    v = cols[name][i]
                    report.skip_malformed(int(line[i]), reason, f"{label} is {'empty or NaN' if np.isnan(v) else v}")
            else:
                report.skip(reason, int(bad.sum()), int(line[np.argmax(bad)]))
            keep &= ~bad
    return keep


def drop_negative(cols: dict[str, np.ndarray], names: list[str], line: np.ndarray, report: SourceLoadReport,
                  labels: dict[str, str] | None = None, listing: bool = False) -> np.ndarray:
    """Boolean keep-mask over rows: False where a column of ``names`` (ids, frame numbers:
    never negative) is below 0; counted (and with ``listing`` listed) like ``drop_nonfinite``,
    as "negative value in column 'X'". NaN counts as not negative."""
    labels = labels or {}
    keep = np.ones(line.shape[0], dtype=bool)
    for name in names:
        with np.errstate(invalid="ignore"):
            bad = keep & (cols[name] < 0)
        if bad.any():
            label = labels.get(name, name)
            reason = f"negative value in column {label!r}"
            if listing:
                for i in np.nonzero(bad)[0].tolist():
                    report.skip_malformed(int(line[i]), reason, f"{label} is {cols[name][i]:g}")
            else:
                report.skip(reason, int(bad.sum()), int(line[np.argmax(bad)]))
            keep &= ~bad
    return keep


def raise_first_malformed(path, report: SourceLoadReport, bad_lines: str, whole: tuple[str, ...] = ()) -> None:
    """Sort ``report.malformed`` into file order; with ``bad_lines="strict"`` raise
    ``DataFormatError`` for the first one (file, line, "reason (detail)"; for a reason in
    ``whole`` the detail alone, which then is the whole message)."""
    report.malformed.sort(key=lambda m: m[0])
    if bad_lines == "strict" and report.malformed:
        line, reason, detail = report.malformed[0]
        raise DataFormatError(path, detail if reason in whole else f"{reason} ({detail})", line=line)


def clean_order(key: np.ndarray, t: np.ndarray, line: np.ndarray, report: LoadReport,
                strict_order: bool = False, what: str = "id") -> np.ndarray:
    """Indices of the rows to keep, sorted by (key, t). Inputs are in file order.

    key: (R,) int64; t: (R,) float64 seconds; line: (R,) int64 1-based file lines.
    """
    n = key.shape[0]
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    file_pos = np.arange(n)
    order = np.lexsort((file_pos, t, key))
    k, tt = key[order], t[order]
    dup = np.zeros(n, dtype=bool)
    dup[1:] = (k[1:] == k[:-1]) & (tt[1:] == tt[:-1])
    if dup.any():
        report.skip(f"duplicate ({what}, time)", int(dup.sum()), int(line[order][dup].min()))
    order = order[~dup]
    if strict_order and order.size:
        # per key, in file order: running max of the time of the rows before
        fo = np.sort(order)  # file order of the surviving rows
        by_key = fo[np.argsort(key[fo], kind="stable")]
        kk, t_f = key[by_key], t[by_key]
        t0 = t_f.min()
        span = float(t_f.max() - t0) + 1.0
        gid = np.concatenate([[0], np.cumsum(kk[1:] != kk[:-1])])
        shifted = (t_f - t0) + gid * span
        run_max = np.maximum.accumulate(shifted)
        prev_max = np.concatenate([[-np.inf], run_max[:-1]])
        same_key_prev = np.concatenate([[False], kk[1:] == kk[:-1]])
        late = same_key_prev & (shifted < prev_max)
        if late.any():
            report.skip("out of order (time goes back within the track)", int(late.sum()),
                        int(line[by_key][late].min()))
            drop = np.zeros(n, dtype=bool)
            drop[by_key[late]] = True
            order = order[~drop[order]]
    return order


def id_stride(max_id: int) -> int:
    """Stride for ids of split tracks: the smallest power of ten >= 1,000,000 above max_id."""
    stride = 1_000_000
    while stride <= max_id:
        stride *= 10
    return stride


def split_tracks(key: np.ndarray, t: np.ndarray, split_gap_s: float, report: SourceLoadReport,
                 breaks: np.ndarray | None = None, what: str = "id") -> np.ndarray:
    """Track ids (R,) int64 for rows sorted by (key, t), splitting reused keys.

    A new track starts within one key where the time step exceeds ``split_gap_s``
    seconds or ``breaks`` (any per-row marker, e.g. NGSIM Total_Frames) changes.
    The first track keeps ``key``; the k-th later one gets ``key + k * stride`` with
    ``stride = id_stride(max key)``, so ``track_id % stride`` is the source id.
    """
    n = key.shape[0]
    if n == 0:
        return key.astype(np.int64)
    same = np.zeros(n, dtype=bool)
    same[1:] = key[1:] == key[:-1]
    cut = same.copy()
    cut[1:] &= np.diff(t) > split_gap_s
    if breaks is not None:
        b = np.zeros(n, dtype=bool)
        b[1:] = breaks[1:] != breaks[:-1]
        cut |= same & b
    if not cut.any():
        return key.astype(np.int64)
    new_key = ~same
    grp = np.cumsum(new_key) - 1
    # k = number of cuts so far within the key
    cum = np.cumsum(cut)
    base = cum[np.nonzero(new_key)[0]][grp]
    k = cum - base
    stride = id_stride(int(key.max()))
    ids = key.astype(np.int64) + k.astype(np.int64) * stride
    extra = int(cut.sum())
    report.split_tracks += extra
    n_keys = int(np.unique(key[cut]).size)
    report.notes.append(
        f"{n_keys} {what}s reused: split into {extra} extra tracks at time gaps > {split_gap_s:g} s"
        + (" or a change of the vehicle's Total_Frames" if breaks is not None else "")
        + f"; the k-th reuse has track_id = {what} + k * {stride}"
    )
    return ids


def segment_starts(track_id: np.ndarray, t: np.ndarray, frame_dt: float) -> np.ndarray:
    """(R,) bool: row starts a new contiguous run (new track, or a gap > 1.5 frame_dt)."""
    n = track_id.shape[0]
    start = np.ones(n, dtype=bool)
    if n > 1:
        start[1:] = (track_id[1:] != track_id[:-1]) | (np.diff(t) > 1.5 * frame_dt)
    return start


def make_tracks(source: str, **cols) -> Tracks:
    """``Tracks`` (sorted) of one source from per-row columns; absent ones get the
    schema defaults of ``Tracks.from_columns``."""
    return Tracks.from_columns(sources=(source,), **cols).sorted()


def flag_unterminated(table, report: SourceLoadReport) -> None:
    """Flag the last row of a CSV whose last line has no line end: a cut inside its last
    field would look like a shorter number, so a person should look (kept, not skipped)."""
    if table.last_line_unterminated and len(table):
        report.flag("last line has no line end (file cut inside its last field?)", 1, int(table.line[-1]))
