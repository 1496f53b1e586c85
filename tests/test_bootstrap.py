"""The cluster bootstrap of an RMSE difference against a slow loop, and on cases with known answers."""
from __future__ import annotations

import numpy as np

from hit.bootstrap import cluster_sums, paired_rmse_difference


def slow_replicate(sq_a, sq_b, cluster, clusters_drawn, seeds_a, seeds_b):
    """One replicate written out window by window."""
    ids = np.unique(cluster)
    num_a = num_b = den = 0.0
    for k in clusters_drawn:
        for w in np.flatnonzero(cluster == ids[k]):
            num_a += np.mean([sq_a[s, w] for s in seeds_a], axis=0)
            num_b += np.mean([sq_b[s, w] for s in seeds_b], axis=0)
            den += 1
    return np.sqrt(num_a / den) / np.sqrt(num_b / den) - 1.0


def test_matches_slow_loop_replicates():
    rng = np.random.default_rng(1)
    cluster = rng.integers(0, 12, 80)
    sq_a, sq_b = rng.gamma(2.0, 1.0, (3, 80, 2)), rng.gamma(2.0, 1.1, (2, 80, 2))
    res = paired_rmse_difference(sq_a, sq_b, cluster, replicates=300, seed=5)
    # the same draws, in the same order, by hand
    g = np.random.default_rng(5)
    c = len(np.unique(cluster))
    counts = g.multinomial(c, np.full(c, 1.0 / c), size=300)
    sa_idx, sb_idx = g.integers(0, 3, (300, 3)), g.integers(0, 2, (300, 2))
    reps = np.array([slow_replicate(sq_a, sq_b, cluster, np.repeat(np.arange(c), counts[b]), sa_idx[b], sb_idx[b])
                     for b in range(300)])
    assert np.allclose(res["lo"], np.quantile(reps, 0.025, axis=0))
    assert np.allclose(res["hi"], np.quantile(reps, 0.975, axis=0))
    assert np.allclose(res["rmse_a"], np.sqrt(sq_a.mean(axis=0).mean(axis=0)))
    sums, n = cluster_sums(sq_a, cluster)
    assert sums.shape == (3, c, 2) and n.sum() == 80 and np.allclose(sums.sum(axis=1), sq_a.sum(axis=1))


def test_clear_difference_excludes_zero_and_noise_includes_it():
    rng = np.random.default_rng(2)
    cluster = np.repeat(np.arange(60), 20)
    base = rng.gamma(2.0, 1.0, (1, 1200, 1)) * rng.gamma(5.0, 0.2, (1, 60, 1)).repeat(20, axis=1)
    better = paired_rmse_difference(0.8 * base.repeat(3, 0), base.repeat(3, 0), cluster, replicates=500)
    assert better["hi"][0] < 0 and np.isclose(better["diff"][0], np.sqrt(0.8) - 1)
    noisy = paired_rmse_difference(base * rng.uniform(0.9, 1.1, (3, 1200, 1)), base * rng.uniform(0.9, 1.1, (3, 1200, 1)),
                                   cluster, replicates=500)
    assert noisy["lo"][0] < 0 < noisy["hi"][0]
