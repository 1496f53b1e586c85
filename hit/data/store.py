"""On-disk form of ``Tracks``: one ``.npz`` with the schema columns and the source names.

Written by ``hit.data.npz`` with fixed member order and dates, so the same Tracks
give byte-identical files (the SUMO determinism test relies on it).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from hit.data.npz import read_npz, write_npz
from hit.schema import COLUMNS, Tracks

FORMAT_VERSION = 1


def save_tracks(path, tracks: Tracks) -> Path:
    """Write ``tracks`` to ``path`` (.npz). Deterministic bytes for equal input."""
    members = dict(tracks.columns())
    members["sources"] = np.array(tracks.sources, dtype=np.str_)
    return write_npz(path, members, kind="tracks", version=FORMAT_VERSION)


def load_tracks(path) -> Tracks:
    """Read a ``.npz`` written by ``save_tracks``."""
    z = read_npz(path, kind="tracks", version=FORMAT_VERSION, required=list(COLUMNS) + ["sources"])
    return Tracks(**{c: z[c] for c in COLUMNS}, sources=tuple(str(s) for s in z["sources"]))
