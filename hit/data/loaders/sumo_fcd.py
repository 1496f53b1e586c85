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
    clean_order,
    drop_nonfinite,
    make_tracks,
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


def load_sumo_fcd(path, road_axis: str = "x", lengths: dict[str, float] | None = None, *,
                  widths: dict[str, float] | None = None, classes: dict[str, int] | None = None,
                  name: str | None = None, progress: bool | None = None) -> tuple[Tracks, SourceLoadReport]:
    """Load a SUMO FCD file (``.xml`` or ``.xml.gz``; metres, m/s, m/s^2, s).

    ``lengths`` / ``widths``: vType id -> metres, used where the FCD has no
    ``length`` / ``width`` attribute. Returns (Tracks sorted by (track_id, t), report
    with ``track_ids`` = SUMO id -> track id).
    """
    if road_axis not in ROAD_AXES:
        raise ConfigError(f"road_axis must be one of {sorted(ROAD_AXES)}, got {road_axis!r}")
    path = Path(path)
    report = SourceLoadReport(path=str(path))
    rows = _parse(path, report, progress)
    lengths = lengths or {}
    widths = widths or {}
    classes = classes or {}

    n = len(rows["time"])
    report.rows_read = n + sum(v for k, v in report.skipped.items() if k.endswith("(not a vehicle)"))
    line = rows["line"]
    col = {k: rows[k] for k in ("time", *FLOAT_ATTRS)}
    vidx, tidx, lane = rows["vid"], rows["type"], rows["lane"]
    type_names = rows["type_names"]

    # lengths / widths by type where the FCD has none
    for key, table in (("length", lengths), ("width", widths)):
        by_type = np.array([float(table.get(tn, np.nan)) for tn in type_names] or [np.nan])
        missing = ~np.isfinite(col[key])
        col[key][missing] = by_type[tidx[missing]] if n else col[key][missing]

    keep = drop_nonfinite(col, ["time", "x", "y", "angle", "speed"], line, report)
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
    """Per-row attribute strings of the current chunk, converted to numbers every CHUNK_ROWS rows."""

    def __init__(self, path: Path):
        self.path = path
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
        for k in FLOAT_ATTRS:
            self.parts[k].append(self._floats(raw[k], line, k))
        self.parts["time"].append(np.array(raw["time"], dtype=np.float64))
        vi, ti, lc = self.vid_index, self.type_index, self.lane_cache
        self.parts["vid"].append(np.array([vi.setdefault(v, len(vi)) for v in raw["id"]], dtype=np.int64))
        self.parts["type"].append(np.array([ti.setdefault(v, len(ti)) for v in raw["type"]], dtype=np.int64))
        self.parts["lane"].append(np.array([lc[v] if v in lc else lc.setdefault(v, _lane_index(v))
                                            for v in raw["lane"]], dtype=np.int64))
        self.parts["line"].append(line)
        for v in raw.values():
            v.clear()

    def _floats(self, cells: list, line: np.ndarray, name: str) -> np.ndarray:
        try:
            return np.array(cells, dtype=np.float64)
        except (ValueError, TypeError):
            pass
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
        return out


def _lane_index(lane: str) -> int:
    """'edge_2' -> 2, ':junction_0_1' -> 1, '' or no number -> -1."""
    idx = lane.rpartition("_")[2]
    return int(idx) if idx.isdigit() else -1


def _parse(path: Path, report: SourceLoadReport, progress: bool | None) -> dict:
    """Stream the FCD file into flat arrays plus the id / type name tables (first-appearance order)."""
    cols = _Columns(path)
    raw = cols.raw
    ap = {k: v.append for k, v in raw.items()}
    ap_x, ap_y, ap_angle, ap_speed = ap["x"], ap["y"], ap["angle"], ap["speed"]
    ap_acc, ap_len, ap_wid, ap_time = ap["acceleration"], ap["length"], ap["width"], ap["time"]
    ap_id, ap_type, ap_lane, ap_line = ap["id"], ap["type"], ap["lane"], ap["line"]
    state = {"time": 0.0, "root": None, "in_timestep": False}
    p = expat.ParserCreate()

    def fail(reason, column=None):
        raise DataFormatError(path, reason, line=p.CurrentLineNumber, column=column)

    def start(tag, a):
        if tag == "vehicle":
            if not state["in_timestep"]:
                fail("<vehicle> outside a <timestep>")
            vid = a.get("id")
            if vid is None:
                fail("<vehicle> lacks attribute 'id'", "id")
            for k in REQUIRED[1:]:
                if k not in a:
                    fail(f"<vehicle> lacks attribute {k!r}", k)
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
            if tv is None:
                fail("<timestep> lacks attribute 'time'", "time")
            try:
                state["time"] = float(tv)
            except ValueError:
                fail(f"expected a number, got {tv!r}", "time")
            state["in_timestep"] = True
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
            while True:
                block = f.read(1 << 20)
                if not block:
                    break
                p.Parse(block, False)
                pos = under.tell()
                bar.update(max(0, pos - last))
                last = pos
            p.Parse(b"", True)
    except expat.ExpatError as exc:
        reason = expat.ErrorString(exc.code)
        cut = {expat.errors.codes[expat.errors.XML_ERROR_NO_ELEMENTS],
               expat.errors.codes[expat.errors.XML_ERROR_UNCLOSED_TOKEN]}
        hint = " (file truncated?)" if exc.code in cut else ""
        raise DataFormatError(path, f"malformed XML: {reason}{hint} (column {exc.offset + 1})",
                              line=exc.lineno) from exc
    except (EOFError, gzip.BadGzipFile, zlib.error) as exc:
        raise DataFormatError(path, f"broken gzip stream ({exc})") from exc
    if state["root"] is None:
        raise DataFormatError(path, "empty file, expected <fcd-export>", line=1)
    return cols.result()
