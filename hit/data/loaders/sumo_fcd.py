"""SUMO floating-car-data (FCD) output: ``<fcd-export><timestep time=..><vehicle .../>``, plain or ``.gz``.

Attributes read per ``<vehicle>``: ``id, x, y, angle, speed`` (required), ``type``,
``acceleration``, ``lane``, ``length``, ``width`` (optional). ``<person>`` and
``<container>`` elements are skipped and counted.

Geometry. SUMO's ``x, y`` is the centre of the FRONT bumper, ``angle`` is degrees
clockwise from north (+y), so the unit heading in SUMO's frame is (sin a, cos a). The
centre is ``front - length/2 * heading``, with the length from the FCD ``length``
attribute if present, else ``lengths[type]``, else the front is kept and the rows are
counted in ``report.flagged``.

Frame. ``road_axis`` names the SUMO direction the simulated road runs along; our frame
is y along the road and x lateral increasing to the driver's right (a rotation, no
mirror): "x": y = X, x = -Y; "-x": y = -X, x = Y; "y": y = Y, x = X; "-y": y = -Y, x = -X
(X, Y in SUMO's frame, y up). Velocity = speed * heading, heading from ``angle``
(kept at stand-still). Acceleration = ``acceleration`` (SUMO's along-path value; if
absent, the derivative of ``speed``) * heading + the normal part of the
differentiated velocity vector (see ``_kinematics``).

Lanes. ``lane="edge_idx"`` -> ``idx`` (the text after the last underscore; internal
junction lanes ``:node_0_1`` alike). SUMO counts lanes from the RIGHT: idx 0 is the
rightmost lane, so a larger lane is further left (NGSIM is the other way round).

Ids. FCD vehicle ids are strings. If every id ends in digits and those numbers are
unique (``flow.17``, ``veh3``) the track id is that number; otherwise track ids are
0, 1, 2, ... in order of first appearance. Either way deterministic; the mapping is in
``report.track_ids`` (SUMO id -> track id), for joining per-vehicle driver labels.

Class: ``classes[type]`` if given, else from the type name ("truck", "trailer",
"bus" -> TRUCK; "moto" -> MOTORCYCLE; "bike", "bicycle" -> BICYCLE), else CAR
(SUMO's default vehicle class is passenger).

Parsing uses pyexpat (the streaming parser under ``xml.etree.ElementTree.iterparse``)
directly, because it exposes the line of every element, so a bad attribute is
reported with its line; memory stays bounded to the output arrays.
Fatal: malformed or truncated XML, a root other than ``fcd-export``, a missing
required attribute, a non-number. Skipped, counted: NaN values, duplicate (id, time),
rows whose time goes back within a vehicle (FCD is written in time order).

Malformed records (``bad_lines``, ``hit.data.loaders._common``): "error" (default) as above;
"skip" -- a ``<vehicle>`` that lacks a required attribute, has one that is not a number or a
missing / NaN / inf one, or stands outside a ``<timestep>`` (and the vehicles of a
``<timestep>`` whose time is not a number) is skipped, counted by reason and listed with its
line in ``report.malformed``; malformed or truncated XML (or a broken gzip stream) ends the
readable part: every record before the break is loaded and the break is counted once
(``XML_BREAK`` / ``GZIP_BREAK``) with its line. Clean chunks are converted vectorised as with
"error"; only a chunk with a bad number is converted value by value. "strict" -- the first
malformed record (or the break) raises ``DataFormatError`` with file, line and reason. The
root element and an empty file stay fatal in every mode.
"""
from __future__ import annotations

import gzip
import re
import zlib
from pathlib import Path
from xml.parsers import expat

import numpy as np
from tqdm import tqdm

from hit.errors import ConfigError, DataFormatError
from hit.schema import ObjectClass, Tracks

from . import _kinematics as kin
from ._common import (
    SourceLoadReport,
    check_bad_lines,
    clean_order,
    drop_nonfinite,
    make_tracks,
    raise_first_malformed,
    segment_starts,
    source_name,
)

# (our x, our y) = M @ (SUMO X, SUMO Y)
ROAD_AXES = {
    "x": np.array([[0.0, -1.0], [1.0, 0.0]]),
    "-x": np.array([[0.0, 1.0], [-1.0, 0.0]]),
    "y": np.array([[1.0, 0.0], [0.0, 1.0]]),
    "-y": np.array([[-1.0, 0.0], [0.0, -1.0]]),
}
REQUIRED = ("id", "x", "y", "angle", "speed")
TYPE_WORDS = ((("truck", "trailer", "bus", "coach", "delivery"), ObjectClass.TRUCK),
              (("moto",), ObjectClass.MOTORCYCLE), (("bike", "bicycle"), ObjectClass.BICYCLE))
