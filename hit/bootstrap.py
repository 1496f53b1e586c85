"""Cluster bootstrap of an RMSE difference between two models trained with several seeds.

The question it answers: is model A's RMSE at a horizon below model B's by more than the
training seed and the choice of test windows can explain? Windows of one target vehicle are
strongly correlated (consecutive windows 0.2 s apart share 14 of 16 history steps), so resampling
windows one by one would make the interval far too narrow. A replicate therefore resamples
whole *clusters* (one cluster = one target vehicle of one recording) with replacement and, for
each model independently, its training seeds with replacement; it is *paired* in that both
models are scored on the same resampled clusters. The RMSE of a model in a replicate is
``sqrt(sum_c n_c * mean_{s in seeds*} S[s, c] / sum_c n_c * N_c)`` with ``S[s, c]`` the summed
squared error of seed ``s`` over cluster ``c``, ``N_c`` its window count and ``n_c`` how often
the cluster was drawn. The interval is the 2.5 / 97.5 % percentile of the replicates' relative
difference ``RMSE_A / RMSE_B - 1``; an interval containing 0 means no measurable difference.
"""
from __future__ import annotations

import numpy as np

from hit.errors import HitEdgeError


def cluster_sums(sq_err: np.ndarray, cluster: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-cluster sums: ``sq_err`` (S, W, H) squared errors (m^2) of S seeds on W windows at H
    horizons, ``cluster`` (W,) int labels -> ((S, C, H) float64 sums, (C,) int64 window counts)."""
    sq_err = np.asarray(sq_err, np.float64)
    _, inv = np.unique(np.asarray(cluster), return_inverse=True)
    c = int(inv.max()) + 1 if inv.size else 0
    sums = np.zeros((sq_err.shape[0], c, sq_err.shape[2]))
    for s in range(sq_err.shape[0]):
        np.add.at(sums[s], inv, sq_err[s])
    return sums, np.bincount(inv, minlength=c).astype(np.int64)


def paired_rmse_difference(sq_a: np.ndarray, sq_b: np.ndarray, cluster: np.ndarray, replicates: int = 2000,
                           seed: int = 0, level: float = 0.95) -> dict[str, np.ndarray]:
    """Relative RMSE difference ``A / B - 1`` per horizon with its cluster-bootstrap interval.

    ``sq_a`` (Sa, W, H), ``sq_b`` (Sb, W, H): squared errors (m^2) of each training seed of A and
    B on the same W windows; ``cluster`` (W,) the target vehicle of each window. Returns
    ``{"rmse_a", "rmse_b"}`` (H,) m (mean over seeds of the squared error, then sqrt),
    ``"diff"`` (H,) the point estimate, ``"lo"``, ``"hi"`` (H,) the interval bounds."""
    sq_a, sq_b = np.asarray(sq_a, np.float64), np.asarray(sq_b, np.float64)
    if sq_a.ndim != 3 or sq_b.ndim != 3 or sq_a.shape[1:] != sq_b.shape[1:] or len(cluster) != sq_a.shape[1]:
        raise HitEdgeError(f"need (S, W, H) errors on the same windows and (W,) clusters, got {sq_a.shape}, "
                           f"{sq_b.shape}, {np.shape(cluster)}")
    sa, n = cluster_sums(sq_a, cluster)
    sb, _ = cluster_sums(sq_b, cluster)
    rng = np.random.default_rng(seed)
    c = n.shape[0]
    draws = rng.multinomial(c, np.full(c, 1.0 / c), size=replicates).astype(np.float64)  # (B, C) cluster counts
    seeds_a = rng.integers(0, sa.shape[0], size=(replicates, sa.shape[0]))
    seeds_b = rng.integers(0, sb.shape[0], size=(replicates, sb.shape[0]))
    mean_a = sa[seeds_a].mean(axis=1)  # (B, C, H): the drawn seeds' mean per cluster
    mean_b = sb[seeds_b].mean(axis=1)
    windows = draws @ n  # (B,)
    rmse_a = np.sqrt(np.einsum("bc,bch->bh", draws, mean_a) / windows[:, None])
    rmse_b = np.sqrt(np.einsum("bc,bch->bh", draws, mean_b) / windows[:, None])
    rel = rmse_a / rmse_b - 1.0
    q = (1.0 - level) / 2.0
    point_a = np.sqrt(sa.mean(axis=0).sum(axis=0) / n.sum())
    point_b = np.sqrt(sb.mean(axis=0).sum(axis=0) / n.sum())
    return {"rmse_a": point_a, "rmse_b": point_b, "diff": point_a / point_b - 1.0,
            "lo": np.quantile(rel, q, axis=0), "hi": np.quantile(rel, 1.0 - q, axis=0)}
