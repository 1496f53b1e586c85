"""NGSIM trajectories: the native 25-column data.gov layout (feet) and the metric US-101 extract.

Frame: NGSIM's local frame as is: ``x`` = Local_X (lateral, from the left edge of the
section, increasing to the driver's right on the freeways), ``y`` = Local_Y (along the
section, in the direction of travel on US-101/I-80). Peachtree is an arterial with
traffic in both directions in one frame: there ``y`` points north, so southbound
vehicles (Direction 4) travel towards -y; we do not mirror them.

Velocity and acceleration. NGSIM gives only the scalar speed ``v_Vel`` and the scalar
acceleration ``v_Acc`` along the path. We form the vectors as in
``hit.data.loaders._kinematics``: direction of travel from the position chord over
+-3 samples (0.6 s at 10 Hz, a light smoothing of NGSIM's lateral position jitter,
never across a time gap), velocity = v_Vel * direction, acceleration = v_Acc *
direction + the normal (lane-change / cornering) part of the velocity vector
differentiated over +-2 samples. On the US-101 extract that normal part has median
0.13 m/s^2 and 90th percentile 0.92 m/s^2 (NGSIM's jitter; a +-2 sample chord with a
+-1 sample difference gives 1.24). Below 0.5 m/s the direction is held from the previous moving row (else the
next); a track that never moves measurably gets +y, flagged in the report. Reason:
the loader keeps the source's values where present: v_Vel and v_Acc are the data
set's own speed and acceleration (what NGSIM-based work uses), but carry no direction;
only the part the source lacks is differentiated. Heading = atan2(vy, vx), held through stand-still.

Position reference. NGSIM Local_X/Local_Y are the *front centre* of the vehicle. The
native loader moves them to the centre (``position="centre"``, default: centre = front
- v_length/2 * direction) as the schema asks; ``position="front"`` keeps the raw
values. The US-101 extract has no length, so its positions stay the front centre
(noted in the report).

Clock. ``t = Global_Time / 1000`` s (epoch ms). Some exports (the Peachtree sample)
carry a scaled clock: ``Global_Time = start_s + 100 * Frame_ID`` where ``start_s`` is
the recording start in epoch *seconds* (1000x too small, but still 100 units per
0.1 s frame). Two recordings then overlap in Global_Time and the same Vehicle_ID
appears twice at one Global_Time. With ``clock="auto"`` (default) a file whose
Global_Time values are all below 1e11 (before 1973 as epoch ms) is read as the scaled
form and converted back: ``t = start_s + 0.1 * Frame_ID`` with ``start_s =
Global_Time - 100 * Frame_ID``; the report notes it.

Reused ids. NGSIM reuses Vehicle_IDs ("repeats are not associated"). After sorting by
(Vehicle_ID, t), a vehicle id is split into separate tracks where the time step
exceeds ``split_gap_s`` (default 5 s) or Total_Frames changes (it is constant per
vehicle); the k-th reuse gets ``track_id = Vehicle_ID + k * stride`` (stride =
1,000,000 unless ids are larger), counted in ``report.split_tracks`` and noted.

Skipped rows (counted by reason in the report, with the first line): missing/NaN
value in a required column, a negative Vehicle_ID or Frame_ID, duplicate (Vehicle_ID, time)
(the first row in file order is kept), and with ``strict_order=True`` rows whose time goes
back within a vehicle in file order (default False: NGSIM samples are often not in time
order; rows are sorted). Fatal format errors: see ``hit.data.loaders._csv``.

Malformed lines (``bad_lines``, ``hit.data.loaders._common``): "error" (default) as above;
"skip" -- a line with the wrong number of fields, a cell that is not a number (an integer),
not UTF-8 or with a NUL byte, a missing / NaN / inf value in a required column or a negative
id is skipped, counted by reason and listed with its line in ``report.malformed``, and every
other line is loaded (a clean file is parsed by the same vectorised path; only a chunk with a
bad line is re-read line by line); "strict" -- the first such line raises ``DataFormatError``
with file, line and reason (reading stops after the chunk of the first structural problem).
"""
from __future__ import annotations

import numpy as np

from hit.errors import ConfigError, DataFormatError
from hit.schema import ObjectClass, Tracks

from . import _kinematics as kin
from ._common import (
    SourceLoadReport,
    check_bad_lines,
    clean_order,
    drop_negative,
    drop_nonfinite,
    flag_unterminated,
    make_tracks,
    raise_first_malformed,
    segment_starts,
    source_name,
    split_tracks,
)
from ._csv import read_csv

FT = 0.3048  # metres per foot, exact
FRAME_DT = 0.1  # s, NGSIM 10 Hz
CHORD_K = 3  # direction from the position chord over +-3 samples (0.6 s)
NORMAL_SPAN = 2  # normal acceleration from the velocity difference over +-2 samples (0.4 s)
MOVING_SPEED = 0.5  # m/s; below it the path direction is held from the previous row
SCALED_CLOCK_LIMIT = 1e11  # Global_Time below this is not epoch milliseconds