NUMERIC_SUFFIX = re.compile(r"(\d+)$")
NORMAL_SPAN = 1
PROGRESS_MIN_BYTES = 64 * 2**20

#: reasons of the records ``bad_lines="skip"`` leaves out (besides "missing or NaN value in column 'X'")
NOT_A_NUMBER = "malformed <vehicle>: attribute not a number"
OUTSIDE_TIMESTEP = "malformed <vehicle>: outside a <timestep>"
TIMESTEP_TIME = "malformed <vehicle>: its <timestep> has no valid time"
XML_BREAK = "malformed or truncated XML: rest of the file skipped"
GZIP_BREAK = "broken gzip stream: rest of the file skipped"


def lacks_attribute(name: str) -> str:
    """The skip reason of a ``<vehicle>`` without the required attribute ``name``."""
    return f"malformed <vehicle>: lacks attribute {name!r}"


def load_sumo_fcd(path, road_axis: str = "x", lengths: dict[str, float] | None = None, *,
                  widths: dict[str, float] | None = None, classes: dict[str, int] | None = None,
                  name: str | None = None, progress: bool | None = None,
                  bad_lines: str = "error") -> tuple[Tracks, SourceLoadReport]:
    """Load a SUMO FCD file (``.xml`` or ``.xml.gz``; metres, m/s, m/s^2, s).

    ``lengths`` / ``widths``: vType id -> metres, used where the FCD has no
    ``length`` / ``width`` attribute. ``bad_lines``: "error", "skip" or "strict" (module
    docstring). Returns (Tracks sorted by (track_id, t), report with ``track_ids`` = SUMO id
    -> track id).
    """
    if road_axis not in ROAD_AXES:
        raise ConfigError(f"road_axis must be one of {sorted(ROAD_AXES)}, got {road_axis!r}")
    check_bad_lines(bad_lines)
    path = Path(path)
    report = SourceLoadReport(path=str(path))
    rows = _parse(path, report, progress, bad_lines)
    lengths = lengths or {}
    widths = widths or {}
    classes = classes or {}

    n = len(rows["time"])
    for ln, reason, detail in rows["malformed"]:
        report.skip_malformed(ln, reason, detail)
    report.rows_read = n + sum(v for k, v in report.skipped.items() if k.endswith("(not a vehicle)")) \
        + len(rows["malformed"])
    line = rows["line"]
    col = {k: rows[k] for k in ("time", *FLOAT_ATTRS)}
    vidx, tidx, lane = rows["vid"], rows["type"], rows["lane"]
    type_names = rows["type_names"]

    # lengths / widths by type where the FCD has none
    for key, table in (("length", lengths), ("width", widths)):
        by_type = np.array([float(table.get(tn, np.nan)) for tn in type_names] or [np.nan])
        missing = ~np.isfinite(col[key])
        col[key][missing] = by_type[tidx[missing]] if n else col[key][missing]

    keep = drop_nonfinite(col, ["time", "x", "y", "angle", "speed"], line, report, listing=bad_lines != "error")
    raise_first_malformed(path, report, bad_lines, whole=(XML_BREAK, GZIP_BREAK))
    sel = np.nonzero(keep)[0]

    # SUMO id -> track id
    names = rows["vid_names"]
    track_of = _track_ids(names)
    report.track_ids = dict(zip(names, track_of.tolist()))
    tid = track_of[vidx[sel]] if n else np.zeros(0, np.int64)
    t = col["time"][sel]
    order = sel[clean_order(tid, t, line[sel], report, strict_order=True, what="vehicle id")]
    tid = track_of[vidx[order]] if n else np.zeros(0, np.int64)
    t = col["time"][order]

    m = ROAD_AXES[road_axis]
    a = np.radians(col["angle"][order])
    hx_s, hy_s = np.sin(a), np.cos(a)  # heading, SUMO frame
    length = col["length"][order]
    no_len = ~np.isfinite(length)
    if no_len.any():
        missing_types = sorted({type_names[i] for i in np.unique(tidx[order][no_len]).tolist()})
        report.flag(f"position is the front bumper: no length for type(s) {missing_types}",
                    int(no_len.sum()), int(line[order][no_len].min()))
    half = 0.5 * np.where(no_len, 0.0, length)
    cx_s = col["x"][order] - half * hx_s
    cy_s = col["y"][order] - half * hy_s
    x = m[0, 0] * cx_s + m[0, 1] * cy_s
    y = m[1, 0] * cx_s + m[1, 1] * cy_s
    ux = m[0, 0] * hx_s + m[0, 1] * hy_s
    uy = m[1, 0] * hx_s + m[1, 1] * hy_s

    dt = _frame_dt(tid, t)
    seg = segment_starts(tid, t, dt)
    accel = col["acceleration"][order]
    if np.all(np.isfinite(accel)):
        a_t = accel
    else:
        a_t = np.where(np.isfinite(accel), accel, kin.derivative(col["speed"][order], t, seg))
        report.notes.append("no acceleration attribute in some rows: along-path acceleration differentiated from speed")
    vx, vy, ax, ay = kin.velocity_acceleration(col["speed"][order], a_t, ux, uy, t, seg, span=NORMAL_SPAN)

    type_cls = np.array([_class_of(tn, classes) for tn in type_names] or [int(ObjectClass.CAR)], dtype=np.int16)
    cols = dict(track_id=tid, t=t, x=x, y=y, vx=vx, vy=vy, ax=ax, ay=ay, heading=np.arctan2(uy, ux),
                length=length, width=col["width"][order],
                cls=type_cls[tidx[order]] if n else np.zeros(0, np.int16), lane=lane[order])
    tracks = make_tracks(name or source_name(path), **cols)
    report.rows_kept = len(tracks)
    return tracks, report


