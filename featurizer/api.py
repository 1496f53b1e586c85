"""The featurizer's boundary: checks dtype / shape / contiguity once, then calls the njit kernels.

Offline::

    feats = featurize_windows(hist, hist_mask)          # hist (W, T, N, 6) float32, mask (W, T, N) bool
    feats.score                                          # (W, N) float32 in [0, 1]

Input frame (``hit.data.windows`` contract): road frame, x lateral (to the driver's right),
y along travel, metres, m/s, m/s²; node 0 = target; absent nodes masked (their values ignored).
"""
from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from featurizer.config import Calibration, FeaturizerConfig, pack_params
from featurizer.kernels_window import featurize_batch
from hit.errors import ConfigError, DataFormatError


@dataclass
class Features:
    """Featurizer outputs; leading axis W (windows or, in streaming, targets of one frame).

    polar (W, T, N, 4) float32: ρ [m], θ [rad, 0 = along travel, + to the right], speed [m/s],
        tangential acceleration [m/s²]; relative to the target's position at that step.
    cent (W, T, N, 3) float32: J(D) dynamic degree, J(C) dynamic closeness, J(E) eigenvector.
    bie (W, T, N, 3) float32: |∂J/∂t| [1/s · J]; zero where undefined (step 0, absence).
    bfe (W, T, N, 3) float32: |∂²J/∂t²| [1/s² · J]; zero where undefined (steps 0-1, absence).
        With ``FeaturizerConfig.criteria = "kinematic"``: bie = the level of inverse time
        headway [1/s], speed above the neighbours [m/s], |lateral speed| [m/s] (zero where
        absent) and bfe = its rate |x_t - x_{t-1}|/dt (zero where absent at t or t-1).
    bie_n, bfe_n (W, T, N, 3) float32: normalised to [0, 1] with the calibration scales.
    step_score (W, T, N) float32: per-step aggressiveness z_t from the rules (0 where no pair).
    score (W, N) float32: aggressiveness s ∈ [0, 1] (q-ROFWEBM); 0 for absent nodes.
    score_valid (W, N) bool: at least one fuzzy pair (node present at 3 consecutive steps).
    H (W, N, 3) float32 {0, 1}: hyperedge incidence [low s<0.3, medium 0.3<=s<0.6, high s>=0.6];
        row zero for a node absent at every step.
    eig_fail (W,) int32: eigenvector solves that hit the iteration budget (should be 0).
    n_shed (W,) int32 or None: neighbours past the K budget (streaming only; windows carry their own).
    node_slots (W, N) int64 or None: streaming only, object slot of each node (-1 absent).
    """

    polar: np.ndarray
    cent: np.ndarray
    bie: np.ndarray
    bfe: np.ndarray
    bie_n: np.ndarray
    bfe_n: np.ndarray
    step_score: np.ndarray
    score: np.ndarray
    score_valid: np.ndarray
    H: np.ndarray
    eig_fail: np.ndarray
    n_shed: np.ndarray | None = None
    node_slots: np.ndarray | None = None

    def __len__(self) -> int:
        return self.score.shape[0]


def alloc_features(n_w: int, n_t: int, n_nodes: int) -> Features:
    """Preallocated (zeroed) outputs for ``n_w`` windows."""
    f4 = np.float32
    return Features(
        polar=np.zeros((n_w, n_t, n_nodes, 4), f4),
        cent=np.zeros((n_w, n_t, n_nodes, 3), f4),
        bie=np.zeros((n_w, n_t, n_nodes, 3), f4),
        bfe=np.zeros((n_w, n_t, n_nodes, 3), f4),
        bie_n=np.zeros((n_w, n_t, n_nodes, 3), f4),
        bfe_n=np.zeros((n_w, n_t, n_nodes, 3), f4),
        step_score=np.zeros((n_w, n_t, n_nodes), f4),
        score=np.zeros((n_w, n_nodes), f4),
        score_valid=np.zeros((n_w, n_nodes), np.bool_),
        H=np.zeros((n_w, n_nodes, 3), f4),
        eig_fail=np.zeros(n_w, np.int32),
    )


