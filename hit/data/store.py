"""On-disk form of ``Tracks``: one ``.npz`` with the schema columns and the source names.

Written uncompressed by default and with fixed member order, so the same Tracks
give byte-identical files (the SUMO determinism test relies on it).
"""
from __future__ import annotations

import io
import zipfile
from pathlib import Path

import numpy as np

from hit.errors import DataFormatError
from hit.schema import COLUMNS, Tracks

FORMAT_VERSION = 1


def save_tracks(path, tracks: Tracks) -> Path:
    """Write ``tracks`` to ``path`` (.npz). Deterministic bytes for equal input."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    members = dict(tracks.columns())
    members["sources"] = np.array(tracks.sources, dtype=np.str_)
    members["format_version"] = np.array(FORMAT_VERSION, dtype=np.int32)
    # np.savez stamps zip entries with the current time; write entries with a fixed date instead.
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name, arr in members.items():
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.asarray(arr), allow_pickle=False)
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            zf.writestr(info, buf.getvalue())
    return path


def load_tracks(path) -> Tracks:
    """Read a ``.npz`` written by ``save_tracks``."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            version = int(z["format_version"]) if "format_version" in z else None
            if version != FORMAT_VERSION:
                raise DataFormatError(path, f"tracks format version {version}, expected {FORMAT_VERSION}")
            missing = [c for c in COLUMNS if c not in z]
            if missing:
                raise DataFormatError(path, f"missing columns {missing}")
            cols = {c: z[c] for c in COLUMNS}
            sources = tuple(str(s) for s in z["sources"])
    except (OSError, ValueError, zipfile.BadZipFile, KeyError) as exc:
        raise DataFormatError(path, f"not a hit-edge tracks file ({exc})") from exc
    return Tracks(**cols, sources=sources)
