"""Trajectory metrics, numpy only (the runtime and the profile use them without torch).

All take predictions and ground truth as ``(W, F, 2)`` float arrays in metres at
``dt`` seconds per step (step ``k`` is at ``(k + 1) * dt``); the multimodal ones take all
decoded modes ``(W, M, F, 2)`` and their log-probabilities ``(W, M)`` (nats): minADE / minFDE /
miss rate over the K most probable modes, and the calibration of the mode probabilities
(expected calibration error, Brier score, reliability-diagram bins).
"""
from __future__ import annotations

import numpy as np

from hit.errors import HitEdgeError
from hit.protocol import PAPER

HORIZONS_S = (1.0, 2.0, 3.0, 4.0, 5.0)


def _check(pred: np.ndarray, truth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    pred = np.asarray(pred, dtype=np.float64)
    truth = np.asarray(truth, dtype=np.float64)
    if pred.shape != truth.shape or pred.ndim != 3 or pred.shape[-1] != 2:
        raise HitEdgeError(f"metrics need (W, F, 2) arrays of equal shape, got {pred.shape} and {truth.shape}")
    return pred, truth


def displacement(pred: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """(W, F) Euclidean error per sample and step, metres."""
    pred, truth = _check(pred, truth)
    return np.linalg.norm(pred - truth, axis=-1)


def rmse_at(pred: np.ndarray, truth: np.ndarray, dt: float = PAPER.dt_s,
            horizons: tuple[float, ...] = HORIZONS_S) -> dict[float, float]:
    """RMSE the CS-LSTM way: per horizon, sqrt of the mean squared displacement over samples (m)."""
    d2 = displacement(pred, truth) ** 2
    out = {}
    for h in horizons:
        k = int(round(h / dt)) - 1
        if not 0 <= k < d2.shape[1]:
            raise HitEdgeError(f"horizon {h} s is outside the {d2.shape[1]} predicted steps at dt={dt}")
        out[h] = float(np.sqrt(d2[:, k].mean()))
    return out


def ade(pred: np.ndarray, truth: np.ndarray) -> float:
    """Average displacement error over all steps and samples (m)."""
    return float(displacement(pred, truth).mean())


def fde(pred: np.ndarray, truth: np.ndarray) -> float:
    """Final displacement error, mean over samples (m)."""
    return float(displacement(pred, truth)[:, -1].mean())


def min_ade(modes: np.ndarray, truth: np.ndarray) -> float:
    """minADE over M modes: ``modes`` (W, M, F, 2); best mode per sample, then mean (m)."""
    modes = np.asarray(modes, dtype=np.float64)
    truth = np.asarray(truth, dtype=np.float64)
    if modes.ndim != 4 or modes.shape[0] != truth.shape[0] or modes.shape[2:] != truth.shape[1:]:
        raise HitEdgeError(f"min_ade needs (W, M, F, 2) and (W, F, 2), got {modes.shape} and {truth.shape}")
    per_mode = np.linalg.norm(modes - truth[:, None], axis=-1).mean(axis=-1)  # (W, M)
    return float(per_mode.min(axis=1).mean())


# ----------------------------------------------------------------- multimodal (planner) metrics

#: a window is a miss when its minFDE over the K considered modes exceeds this (m): the
#: Argoverse motion-forecasting convention (strictly greater than 2.0 m is a miss)
MISS_THRESHOLD_M = 2.0

#: the K of the top-K metrics the eval reports (minADE_K, minFDE_K, miss rate_K)
TOP_K_MODES = (3, 9)

#: equal-width confidence bins of the expected calibration error on [0, 1]
CALIBRATION_BINS = 10


def _check_modes(modes: np.ndarray, truth: np.ndarray, mode_logp: np.ndarray | None = None
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    modes = np.asarray(modes, dtype=np.float64)
    truth = np.asarray(truth, dtype=np.float64)
    if (modes.ndim != 4 or truth.ndim != 3 or modes.shape[0] != truth.shape[0] or modes.shape[2:] != truth.shape[1:]
            or modes.shape[-1] != 2 or modes.shape[1] < 1 or modes.shape[2] < 1):
        raise HitEdgeError(f"multimodal metrics need modes (W, M, F, 2) with M, F >= 1 and truth (W, F, 2), "
                           f"got {modes.shape} and {truth.shape}")
    if mode_logp is not None:
        mode_logp = np.asarray(mode_logp, dtype=np.float64)
        if mode_logp.shape != modes.shape[:2]:
            raise HitEdgeError(f"mode_logp must be (W, M) = {modes.shape[:2]} like the modes, got {mode_logp.shape}")
        if np.isnan(mode_logp).any():
            raise HitEdgeError("mode_logp holds NaN: the modes cannot be ranked")
    return modes, truth, mode_logp


def mode_probabilities(mode_logp: np.ndarray) -> np.ndarray:
    """(W, M) float64 mode probabilities from (W, M) mode log-probabilities (nats).

    Renormalised per window (a softmax), so unnormalised log-scores work too; HiT's
    ``log_softmax(lat) + log_softmax(lon)`` already sums to one and is unchanged up to rounding.
    Non-finite log-probabilities (other than -inf for an impossible mode) raise ``HitEdgeError``."""
    lp = np.asarray(mode_logp, dtype=np.float64)
    if lp.ndim != 2 or lp.shape[1] < 1:
        raise HitEdgeError(f"mode_logp must be (W, M) with M >= 1, got {lp.shape}")
    if np.isnan(lp).any() or np.isposinf(lp).any() or (lp.size and np.isneginf(lp).all(axis=1).any()):
        raise HitEdgeError("mode_logp holds NaN / +inf, or a window whose every mode is -inf")
    p = np.exp(lp - lp.max(axis=1, keepdims=True))
    return p / p.sum(axis=1, keepdims=True)


def top_k_mode_errors(modes: np.ndarray, truth: np.ndarray, mode_logp: np.ndarray, k: int
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Per-window (minADE_k, minFDE_k), each (W,) float64 metres, over the ``k`` most probable modes.

    ``modes`` (W, M, F, 2) metres, ``truth`` (W, F, 2) metres, ``mode_logp`` (W, M) nats. The k
    modes of highest log-probability are kept (ties: the lower mode index first); ``k > M`` keeps
    all M modes, so a one-mode predictor (CV, CA, V-LSTM) gets its ADE / FDE per window. minADE
    and minFDE are each minimised on their own over the kept modes (the usual convention: the
    mode closest on average need not be the one closest at the end)."""
    if int(k) != k or k < 1:
        raise HitEdgeError(f"k must be a positive integer, got {k!r}")
    modes, truth, mode_logp = _check_modes(modes, truth, mode_logp)
    kk = min(int(k), modes.shape[1])
    order = np.argsort(-mode_logp, axis=1, kind="stable")[:, :kk]  # (W, kk) most probable first
    d = np.linalg.norm(modes - truth[:, None], axis=-1)  # (W, M, F)
    per_ade = np.take_along_axis(d.mean(axis=-1), order, axis=1)  # (W, kk)
    per_fde = np.take_along_axis(d[..., -1], order, axis=1)
    return per_ade.min(axis=1), per_fde.min(axis=1)


def min_ade_k(modes: np.ndarray, truth: np.ndarray, mode_logp: np.ndarray, k: int) -> float:
    """minADE over the ``k`` most probable modes, mean over windows (m); see ``top_k_mode_errors``."""
    return float(top_k_mode_errors(modes, truth, mode_logp, k)[0].mean())


def min_fde_k(modes: np.ndarray, truth: np.ndarray, mode_logp: np.ndarray, k: int) -> float:
    """minFDE over the ``k`` most probable modes, mean over windows (m); see ``top_k_mode_errors``."""
    return float(top_k_mode_errors(modes, truth, mode_logp, k)[1].mean())


def miss_rate(modes: np.ndarray, truth: np.ndarray, mode_logp: np.ndarray, k: int,
              threshold_m: float = MISS_THRESHOLD_M) -> float:
    """Share of windows (0..1) whose minFDE over the ``k`` most probable modes is > ``threshold_m``.

    Shapes as in ``top_k_mode_errors``; for a one-mode predictor: the share with FDE > threshold."""
    if not threshold_m > 0:
        raise HitEdgeError(f"miss threshold must be > 0 m, got {threshold_m!r}")
    return float((top_k_mode_errors(modes, truth, mode_logp, k)[1] > threshold_m).mean())


def closest_final_mode(modes: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """(W,) int64 index of the "correct" mode per window: the one with the smallest final
    displacement error (ties: the lower index). ``modes`` (W, M, F, 2), ``truth`` (W, F, 2) m.

    Why the endpoint and not the whole trajectory or the ground-truth maneuver label: the
    probabilities are meant to rank trajectories for a planner, and the miss rate and minFDE
    above judge a mode by its endpoint too, so "the mode that would have avoided the miss" is
    the event whose frequency the probabilities should predict. It needs no labels, so it is
    defined alike on every dataset. The alternative, the mode of the ground-truth maneuver
    (3·lat + lon), measures maneuver classification (reported as ``maneuver_acc``) and leans on
    the heuristic labelling thresholds; the mode of the true maneuver is not always the nearest
    trajectory."""
    modes, truth, _ = _check_modes(modes, truth)
    return np.linalg.norm(modes[:, :, -1] - truth[:, None, -1], axis=-1).argmin(axis=1)


def _check_confidence(confidence: np.ndarray, correct: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    c = np.asarray(confidence, dtype=np.float64)
    ok = np.asarray(correct)
    if c.ndim != 1 or ok.shape != c.shape or len(c) == 0:
        raise HitEdgeError(f"calibration needs confidence (W,) and correct (W,) of equal length >= 1, "
                           f"got {c.shape} and {ok.shape}")
    if not ((c >= 0) & (c <= 1)).all():
        raise HitEdgeError("confidence must be probabilities in [0, 1] (no NaN)")
    return c, ok.astype(bool)


def reliability_bins(confidence: np.ndarray, correct: np.ndarray, bins: int = CALIBRATION_BINS) -> dict:
    """Reliability-diagram table of ``bins`` equal-width confidence bins on [0, 1].

    ``confidence`` (W,) float in [0, 1] (the top mode's probability), ``correct`` (W,) bool (was
    the top mode the correct one). Bin b holds edges[b] <= c < edges[b+1] (the last bin also
    c = 1). Returns JSON-able lists: ``edges`` (bins+1,), ``count`` (bins,) int, ``confidence``
    and ``accuracy`` (bins,), the bin's mean confidence and its share of correct windows (None for
    an empty bin)."""
    if int(bins) != bins or bins < 1:
        raise HitEdgeError(f"bins must be a positive integer, got {bins!r}")
    c, ok = _check_confidence(confidence, correct)
    edges = np.linspace(0.0, 1.0, int(bins) + 1)
    idx = np.searchsorted(edges[1:-1], c, side="right")  # edges[b] <= c < edges[b+1]; c = 1 -> last bin
    count = np.bincount(idx, minlength=int(bins))
    with np.errstate(invalid="ignore", divide="ignore"):
        conf = np.bincount(idx, weights=c, minlength=int(bins)) / count
        acc = np.bincount(idx, weights=ok.astype(np.float64), minlength=int(bins)) / count
    return {"edges": edges.tolist(), "count": count.tolist(),
            "confidence": [None if n == 0 else float(v) for n, v in zip(count, conf)],
            "accuracy": [None if n == 0 else float(v) for n, v in zip(count, acc)]}


def expected_calibration_error(confidence: np.ndarray, correct: np.ndarray, bins: int = CALIBRATION_BINS) -> float:
    """ECE (0..1): Σ_b (n_b / W)·|accuracy_b − mean confidence_b| over ``bins`` equal-width bins
    (``reliability_bins``; empty bins add nothing). ``confidence`` (W,) in [0, 1], ``correct`` (W,) bool."""
    t = reliability_bins(confidence, correct, bins)
    n = np.asarray(t["count"], dtype=np.float64)
    gap = [0.0 if k == 0 else abs(a - cf) for k, a, cf in zip(t["count"], t["accuracy"], t["confidence"])]
    return float((n * np.asarray(gap)).sum() / n.sum())


def brier_score(probs: np.ndarray, correct_mode: np.ndarray) -> float:
    """Multiclass Brier score (0..2): mean over windows of Σ_m (p_m − [m = correct])².

    ``probs`` (W, M) float, rows summing to 1; ``correct_mode`` (W,) int in [0, M). All M modes
    count (not only the top one), so it also scores how the probability left over is spread."""
    p = np.asarray(probs, dtype=np.float64)
    y = np.asarray(correct_mode)
    if p.ndim != 2 or y.shape != (p.shape[0],) or p.shape[0] == 0:
        raise HitEdgeError(f"brier_score needs probs (W, M) and correct_mode (W,), W >= 1, got {p.shape} and {y.shape}")
    if not np.issubdtype(y.dtype, np.integer) or (y < 0).any() or (y >= p.shape[1]).any():
        raise HitEdgeError(f"correct_mode must be integer mode indices in [0, {p.shape[1]})")
    if not np.isfinite(p).all() or not np.allclose(p.sum(axis=1), 1.0, atol=1e-6):
        raise HitEdgeError("probs must be finite and each row must sum to 1")
    onehot = np.zeros_like(p)
    onehot[np.arange(len(y)), y] = 1.0
    return float(((p - onehot) ** 2).sum(axis=1).mean())


def mode_calibration(modes: np.ndarray, truth: np.ndarray, mode_logp: np.ndarray,
                     bins: int = CALIBRATION_BINS) -> dict:
    """Calibration of the mode probabilities of a multimodal predictor.

    ``modes`` (W, M, F, 2) m, ``truth`` (W, F, 2) m, ``mode_logp`` (W, M) nats. The correct mode
    is ``closest_final_mode``; the top mode is the most probable (ties: lower index). Returns
    ``ece`` (``expected_calibration_error`` of the top mode's probability against whether it is
    the correct mode), ``brier`` (``brier_score`` over all M modes), ``top_mode_acc`` (share of
    windows whose top mode is the correct one) and ``bins`` (``reliability_bins``)."""
    modes, truth, mode_logp = _check_modes(modes, truth, mode_logp)
    p = mode_probabilities(mode_logp)
    correct = closest_final_mode(modes, truth)
    top = np.argsort(-mode_logp, axis=1, kind="stable")[:, 0]
    conf = p[np.arange(len(p)), top]
    hit = top == correct
    return {"ece": expected_calibration_error(conf, hit, bins), "brier": brier_score(p, correct),
            "top_mode_acc": float(hit.mean()), "bins": reliability_bins(conf, hit, bins)}
