"""SUMO FCD -> ``Tracks`` for the scenes, and the scene-specific clean-up after it.

The general conversion is the loader's job (``hit.data.loaders.sumo_fcd.load_sumo_fcd``,
``road_axis="x"``: our y = SUMO x along the road, our x = -SUMO y to the right; SUMO's
front bumper -> centre with the vehicle length; velocity from speed and angle). The
scene passes its per-vehicle lengths, widths and classes keyed by vType id (every
vehicle has its own vType ``t<vehicle id>``) and checks that the loader's track id of
``v000123`` is 123 (``track_id_of``), the id drivers.csv uses.

``finish_scene_tracks`` then applies what only the scene knows: the recorded time
window (after warm-up), the observed stretch of road (vehicle centre inside it),
0.1 s-exact timestamps (``round(t * 10) / 10``), and the section-wide lane index from
the lateral position (``hit.sim.network.lane_from_left``: 0 = leftmost, increasing to
the right) instead of SUMO's per-edge lane index counted from the right.

Bent layouts (``hit.sim.bend``; the layout families may lie on an arc). The loader's frame
is then a rotated copy of SUMO's world; ``to_road_frame`` maps it back onto the straight
road, before the clean-up, so tracks keep our road frame (x lateral to the right of the
left border, y = arc length of the mainline centre line) and ``lane_from_left`` works
unchanged:

* position: the exact inverse ``Bend.to_road`` of the centre point;
* velocity and heading: rotated by minus the road heading ``theta = k y`` at the row's
  road position (``|v|`` = SUMO's speed is kept; on the mainline edges SUMO's speed is
  ``dy/dt`` of a lane-keeping vehicle, see ``hit.sim.bend``);
* acceleration: rotated likewise, minus the frame's turning term ``theta_dot * J v``
  (``theta_dot = k vy``, ``J`` the +90 degree rotation), i.e. the time derivative of the
  road-frame velocity. This removes the centripetal ``k v^2`` of following the curve
  (1.5 m/s^2 at 30 m/s on a 600 m radius), which the loader's differentiated normal
  part contains and which a straight road would not have.

A straight bend (curvature 0) leaves the tracks untouched, bit for bit.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from hit.data.loaders.sumo_fcd import load_sumo_fcd
from hit.errors import SimulationError
from hit.schema import ObjectClass, Tracks
from hit.sim.bend import Bend
from hit.sim.network import lane_from_left


def track_id_of(sumo_id: str) -> int:
    """Our int64 track id of a scene vehicle id ``v<digits>`` (the digits)."""
    if len(sumo_id) < 2 or sumo_id[0] != "v" or not sumo_id[1:].isdigit():
        raise SimulationError(f"unexpected SUMO vehicle id {sumo_id!r} (scene ids are 'v' + digits)")
    return int(sumo_id[1:])


def fcd_to_tracks(path: Path, lengths: dict[str, float], widths: dict[str, float], trucks: set[str],
                  source: str) -> Tracks:
    """Load a scene's FCD (needs the ``type`` attribute) with the shared loader.

    ``lengths`` / ``widths``: vType id -> metres; ``trucks``: vType ids of trucks.
    Returns Tracks sorted by (track_id, t), source name ``source``.
    """
    classes = {t: int(ObjectClass.TRUCK) if t in trucks else int(ObjectClass.CAR) for t in lengths}
    tracks, report = load_sumo_fcd(path, road_axis="x", lengths=lengths, widths=widths, classes=classes,
                                   name=source, progress=False)
    if report.rows_skipped or report.flagged:
        raise SimulationError(f"{path}: SUMO FCD not clean:\n{report.summary()}")
    for sumo_id, tid in report.track_ids.items():
        if track_id_of(sumo_id) != tid:
            raise SimulationError(f"{path}: loader gave track id {tid} to {sumo_id!r}, "
                                  f"drivers.csv expects {track_id_of(sumo_id)}")
    return tracks


def to_road_frame(tracks: Tracks, bend: Bend) -> Tracks:
    """Loader-frame tracks of a bent layout -> straight road frame (see module doc); a new Tracks.

    Columns x, y (m), vx, vy (m/s), ax, ay (m/s^2), heading (rad) change; the rest is copied.
    A straight ``bend`` returns ``tracks`` itself.
    """
    if bend.straight:
        return tracks
    # loader frame (x, y) = (-Y, X) of SUMO's (X, Y); straight SUMO (s, n) -> ours (x, y) = (-n, s)
    s, n = bend.to_road(tracks.y, -tracks.x)
    theta = bend.heading(s)
    c, sn = np.cos(theta), np.sin(theta)
    vx = c * tracks.vx + sn * tracks.vy
    vy = -sn * tracks.vx + c * tracks.vy
    turn = bend.curvature * vy  # rad/s, rate of the road heading seen by the vehicle
    ax = c * tracks.ax + sn * tracks.ay + turn * vy
    ay = -sn * tracks.ax + c * tracks.ay - turn * vx
    heading = np.arctan2(np.sin(tracks.heading - theta), np.cos(tracks.heading - theta))
    cols = tracks.columns()
    cols.update(x=-n, y=s, vx=vx, vy=vy, ax=ax, ay=ay, heading=heading)
    return Tracks(**cols, sources=tracks.sources)


def finish_scene_tracks(tracks: Tracks, t_begin: float, y_range: tuple[float, float]) -> Tracks:
    """Scene clean-up (see module doc): rows with t >= ``t_begin`` (s) and y in ``y_range`` (m)."""
    t10 = np.round(tracks.t * 10.0)
    keep = (t10 >= round(t_begin * 10)) & (tracks.y >= y_range[0]) & (tracks.y <= y_range[1])
    out = tracks.take(keep)
    out.t = t10[keep] / 10.0
    out.lane = lane_from_left(out.x)
    return out.sorted()
