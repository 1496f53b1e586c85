"""Frame assembly: which objects are predicted under the fixed budget, and the model's inputs.

- ``nearest_first(xy, reference, limit)``: the budget rule -- at most ``limit`` objects,
  nearest (Euclidean, to ``reference``) first, ties by input order; the rest are shed.
- ``model_inputs_np(windows, features)``: ``hit.inputs.model_inputs_np``, the one numpy
  definition of the model's inputs that training (``hit.model.model_inputs``) also uses;
  ``tests/test_edge_assemble.py`` checks the two agree on real US-101 windows.
- ``target_windows(...)``: a target's window in the model's frame -- the nodes the streaming
  featurizer chose (node 0 = target, then its nearest K neighbours), their resampled history
  from ``edge.buffers``, translated so the target at t0 is the origin (road axes kept, as
  ``hit.data.windows`` does for training).
"""
from __future__ import annotations


import numpy as np

from hit.errors import ConfigError

from hit.inputs import INPUT_NAMES, model_inputs_np  # noqa: F401 (the runtime's names for them)


def nearest_first(xy: np.ndarray, reference: tuple[float, float], limit: int) -> tuple[np.ndarray, np.ndarray]:
    """Budget selection. xy (M, 2) metres; returns (kept (<=limit,) int64 indices into xy,
    nearest first; shed (M - kept,) int64 indices, in input order)."""
    xy = np.asarray(xy, np.float64)
    d2 = (xy[:, 0] - reference[0]) ** 2 + (xy[:, 1] - reference[1]) ** 2
    order = np.argsort(d2, kind="stable")
    kept = order[:limit].astype(np.int64)
    shed = np.sort(order[limit:]).astype(np.int64)
    return kept, shed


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