# columns whose presence identifies each layout (used by the registry)
NATIVE_SIGNATURE = ("Vehicle_ID", "Frame_ID", "Global_Time", "Local_X", "Local_Y", "v_length", "v_Width",
                    "v_Class", "v_Vel", "v_Acc", "Lane_ID")
EXTRACT_SIGNATURE = ("Vehicle_ID", "Global_Time", "local_x(m)", "local_y(m)", "v_Vel(m)", "v_Acc(m)")

V_CLASS = {1: ObjectClass.MOTORCYCLE, 2: ObjectClass.CAR, 3: ObjectClass.TRUCK}


def load_ngsim_native(path, *, name: str | None = None, position: str = "centre", clock: str = "auto",
                      split_gap_s: float = 5.0, strict_order: bool = False,
                      progress: bool | None = None, bad_lines: str = "error") -> tuple[Tracks, SourceLoadReport]:
    """Load a native NGSIM CSV (25 columns, feet, ft/s, ft/s^2, Global_Time in ms).

    Returns (Tracks sorted by (track_id, t), report). Units converted exactly:
    feet * 0.3048 -> m (positions, v_length -> length, v_Width -> width), ft/s -> m/s,
    ft/s^2 -> m/s^2. lane = Lane_ID; cls from v_Class (1 motorcycle, 2 car, 3 truck,
    other -> UNKNOWN, flagged). ``position``: "centre" (default) or "front" (raw
    Local_X/Y); ``clock``: "auto", "epoch_ms" or "scaled"; ``bad_lines``: "error", "skip" or
    "strict" (see module docstring).
    """
    if position not in ("centre", "front"):
        raise ConfigError(f"position must be 'centre' or 'front', got {position!r}")
    check_bad_lines(bad_lines)
    report = SourceLoadReport(path=str(path))
    table = read_csv(
        path,
        numeric=("Local_X", "Local_Y", "v_length", "v_Width", "v_Vel", "v_Acc"),
        integer=("Vehicle_ID", "Frame_ID", "Total_Frames", "Global_Time", "v_Class", "Lane_ID"),
        optional=("Total_Frames",),
        progress=progress, **_csv_mode(bad_lines),
    )
    c = table.cols
    raw = {
        "vid": c["Vehicle_ID"], "frame": c["Frame_ID"], "gt": c["Global_Time"],
        "x": c["Local_X"] * FT, "y": c["Local_Y"] * FT, "speed": c["v_Vel"] * FT, "accel": c["v_Acc"] * FT,
        "length": c["v_length"] * FT, "width": c["v_Width"] * FT,
        "vclass": c["v_Class"], "lane": c["Lane_ID"],
    }
    if "Total_Frames" in c:
        raw["total_frames"] = c["Total_Frames"]
    required = ["vid", "frame", "gt", "x", "y", "speed", "accel"]
    names = {"vid": "Vehicle_ID", "frame": "Frame_ID", "gt": "Global_Time", "x": "Local_X", "y": "Local_Y",
             "speed": "v_Vel", "accel": "v_Acc"}
    return _finish(raw, required, names, table, report, name or source_name(path), clock=clock,
                   split_gap_s=split_gap_s, strict_order=strict_order, to_centre=(position == "centre"),
                   bad_lines=bad_lines)


def load_ngsim_us101_extract(path, *, name: str | None = None, clock: str = "auto", split_gap_s: float = 5.0,
                             strict_order: bool = False, progress: bool | None = None,
                             bad_lines: str = "error") -> tuple[Tracks, SourceLoadReport]:
    """Load the metric NGSIM US-101 extract (``us101-0750-extract.csv``: metres, m/s, m/s^2).

    Time is keyed on Global_Time (epoch ms) because Frame_ID restarts per 15-minute
    file. No lane (-1), no size (NaN), no class (UNKNOWN); positions are the front
    centre (no length to move them). ``bad_lines``: "error", "skip" or "strict" (module
    docstring). Returns (Tracks sorted, report).
    """
    check_bad_lines(bad_lines)
    report = SourceLoadReport(path=str(path))
    table = read_csv(
        path,
        numeric=("local_x(m)", "local_y(m)", "v_Vel(m)", "v_Acc(m)"),
        integer=("Vehicle_ID", "Frame_ID", "Total_Frames", "Global_Time"),
        optional=("Frame_ID", "Total_Frames"),
        progress=progress, **_csv_mode(bad_lines),
    )
    c = table.cols
    n = len(table)
    raw = {
        "vid": c["Vehicle_ID"], "gt": c["Global_Time"], "x": c["local_x(m)"], "y": c["local_y(m)"],
        "speed": c["v_Vel(m)"], "accel": c["v_Acc(m)"],
        "frame": c.get("Frame_ID", np.full(n, np.nan)),
    }
    if "Total_Frames" in c:
        raw["total_frames"] = c["Total_Frames"]
    required = ["vid", "gt", "x", "y", "speed", "accel"]
    names = {"vid": "Vehicle_ID", "gt": "Global_Time", "x": "local_x(m)", "y": "local_y(m)",
             "speed": "v_Vel(m)", "accel": "v_Acc(m)"}
    names["frame"] = "Frame_ID"
    tracks, report = _finish(raw, required, names, table, report, name or source_name(path), clock=clock,
                             split_gap_s=split_gap_s, strict_order=strict_order, to_centre=False,
                             bad_lines=bad_lines)
    if len(tracks):
        report.notes.append("positions are the vehicle's front centre (the extract has no vehicle length)")
    return tracks, report


