"""Frame assembly: which objects are predicted under the fixed budget, and the model's inputs.

- ``nearest_first(xy, reference, limit)``: the budget rule -- at most ``limit`` objects,
  nearest (Euclidean, to ``reference``) first, ties by input order; the rest are shed.
- ``model_inputs_np(windows, features)``: the numpy twin of ``hit.model.model_inputs`` (which
  builds torch tensors and so cannot run in ``edge``). Same arguments, same checks, same
  dtypes and the same ``node_mask = hist_mask[:, -1]``; returns numpy arrays keyed by
  ``hit.model.INPUT_NAMES``. ``tests/test_edge_assemble.py`` checks it equals
  ``model_inputs`` element for element on real US-101 windows: keep the two in step.
- ``target_windows(...)``: a target's window in the model's frame -- the nodes the streaming
  featurizer chose (node 0 = target, then its nearest K neighbours), their resampled history
  from ``edge.buffers``, translated so the target at t0 is the origin (road axes kept, as
  ``hit.data.windows`` does for training).
"""
from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from hit.errors import ConfigError

#: the model's input names, in order (equal to ``hit.model.INPUT_NAMES``; tested)
INPUT_NAMES = ("hist", "hist_mask", "node_mask", "polar", "bie", "bfe", "H")
N_HYPEREDGES = 3


def nearest_first(xy: np.ndarray, reference: tuple[float, float], limit: int) -> tuple[np.ndarray, np.ndarray]:
    """Budget selection. xy (M, 2) metres; returns (kept (<=limit,) int64 indices into xy,
    nearest first; shed (M - kept,) int64 indices, in input order)."""
    xy = np.asarray(xy, np.float64)
    d2 = (xy[:, 0] - reference[0]) ** 2 + (xy[:, 1] - reference[1]) ** 2
    order = np.argsort(d2, kind="stable")
    kept = order[:limit].astype(np.int64)
    shed = np.sort(order[limit:]).astype(np.int64)
    return kept, shed


def model_inputs_np(windows, features) -> dict[str, np.ndarray]:
    """Numpy twin of ``hit.model.model_inputs`` (see the module docstring).

    windows: mapping or object with ``hist (W,T,N,6)`` and ``hist_mask (W,T,N) bool``;
    features: mapping or object with ``polar (W,T,N,4)``, ``bie``/``bfe (W,T,N,3)`` (raw),
    ``H (W,N,3)``, or None (zeros). Returns C-contiguous float32 arrays (bool for the masks)
    named as ``INPUT_NAMES``; ``node_mask (W,N) = hist_mask[:, -1]``.
    """
    def get(src, name):
        val = src[name] if isinstance(src, Mapping) else getattr(src, name)
        return np.asarray(val)

    hist = get(windows, "hist").astype(np.float32, copy=False)
    hist_mask = get(windows, "hist_mask").astype(bool, copy=False)
    if hist.ndim != 4 or hist.shape[-1] != 6 or hist_mask.shape != hist.shape[:3]:
        raise ConfigError(f"model_inputs_np: need hist (W,T,N,6) and hist_mask (W,T,N), got {hist.shape}, "
                          f"{hist_mask.shape}")
    W, T, N, _ = hist.shape
    want = {"polar": (W, T, N, 4), "bie": (W, T, N, 3), "bfe": (W, T, N, 3), "H": (W, N, N_HYPEREDGES)}
    out = {"hist": np.ascontiguousarray(hist), "hist_mask": np.ascontiguousarray(hist_mask),
           "node_mask": np.ascontiguousarray(hist_mask[:, -1, :])}
    for name, shape in want.items():
        if features is None:
            out[name] = np.zeros(shape, np.float32)
            continue
        arr = get(features, name).astype(np.float32, copy=False)
        if arr.shape != shape:
            raise ConfigError(f"model_inputs_np: feature {name!r} has shape {arr.shape}, expected {shape}")
        out[name] = np.ascontiguousarray(arr)
    return {k: out[k] for k in INPUT_NAMES}


def translate_to_target(hist: np.ndarray, hist_mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Move each window's origin to its target (node 0) at t0 (step T-1).

    hist (B,T,N,6) float64 in the source frame, hist_mask (B,T,N) bool; returns (translated
    hist (B,T,N,6) float32, origin (B,2) float64 metres in the source frame). The subtraction
    is done in float64 (source frames may have large coordinates), then cast. Only x, y
    change; absent entries stay 0. The target must be present at t0."""
    if not hist_mask[:, -1, 0].all():
        raise ConfigError("translate_to_target: every target must be present at t0")
    hist = np.asarray(hist, np.float64)
    origin = hist[:, -1, 0, 0:2].copy()                                  # (B,2)
    out = hist.copy()
    out[..., 0:2] -= origin[:, None, None, :]
    out[..., 0:2] *= hist_mask[..., None]
    return out.astype(np.float32), origin
