"""Where the shipped artifacts live: weights, recordings, the numba cache.

Everything the runtime, the demo and the tests read ships inside the installed packages
(or the checkout): the weights as package data of ``hit`` (``hit/weights``), the real
recordings as the package ``hit_edge_data`` (the repository's ``data/`` folder; provenance
and licences in its ``README.md``). Nothing is read from outside the package or the
checkout, and nothing is ever downloaded.
"""
from __future__ import annotations

import hashlib
import importlib.util
import os
from pathlib import Path

#: the directory holding the top-level packages: the checkout, or site-packages when installed
REPO_ROOT = Path(__file__).resolve().parent.parent

#: the shipped models and their card (package data of ``hit``)
WEIGHTS_DIR = REPO_ROOT / "hit" / "weights"

#: the runtime's default model (``hit-edge run``, the demo, the budget harness): the strided
#: scene-level HiT (S) variant (each agent encoded once per frame, 4 history steps per encoder
#: GRU step, 5 points per decoder GRU step), 25 %-pruned, static int8 (QDQ, Percentile calibration:
#: the method `hit-edge profile` chose on validation), decoding its 3 most
#: probable modes (``hit/weights/MODEL_CARD.md``)
RUNTIME_ONNX = WEIGHTS_DIR / "hit-s-scene-strided-int8.onnx"

#: the shipped fp32 per-target HiT (S) ONNX model (GRU ops): the faithful reference, and the
#: offline demo's comparison row (the reliability runs use ``RUNTIME_ONNX``)
FP32_ONNX = WEIGHTS_DIR / "hit-s.onnx"

#: the shipped Zenoh access-control policy of the router (package data of ``transports``;
#: loaded by ``transports.acl.load_policy``, docs/security.md)
ACL_POLICY = REPO_ROOT / "transports" / "policy" / "hit-edge-acl.json5"

#: environment variable that moves the numba cache (also numba's own ``NUMBA_CACHE_DIR``)
CACHE_ENV = "HIT_EDGE_CACHE_DIR"


def data_dir() -> Path:
    """Directory of the shipped recordings (the package ``hit_edge_data``).

    Installed (editable or not) it is wherever the package was put; in a checkout that was
    never installed, the repository's ``data/`` folder."""
    spec = importlib.util.find_spec("hit_edge_data")
    if spec is not None and spec.submodule_search_locations:
        return Path(next(iter(spec.submodule_search_locations))).resolve()
    return REPO_ROOT / "data"


def us101_extract() -> Path:
    """The metric NGSIM US-101 extract (240 vehicles, 10 Hz), gzip-compressed CSV."""
    return data_dir() / "ngsim-us101" / "us101-0750-extract.csv.gz"


def peachtree_native() -> Path:
    """5,000 rows of native-layout NGSIM Peachtree (feet), gzip-compressed CSV."""
    return data_dir() / "ngsim-peachtree" / "NGSIM_peachtree_native_5000rows.csv.gz"


def ars408_dir() -> Path:
    """The ARS408 radar's CAN log, its DBC and the DBC's licence."""
    return data_dir() / "ars408"


def ars408_log() -> Path:
    """The real ARS408-21 candump log (515 object-list cycles, 37.9 s)."""
    return ars408_dir() / "candump-2026-06-24_154259.log"


def ars408_dbc() -> Path:
    """The ARS408 DBC (sensor id 0), Apache-2.0 (``ars408/LICENSE``)."""
    return ars408_dir() / "ARS408_id0.old.dbc"


def user_cache_dir() -> Path:
    """hit-edge's cache directory: ``$HIT_EDGE_CACHE_DIR``, else ``$XDG_CACHE_HOME/hit-edge``,
    else ``~/.cache/hit-edge``."""
    env = os.environ.get(CACHE_ENV)
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "hit-edge"


def use_user_numba_cache() -> Path:
    """Point numba's kernel cache at ``user_cache_dir()/numba`` unless ``NUMBA_CACHE_DIR`` is
    already set; returns the directory in force.

    Called by the ``hit-edge`` entry point before numba is imported (numba reads the variable
    once, at import), so an installed package never writes compiled kernels into
    site-packages; child processes inherit it. Library users who import the featurizer
    directly get numba's own default (``__pycache__`` beside the sources, or numba's user
    cache when that is not writable)."""
    os.environ.setdefault("NUMBA_CACHE_DIR", str(user_cache_dir() / "numba"))
    return Path(os.environ["NUMBA_CACHE_DIR"])


def file_sha256(path) -> str:
    """Hex sha256 of a file's bytes (read in 1 MiB chunks)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()
