"""Where shipped artifacts and the shared real data live.

The shared recordings sit in ``../shared/data`` relative to the repository root
(override with the environment variable ``HIT_EDGE_SHARED_DATA``). Nothing is
ever downloaded.
"""
from __future__ import annotations

import os
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parent.parent


def shared_data_dir() -> Path:
    """Directory of the shared real recordings (NGSIM, ARS408)."""
    env = os.environ.get("HIT_EDGE_SHARED_DATA")
    return Path(env) if env else REPO_ROOT.parent / "shared" / "data"


def us101_extract() -> Path:
    """The metric NGSIM US-101 extract (240 vehicles, 10 Hz)."""
    return shared_data_dir() / "ngsim-us101" / "us101-0750-extract.csv"


def peachtree_native() -> Path:
    """5,000 rows of native-layout NGSIM Peachtree (feet)."""
    return shared_data_dir() / "ngsim-peachtree" / "NGSIM_peachtree_native_5000rows.csv"


def ars408_dir() -> Path:
    """The ARS408 radar CAN log and its DBC."""
    return shared_data_dir() / "ars408"