def _csv_mode(bad_lines: str) -> dict:
    """``read_csv`` options for a loader's ``bad_lines`` mode."""
    return {"bad_lines": "error" if bad_lines == "error" else "skip", "stop_after_bad": bad_lines == "strict"}


def _finish(raw, required, names, table, report, source, *, clock, split_gap_s, strict_order, to_centre,
            bad_lines="error"):
    if clock not in ("auto", "epoch_ms", "scaled"):
        raise ConfigError(f"clock must be 'auto', 'epoch_ms' or 'scaled', got {clock!r}")
    report.rows_read = len(table) + table.blank_lines + len(table.malformed)
    if table.blank_lines:
        report.skip("blank line", table.blank_lines, table.first_blank_line)
    for ln, reason, detail in table.malformed:
        report.skip_malformed(ln, reason, detail)
    flag_unterminated(table, report)
    line = table.line
    listing = bad_lines != "error"
    keep = drop_nonfinite(raw, required, line, report, labels=names, listing=listing)
    keep &= drop_negative({k: np.where(keep, raw[k], np.nan) for k in ("vid", "frame")}, ["vid", "frame"], line,
                          report, labels=names, listing=listing)
    raise_first_malformed(table.path, report, bad_lines)
    sel = np.nonzero(keep)[0]
    r = {k: v[sel] for k, v in raw.items()}
    line = line[sel]

    gt = r["gt"]
    scaled = clock == "scaled" or (clock == "auto" and gt.size > 0 and float(np.max(np.abs(gt))) < SCALED_CLOCK_LIMIT)
    if scaled:
        frame = r["frame"]
        if not np.all(np.isfinite(frame)):
            raise DataFormatError(table.path, "scaled Global_Time clock needs Frame_ID in every row")
        start_s = gt - 100.0 * frame
        t = (start_s * 1000.0 + 100.0 * frame) / 1000.0
        starts = np.unique(start_s)
        report.notes.append(
            "Global_Time is the scaled form start_s + 100*Frame_ID (below 1e11); t = start_s + 0.1*Frame_ID s, "
            f"{starts.size} recording start(s): {', '.join(f'{s:.0f}' for s in starts[:5])}"
        )
    else:
        t = gt / 1000.0

    vid = r["vid"].astype(np.int64)
    order = clean_order(vid, t, line, report, strict_order=strict_order, what="Vehicle_ID")
    r = {k: v[order] for k, v in r.items()}
    t, vid, line = t[order], vid[order], line[order]
    track_id = split_tracks(vid, t, split_gap_s, report, breaks=r.get("total_frames"), what="Vehicle_ID")

    seg = segment_starts(track_id, t, FRAME_DT)
    track_start = segment_starts(track_id, t, np.inf)
    ux, uy, assumed = kin.chord_direction(r["x"], r["y"], seg, track_start, k=CHORD_K,
                                          moving=r["speed"] >= MOVING_SPEED)
    if assumed.any():
        report.flag("direction of travel unknown (the track never moves measurably): +y assumed",
                    int(assumed.sum()), int(line[assumed].min()))
    x, y = r["x"], r["y"]
    if to_centre:
        half = 0.5 * np.where(np.isfinite(r["length"]), r["length"], 0.0)
        no_len = ~np.isfinite(r["length"])
        if no_len.any():
            report.flag("position is the front centre: no v_length", int(no_len.sum()), int(line[no_len].min()))
        x = x - half * ux
        y = y - half * uy
    vx, vy, ax, ay = kin.velocity_acceleration(r["speed"], r["accel"], ux, uy, t, seg, span=NORMAL_SPAN)

    n = t.shape[0]
    cls = np.full(n, int(ObjectClass.UNKNOWN), dtype=np.int16)
    if "vclass" in r:
        vc = r["vclass"]
        for code, oc in V_CLASS.items():
            cls[vc == code] = int(oc)
        other = ~np.isin(vc, list(V_CLASS))
        if other.any():
            report.flag("v_Class not 1/2/3: class UNKNOWN", int(other.sum()), int(line[other].min()))
    lane = np.full(n, -1, dtype=np.int16)
    if "lane" in r:
        ln = r["lane"]
        ok = np.isfinite(ln)
        lane[ok] = ln[ok].astype(np.int16)
    cols = dict(track_id=track_id, t=t, x=x, y=y, vx=vx, vy=vy, ax=ax, ay=ay, heading=np.arctan2(uy, ux),
                cls=cls, lane=lane)
    if "length" in r:
        cols["length"] = r["length"]
        cols["width"] = r["width"]
    tracks = make_tracks(source, **cols)
    report.rows_kept = len(tracks)
    return tracks, report