def _class_of(type_name: str, classes: dict) -> int:
    if type_name in classes:
        return int(classes[type_name])
    low = type_name.lower()
    for words, oc in TYPE_WORDS:
        if any(w in low for w in words):
            return int(oc)
    return int(ObjectClass.CAR)


def _track_ids(names: list[str]) -> np.ndarray:
    """int64 track id per SUMO id (in first-appearance order); see the module docstring."""
    nums = []
    for s in names:
        m = NUMERIC_SUFFIX.search(s)
        if not m or len(m.group(1)) > 18:
            nums = None
            break
        nums.append(int(m.group(1)))
    if nums is not None and len(set(nums)) == len(nums):
        return np.array(nums, dtype=np.int64)
    return np.arange(len(names), dtype=np.int64)


def _frame_dt(tid: np.ndarray, t: np.ndarray) -> float:
    """Median positive time step within tracks (s); 0.1 if none."""
    if t.size < 2:
        return 0.1
    same = tid[1:] == tid[:-1]
    d = np.diff(t)[same]
    d = d[d > 0]
    return float(np.median(d)) if d.size else 0.1


FLOAT_ATTRS = ("x", "y", "angle", "speed", "acceleration", "length", "width")
CHUNK_ROWS = 200_000


class _Columns:
    """Per-row attribute strings of the current chunk, converted to numbers every CHUNK_ROWS rows;
    ``skip_bad``: a row with a non-number is left out and listed in ``malformed`` (line, reason,
    detail) instead of raising."""

    def __init__(self, path: Path, skip_bad: bool = False):
        self.path = path
        self.skip_bad = skip_bad
        self.malformed: list[tuple[int, str, str]] = []
        self.raw = {k: [] for k in (*FLOAT_ATTRS, "time", "id", "type", "lane", "line")}
        self.parts = {k: [] for k in (*FLOAT_ATTRS, "time", "vid", "type", "lane", "line")}
        self.vid_index: dict[str, int] = {}
        self.type_index: dict[str, int] = {}
        self.lane_cache: dict[str, int] = {}

    def __len__(self) -> int:
        return len(self.raw["line"])

    def flush(self) -> None:
        raw = self.raw
        if not raw["line"]:
            return
        line = np.array(raw["line"], dtype=np.int64)
        failed: list[str] = []
        floats = {k: self._floats(raw[k], line, k, failed) for k in FLOAT_ATTRS}
        floats["time"] = np.array(raw["time"], dtype=np.float64)
        if failed:
            self._drop_non_numbers(floats, line, failed)
            line = np.array(raw["line"], dtype=np.int64)
        for k, v in floats.items():
            self.parts[k].append(v)
        vi, ti, lc = self.vid_index, self.type_index, self.lane_cache
        self.parts["vid"].append(np.array([vi.setdefault(v, len(vi)) for v in raw["id"]], dtype=np.int64))
        self.parts["type"].append(np.array([ti.setdefault(v, len(ti)) for v in raw["type"]], dtype=np.int64))
        self.parts["lane"].append(np.array([lc[v] if v in lc else lc.setdefault(v, _lane_index(v))
                                            for v in raw["lane"]], dtype=np.int64))
        self.parts["line"].append(line)
        for v in raw.values():
            v.clear()

    def _drop_non_numbers(self, floats: dict[str, np.ndarray], line: np.ndarray, failed: list[str]) -> None:
        """Leave out the rows of the chunk whose attribute of ``failed`` did not convert (NaN in
        ``floats`` where the text is no NaN), listing each in ``malformed``; ``floats`` and
        ``raw`` are cut to the good rows in place."""
        bad: dict[int, str] = {}
        for k in failed:
            for i in np.nonzero(np.isnan(floats[k]))[0].tolist():
                c = self.raw[k][i]
                if i not in bad and not _is_nan_text(c):
                    bad[i] = f"{k}: expected a number, got {c!r}"
        if not bad:
            return
        for i in sorted(bad):
            self.malformed.append((int(line[i]), NOT_A_NUMBER, bad[i]))
        ok = np.ones(line.shape[0], dtype=bool)
        ok[list(bad)] = False
        for k in floats:
            floats[k] = floats[k][ok]
        keep = np.nonzero(ok)[0].tolist()
        for k, v in self.raw.items():
            if k not in floats:
                v[:] = [v[i] for i in keep]

    def _floats(self, cells: list, line: np.ndarray, name: str, failed: list[str]) -> np.ndarray:
        """float64 of ``cells``; a non-number raises (``skip_bad``: becomes NaN, ``name`` is
        added to ``failed`` for ``_drop_non_numbers``)."""
        try:
            return np.array(cells, dtype=np.float64)
        except (ValueError, TypeError):
            pass
        if self.skip_bad:
            failed.append(name)
            return np.array([_float_or_nan(c) for c in cells], dtype=np.float64)
        for i, c in enumerate(cells):  # find the first bad one, for the message
            try:
                float(c)
            except (ValueError, TypeError):
                reason = f"expected a number, got {c!r}"
                raise DataFormatError(self.path, reason, line=int(line[i]), column=name) from None
        return np.array([float(c) for c in cells], dtype=np.float64)

    def result(self) -> dict:
        self.flush()
        out = {}
        for k, parts in self.parts.items():
            dtype = np.float64 if k in FLOAT_ATTRS or k == "time" else np.int64
            out[k] = np.concatenate(parts) if parts else np.zeros(0, dtype)
        out["vid_names"] = list(self.vid_index)
        out["type_names"] = list(self.type_index)
        out["malformed"] = sorted(self.malformed)
        return out