def check_windows(hist, hist_mask, cfg: FeaturizerConfig):
    """Validate the window arrays; returns C-contiguous (float32, bool) views/copies."""
    hist = np.asarray(hist)
    hist_mask = np.asarray(hist_mask)
    if hist.ndim != 4 or hist.shape[-1] != 6:
        raise DataFormatError("hist", f"expected (W, T, N, 6), got shape {hist.shape}")
    w, t, n, _ = hist.shape
    if hist_mask.shape != (w, t, n):
        raise DataFormatError("hist_mask", f"expected shape {(w, t, n)} to match hist, got {hist_mask.shape}")
    if t != cfg.hist_steps:
        raise DataFormatError("hist", f"{t} history steps, the featurizer budget is {cfg.hist_steps} "
                                      "(FeaturizerConfig.hist_steps)")
    if n > cfg.n_nodes:
        raise DataFormatError("hist", f"{n} nodes exceed the budget K+1 = {cfg.n_nodes} "
                                      "(windows must arrive trimmed to the nearest K)")
    if hist.dtype != np.float32:
        if not np.issubdtype(hist.dtype, np.floating):
            raise DataFormatError("hist", f"dtype {hist.dtype}, expected float32")
        hist = hist.astype(np.float32)
    if hist_mask.dtype != np.bool_:
        raise DataFormatError("hist_mask", f"dtype {hist_mask.dtype}, expected bool")
    hist = np.ascontiguousarray(hist)
    hist_mask = np.ascontiguousarray(hist_mask)
    if not np.isfinite(hist[hist_mask]).all():          # only present entries matter
        bad = hist_mask & ~np.isfinite(hist).all(axis=-1)
        wi, ti, ni = np.argwhere(bad)[0]
        raise DataFormatError("hist", f"non-finite value at window {wi}, step {ti}, node {ni} "
                                      f"({int(bad.sum())} present entries are non-finite)")
    return hist, hist_mask


def featurize_windows(hist, hist_mask, cfg: FeaturizerConfig | None = None,
                      calib: Calibration | None = None, n_threads: int | None = None) -> Features:
    """Offline featurization of all windows (parallel over windows).

    hist (W, T=16, N<=K+1, 6) float32: x, y [m], vx, vy [m/s], ax, ay [m/s²], road frame, node 0
    = target; hist_mask (W, T, N) bool. Returns :class:`Features` (float32 outputs).

    ``cfg.criteria`` picks the score's criteria ("centrality": bie/bfe = |∂J/∂t|, |∂²J/∂t²|;
    "kinematic": bie = level, bfe = rate of inverse time headway [1/s], speed above the
    neighbours [m/s], |lateral speed| [m/s], ``featurizer.kernels_kinematic``). Without
    ``calib`` the default for the criteria is used (``Calibration.for_criteria``).
    """
    cfg = cfg or FeaturizerConfig()
    calib = calib or Calibration.for_criteria(cfg.criteria)
    hist, hist_mask = check_windows(hist, hist_mask, cfg)
    w, t, n, _ = hist.shape
    out = alloc_features(w, t, n)
    if w == 0:
        return out
    p = pack_params(cfg, calib)
    prev = numba.get_num_threads()
    threads = prev if n_threads is None else int(n_threads)
    if not 1 <= threads <= numba.config.NUMBA_NUM_THREADS:
        raise ConfigError(f"n_threads={n_threads!r}: need 1..{numba.config.NUMBA_NUM_THREADS}")
    n_chunks = max(1, min(w, 4 * threads))
    numba.set_num_threads(threads)
    try:
        featurize_batch(hist, hist_mask, p, n_chunks, out.polar, out.cent, out.bie, out.bfe,
                        out.bie_n, out.bfe_n, out.step_score, out.score, out.score_valid, out.H,
                        out.eig_fail)
    finally:
        numba.set_num_threads(prev)
    return out
