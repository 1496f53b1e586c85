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
from array import array
from pathlib import Path
from xml.parsers import expat

import numpy as np
from tqdm import tqdm

from hit.errors import ConfigError, DataFormatError
from hit.schema import ObjectClass, Tracks

from . import _kinematics as kin
from ._common import SourceLoadReport, clean_order, drop_nonfinite, make_tracks, segment_starts, source_name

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
    report.rows_read = n
    line = np.frombuffer(rows["line"], dtype=np.int64).copy() if n else np.zeros(0, np.int64)
    col = {k: (np.frombuffer(rows[k], dtype=np.float64).copy() if n else np.zeros(0))
           for k in ("time", "x", "y", "angle", "speed", "acceleration", "length", "width")}
    vidx = np.frombuffer(rows["vid"], dtype=np.int64).copy() if n else np.zeros(0, np.int64)
    tidx = np.frombuffer(rows["type"], dtype=np.int64).copy() if n else np.zeros(0, np.int64)
    lane = np.frombuffer(rows["lane"], dtype=np.int64).copy() if n else np.zeros(0, np.int64)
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


def _parse(path: Path, report: SourceLoadReport, progress: bool | None) -> dict:
    """Stream the FCD file into flat arrays (array.array) plus id/type name tables."""
    out = {"time": array("d"), "x": array("d"), "y": array("d"), "angle": array("d"), "speed": array("d"),
           "acceleration": array("d"), "length": array("d"), "width": array("d"),
           "vid": array("q"), "type": array("q"), "lane": array("q"), "line": array("q")}
    vid_index: dict[str, int] = {}
    type_index: dict[str, int] = {}
    lane_cache: dict[str, int] = {}
    state = {"time": np.nan, "root": None, "depth": 0, "in_timestep": False}
    nan = float("nan")
    p = expat.ParserCreate()
    p.buffer_text = True

    def fail(reason, column=None):
        raise DataFormatError(path, reason, line=p.CurrentLineNumber, column=column)

    def num(attrs, key, required):
        v = attrs.get(key)
        if v is None:
            if required:
                fail(f"<vehicle> lacks attribute {key!r}", key)
            return nan
        try:
            return float(v)
        except ValueError:
            fail(f"expected a number, got {v!r}", key)

    def start(tag, attrs):
        state["depth"] += 1
        if state["root"] is None:
            state["root"] = tag
            if tag != "fcd-export":
                fail(f"root element is <{tag}>, expected <fcd-export> (SUMO FCD output)")
            return
        if tag == "timestep":
            tv = attrs.get("time")
            if tv is None:
                fail("<timestep> lacks attribute 'time'", "time")
            try:
                state["time"] = float(tv)
            except ValueError:
                fail(f"expected a number, got {tv!r}", "time")
            state["in_timestep"] = True
        elif tag == "vehicle":
            if not state["in_timestep"]:
                fail("<vehicle> outside a <timestep>")
            vid = attrs.get("id")
            if vid is None:
                fail("<vehicle> lacks attribute 'id'", "id")
            out["time"].append(state["time"])
            out["x"].append(num(attrs, "x", True))
            out["y"].append(num(attrs, "y", True))
            out["angle"].append(num(attrs, "angle", True))
            out["speed"].append(num(attrs, "speed", True))
            out["acceleration"].append(num(attrs, "acceleration", False))
            out["length"].append(num(attrs, "length", False))
            out["width"].append(num(attrs, "width", False))
            i = vid_index.get(vid)
            if i is None:
                i = vid_index[vid] = len(vid_index)
            out["vid"].append(i)
            tn = attrs.get("type", "")
            j = type_index.get(tn)
            if j is None:
                j = type_index[tn] = len(type_index)
            out["type"].append(j)
            ln = attrs.get("lane")
            if ln is None:
                out["lane"].append(-1)
            else:
                k = lane_cache.get(ln)
                if k is None:
                    idx = ln.rpartition("_")[2]
                    k = lane_cache[ln] = int(idx) if idx.isdigit() else -1
                out["lane"].append(k)
            out["line"].append(p.CurrentLineNumber)
        elif tag in ("person", "container"):
            report.skip(f"<{tag}> element (not a vehicle)", 1, p.CurrentLineNumber)

    def end(tag):
        state["depth"] -= 1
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
            raw = f.fileobj if gz else f
            last = 0
            while True:
                block = f.read(1 << 20)
                if not block:
                    break
                p.Parse(block, False)
                pos = raw.tell() if raw is not None else 0
                bar.update(max(0, pos - last))
                last = pos
            p.Parse(b"", True)
    except expat.ExpatError as exc:
        reason = expat.ErrorString(exc.code)
        hint = " (file truncated?)" if exc.code in (expat.errors.codes[expat.errors.XML_ERROR_NO_ELEMENTS],
                                                   expat.errors.codes[expat.errors.XML_ERROR_UNCLOSED_TOKEN]) else ""
        raise DataFormatError(path, f"malformed XML: {reason}{hint} (column {exc.offset + 1})",
                              line=exc.lineno) from exc
    except (EOFError, gzip.BadGzipFile, zlib.error) as exc:
        raise DataFormatError(path, f"broken gzip stream ({exc})") from exc
    if state["root"] is None:
        raise DataFormatError(path, "empty file, expected <fcd-export>", line=1)
    out["vid_names"] = list(vid_index)
    out["type_names"] = list(type_index)
    return out