def _float_or_nan(text: str) -> float:
    try:
        return float(text)
    except (ValueError, TypeError):
        return float("nan")


def _is_nan_text(text: str) -> bool:
    """True if ``text`` converts to NaN (a NaN value, not a non-number)."""
    try:
        return np.isnan(float(text))
    except (ValueError, TypeError):
        return False


def _lane_index(lane: str) -> int:
    """'edge_2' -> 2, ':junction_0_1' -> 1, '' or no number -> -1."""
    idx = lane.rpartition("_")[2]
    return int(idx) if idx.isdigit() else -1


def _parse(path: Path, report: SourceLoadReport, progress: bool | None, bad_lines: str = "error") -> dict:
    """Stream the FCD file into flat arrays plus the id / type name tables (first-appearance order)
    and the malformed records (``bad_lines`` "skip" / "strict": (line, reason, detail))."""
    skip_bad = bad_lines != "error"
    cols = _Columns(path, skip_bad)
    raw = cols.raw
    ap = {k: v.append for k, v in raw.items()}
    ap_x, ap_y, ap_angle, ap_speed = ap["x"], ap["y"], ap["angle"], ap["speed"]
    ap_acc, ap_len, ap_wid, ap_time = ap["acceleration"], ap["length"], ap["width"], ap["time"]
    ap_id, ap_type, ap_lane, ap_line = ap["id"], ap["type"], ap["lane"], ap["line"]
    state = {"time": 0.0, "root": None, "in_timestep": False, "bad_time": None}
    p = expat.ParserCreate()

    def fail(reason, column=None):
        raise DataFormatError(path, reason, line=p.CurrentLineNumber, column=column)

    def reject(reason, message, column=None):
        """A malformed record: fatal (``bad_lines="error"``), else listed and skipped."""
        if not skip_bad:
            fail(message, column)
        cols.malformed.append((p.CurrentLineNumber, reason, message))

    def start(tag, a):
        if tag == "vehicle":
            if not state["in_timestep"]:
                return reject(OUTSIDE_TIMESTEP, "<vehicle> outside a <timestep>")
            if state["bad_time"] is not None:
                return reject(TIMESTEP_TIME, state["bad_time"], "time")
            vid = a.get("id")
            if vid is None:
                return reject(lacks_attribute("id"), "<vehicle> lacks attribute 'id'", "id")
            for k in REQUIRED[1:]:
                if k not in a:
                    return reject(lacks_attribute(k), f"<vehicle> lacks attribute {k!r}", k)
            ap_time(state["time"])
            ap_x(a["x"])
            ap_y(a["y"])
            ap_angle(a["angle"])
            ap_speed(a["speed"])
            ap_acc(a.get("acceleration", "nan"))
            ap_len(a.get("length", "nan"))
            ap_wid(a.get("width", "nan"))
            ap_id(vid)
            ap_type(a.get("type", ""))
            ap_lane(a.get("lane", ""))
            ap_line(p.CurrentLineNumber)
            if len(raw["line"]) >= CHUNK_ROWS:
                cols.flush()
        elif tag == "timestep":
            tv = a.get("time")
            state["in_timestep"], state["bad_time"] = True, None
            if tv is None:
                if not skip_bad:
                    fail("<timestep> lacks attribute 'time'", "time")
                state["bad_time"] = f"its <timestep> (line {p.CurrentLineNumber}) lacks attribute 'time'"
                return None
            try:
                state["time"] = float(tv)
            except ValueError:
                if not skip_bad:
                    fail(f"expected a number, got {tv!r}", "time")
                state["bad_time"] = f"its <timestep> (line {p.CurrentLineNumber}) has time {tv!r}, not a number"
        elif state["root"] is None:
            state["root"] = tag
            if tag != "fcd-export":
                fail(f"root element is <{tag}>, expected <fcd-export> (SUMO FCD output)")
        elif tag in ("person", "container"):
            report.skip(f"<{tag}> element (not a vehicle)", 1, p.CurrentLineNumber)

    def end(tag):
        if tag == "timestep":
            state["in_timestep"] = False

    p.StartElementHandler = start
    p.EndElementHandler = end
    gz = path.name.endswith(".gz")
    try:
        size = path.stat().st_size
        f = gzip.open(path, "rb") if gz else open(path, "rb")
    except OSError as exc:
        raise DataFormatError(path, f"cannot open ({exc.strerror or exc})") from exc
    show = (size >= PROGRESS_MIN_BYTES) if progress is None else progress
    try:
        with f, tqdm(total=size, unit="B", unit_scale=True, desc=f"read {path.name}", disable=not show,
                     leave=False) as bar:
            under = f.fileobj if gz else f
            last = 0
            stopped = False
            while not stopped:
                block = f.read1(1 << 20)     # read1: what a broken gzip stream gave before the break is parsed
                if not block:
                    break
                p.Parse(block, False)
                pos = under.tell()
                bar.update(max(0, pos - last))
                last = pos
                stopped = bad_lines == "strict" and bool(cols.malformed)    # it raises: no need to read on
            if not stopped:
                p.Parse(b"", True)
    except expat.ExpatError as exc:
        reason = expat.ErrorString(exc.code)
        cut = {expat.errors.codes[expat.errors.XML_ERROR_NO_ELEMENTS],
               expat.errors.codes[expat.errors.XML_ERROR_UNCLOSED_TOKEN]}
        hint = " (file truncated?)" if exc.code in cut else ""
        message = f"malformed XML: {reason}{hint} (column {exc.offset + 1})"
        if not skip_bad or state["root"] is None:
            raise DataFormatError(path, message, line=exc.lineno) from exc
        cols.malformed.append((exc.lineno, XML_BREAK, message))
    except (EOFError, gzip.BadGzipFile, zlib.error) as exc:
        if not skip_bad or state["root"] is None:
            raise DataFormatError(path, f"broken gzip stream ({exc})") from exc
        cols.malformed.append((p.CurrentLineNumber, GZIP_BREAK, f"broken gzip stream ({exc})"))
    if state["root"] is None:
        raise DataFormatError(path, "empty file, expected <fcd-export>", line=1)
    return cols.result()
