"""Versioned, reproducible ``.npz`` files: the one writer/reader behind tracks and windows files.

Members are written in the given order with a fixed zip date (``np.savez`` stamps the
current time), so equal input gives byte-identical files; each member streams straight
into the archive (no in-memory copy of large arrays). Every file carries
``format_version`` and ``kind``; reading checks both and names what is missing.
"""
from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np

from hit.errors import DataFormatError

_FIXED_DATE = (1980, 1, 1, 0, 0, 0)


def write_npz(path, members: dict[str, np.ndarray], kind: str, version: int, compresslevel: int = 6) -> Path:
    """Write ``members`` (name -> array) plus ``kind`` and ``format_version`` to ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    members = dict(members)
    members["kind"] = np.array(kind, dtype=np.str_)
    members["format_version"] = np.array(version, dtype=np.int32)
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=compresslevel) as zf:
        for name, arr in members.items():
            info = zipfile.ZipInfo(f"{name}.npy", date_time=_FIXED_DATE)
            info.compress_type = zipfile.ZIP_DEFLATED
            info._compresslevel = compresslevel  # ZipFile.open(ZipInfo) reads the level here (public in 3.13)
            with zf.open(info, "w", force_zip64=True) as fh:
                np.lib.format.write_array(fh, np.asarray(arr), allow_pickle=False)
    return path


def read_npz(path, kind: str, version: int, required: list[str]) -> dict[str, np.ndarray]:
    """All members of a file written by ``write_npz`` as arrays; ``DataFormatError`` naming
    the file if it is not a ``kind`` file of this ``version`` or lacks a ``required`` member."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            got_kind = str(z["kind"]) if "kind" in z else None
            got_version = int(z["format_version"]) if "format_version" in z else None
            if got_kind is not None and got_kind != kind:
                raise DataFormatError(path, f"this is a {got_kind} file, expected {kind}")
            if got_version != version:
                raise DataFormatError(path, f"{kind} format version {got_version}, expected {version}")
            missing = [k for k in required if k not in z]
            if missing:
                raise DataFormatError(path, f"missing members {missing}")
            return {k: z[k] for k in z.files}
    except (OSError, ValueError, zipfile.BadZipFile, KeyError, EOFError) as exc:
        raise DataFormatError(path, f"not a hit-edge {kind} file ({exc})") from exc
