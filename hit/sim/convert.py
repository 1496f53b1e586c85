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
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from hit.data.loaders.sumo_fcd import load_sumo_fcd
from hit.errors import SimulationError
from hit.schema import ObjectClass, Tracks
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


def finish_scene_tracks(tracks: Tracks, t_begin: float, y_range: tuple[float, float]) -> Tracks:
    """Scene clean-up (see module doc): rows with t >= ``t_begin`` (s) and y in ``y_range`` (m)."""
    t10 = np.round(tracks.t * 10.0)
    keep = (t10 >= round(t_begin * 10)) & (tracks.y >= y_range[0]) & (tracks.y <= y_range[1])
    out = tracks.take(keep)
    out.t = t10[keep] / 10.0
    out.lane = lane_from_left(out.x)
    return out.sorted()
