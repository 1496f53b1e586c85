import math

import numpy as np
import pytest

from hit import metrics
from hit.errors import HitEdgeError


def test_rmse_matches_hand_computation():
    rng = np.random.default_rng(0)
    truth = rng.normal(size=(7, 25, 2))
    pred = truth.copy()
    pred[:, 4, 0] += np.arange(7)          # 1 s is step index 4
    pred[:, 24, 1] -= 2.0                   # 5 s is the last step
    r = metrics.rmse_at(pred, truth)
    assert r[1.0] == pytest.approx(np.sqrt(np.mean(np.arange(7) ** 2)))
    assert r[5.0] == pytest.approx(2.0)
    assert r[2.0] == 0.0 and r[3.0] == 0.0


def test_ade_fde_min_ade():
    truth = np.zeros((2, 3, 2))
    pred = np.zeros((2, 3, 2))
    pred[0, :, 0] = [3, 4, 5]
    assert metrics.ade(pred, truth) == pytest.approx((3 + 4 + 5) / 6)
    assert metrics.fde(pred, truth) == pytest.approx(5 / 2)
    modes = np.stack([pred, truth], axis=1)  # second mode perfect
    assert metrics.min_ade(modes, truth) == 0.0


def test_shape_errors_are_clear():
    with pytest.raises(HitEdgeError, match="equal shape"):
        metrics.rmse_at(np.zeros((2, 25, 2)), np.zeros((2, 24, 2)))
    with pytest.raises(HitEdgeError, match="outside"):
        metrics.rmse_at(np.zeros((2, 5, 2)), np.zeros((2, 5, 2)))


# ------------------------------------------------------- multimodal metrics: slow references

def _dist(a, b):
    return math.hypot(a[0] - b[0], a[1] - b[1])


def ref_top_k_errors(modes, truth, mode_logp, k):
    """Plain loops: rank the modes by log-probability (ties: lower index), keep the first k,
    minimise ADE and FDE each on its own."""
    W, M, F, _ = modes.shape
    ades, fdes = [], []
    for w in range(W):
        order = sorted(range(M), key=lambda m: (-mode_logp[w, m], m))[:min(k, M)]
        best_ade = best_fde = math.inf
        for m in order:
            errs = [_dist(modes[w, m, f], truth[w, f]) for f in range(F)]
            best_ade = min(best_ade, sum(errs) / F)
            best_fde = min(best_fde, errs[-1])
        ades.append(best_ade)
        fdes.append(best_fde)
    return ades, fdes


def ref_closest_final_mode(modes, truth):
    out = []
    for w in range(modes.shape[0]):
        errs = [_dist(modes[w, m, -1], truth[w, -1]) for m in range(modes.shape[1])]
        out.append(errs.index(min(errs)))  # first of equal minima
    return out


def ref_ece(confidence, correct, bins=10):
    """Plain loops over equal-width bins [i/B, (i+1)/B), the last one closed."""
    total = 0.0
    for b in range(bins):
        lo, hi = b / bins, (b + 1) / bins
        members = [i for i, c in enumerate(confidence) if lo <= c < hi or (b == bins - 1 and c == hi)]
        if members:
            conf = sum(confidence[i] for i in members) / len(members)
            acc = sum(1.0 for i in members if correct[i]) / len(members)
            total += len(members) * abs(acc - conf)
    return total / len(confidence)


def ref_brier(probs, correct_mode):
    total = 0.0
    for w in range(len(probs)):
        for m in range(len(probs[w])):
            total += (probs[w][m] - (1.0 if m == correct_mode[w] else 0.0)) ** 2
    return total / len(probs)


def ref_probs(mode_logp):
    out = []
    for row in mode_logp:
        e = [math.exp(v) for v in row]
        out.append([v / sum(e) for v in e])
    return out


def _random_case(seed, W=40, M=9, F=6, ties=False):
    rng = np.random.default_rng(seed)
    truth = np.cumsum(rng.normal(size=(W, F, 2)), axis=1)
    modes = truth[:, None] + rng.normal(scale=2.0, size=(W, M, F, 2))
    logp = rng.integers(0, 3, size=(W, M)).astype(float) if ties else rng.normal(size=(W, M))
    logp = logp - np.log(np.exp(logp).sum(axis=1, keepdims=True))
    return modes, truth, logp


# ------------------------------------------------------- comparisons on random data

@pytest.mark.parametrize("ties", [False, True])
@pytest.mark.parametrize("k", [1, 3, 9, 12])
def test_top_k_errors_match_reference(k, ties):
    modes, truth, logp = _random_case(1 + k, ties=ties)
    a, f = metrics.top_k_mode_errors(modes, truth, logp, k)
    ra, rf = ref_top_k_errors(modes, truth, logp, k)
    np.testing.assert_allclose(a, ra, rtol=1e-12)
    np.testing.assert_allclose(f, rf, rtol=1e-12)
    assert metrics.min_ade_k(modes, truth, logp, k) == pytest.approx(np.mean(ra), rel=1e-12)
    assert metrics.min_fde_k(modes, truth, logp, k) == pytest.approx(np.mean(rf), rel=1e-12)
    assert metrics.miss_rate(modes, truth, logp, k) == pytest.approx(np.mean([v > 2.0 for v in rf]))
    if k >= 9:  # every mode kept: the existing minADE over all modes
        assert metrics.min_ade_k(modes, truth, logp, k) == pytest.approx(metrics.min_ade(modes, truth), rel=1e-12)


def test_calibration_matches_reference_on_random_data():
    modes, truth, logp = _random_case(7, W=300)
    cal = metrics.mode_calibration(modes, truth, logp)
    probs = ref_probs(logp)
    correct = ref_closest_final_mode(modes, truth)
    assert metrics.closest_final_mode(modes, truth).tolist() == correct
    top = [max(range(9), key=lambda m: (probs[w][m], -m)) for w in range(len(probs))]
    conf = [probs[w][top[w]] for w in range(len(probs))]
    hit = [top[w] == correct[w] for w in range(len(probs))]
    assert cal["ece"] == pytest.approx(ref_ece(conf, hit), abs=1e-12)
    assert cal["brier"] == pytest.approx(ref_brier(probs, correct), abs=1e-12)
    assert cal["top_mode_acc"] == pytest.approx(np.mean(hit))
    assert sum(cal["bins"]["count"]) == 300
    np.testing.assert_allclose(metrics.mode_probabilities(logp), probs, rtol=1e-12)


@pytest.mark.parametrize("bins", [1, 5, 10, 13])
def test_ece_matches_reference_with_bin_edges(bins):
    rng = np.random.default_rng(bins)
    conf = rng.uniform(size=500)
    conf[:12] = np.linspace(0, 1, bins + 1)[np.arange(12) % (bins + 1)]  # values on the bin edges, 0 and 1
    correct = rng.uniform(size=500) < 0.6
    assert metrics.expected_calibration_error(conf, correct, bins) == pytest.approx(ref_ece(conf, correct, bins),
                                                                                    abs=1e-12)


def test_brier_matches_reference_on_random_data():
    rng = np.random.default_rng(3)
    p = rng.dirichlet(np.ones(5), size=60)
    y = rng.integers(0, 5, size=60)
    assert metrics.brier_score(p, y) == pytest.approx(ref_brier(p.tolist(), y.tolist()), abs=1e-12)


# ------------------------------------------------------- hand-checked cases

def test_top_k_ranks_by_probability_not_by_error():
    truth = np.zeros((1, 2, 2))
    far = np.full((2, 2), 3.0)  # 3·√2 m from the truth at every step
    near = np.zeros((2, 2))
    modes = np.stack([far, near])[None]  # (1, 2, 2, 2)
    logp = np.log([[0.9, 0.1]])  # the far mode is the probable one
    assert metrics.min_fde_k(modes, truth, logp, 1) == pytest.approx(3 * math.sqrt(2))
    assert metrics.miss_rate(modes, truth, logp, 1) == 1.0
    assert metrics.min_fde_k(modes, truth, logp, 2) == 0.0 and metrics.miss_rate(modes, truth, logp, 2) == 0.0


def test_min_ade_and_min_fde_are_minimised_separately():
    truth = np.zeros((1, 2, 2))
    a = np.array([[0.5, 0.0], [0.5, 0.0]])  # ADE 0.5, FDE 0.5
    b = np.array([[2.0, 0.0], [0.0, 0.0]])  # ADE 1.0, FDE 0
    a_k, f_k = metrics.top_k_mode_errors(np.stack([a, b])[None], truth, np.zeros((1, 2)), 2)
    assert a_k.tolist() == [0.5] and f_k.tolist() == [0.0]


def test_miss_rate_threshold_is_strict_and_single_mode_is_fde():
    truth = np.zeros((4, 3, 2))
    pred = np.zeros((4, 3, 2))
    pred[:, -1, 0] = [1.9, 2.0, 2.1, 5.0]  # final errors; 2.0 m exactly is not a miss
    modes, logp = pred[:, None], np.zeros((4, 1))
    assert metrics.MISS_THRESHOLD_M == 2.0
    assert metrics.miss_rate(modes, truth, logp, 3) == 0.5
    assert metrics.miss_rate(modes, truth, logp, 3, threshold_m=1.0) == 1.0
    for k in (3, 9):  # one mode: minADE_K / minFDE_K are ADE / FDE
        assert metrics.min_ade_k(modes, truth, logp, k) == pytest.approx(metrics.ade(pred, truth))
        assert metrics.min_fde_k(modes, truth, logp, k) == pytest.approx(metrics.fde(pred, truth))


def test_closest_final_mode_uses_the_endpoint():
    truth = np.zeros((1, 3, 2))
    good_on_average = np.array([[0, 0], [0, 0], [1.0, 0]])
    good_at_the_end = np.array([[3.0, 0], [3.0, 0], [0.5, 0]])
    modes = np.stack([good_on_average, good_at_the_end])[None]
    assert metrics.closest_final_mode(modes, truth).tolist() == [1]
    assert metrics.closest_final_mode(np.stack([good_at_the_end, good_at_the_end])[None], truth).tolist() == [0]


def test_perfectly_calibrated_confidences_have_zero_ece():
    # 20 windows at each bin centre c, exactly 20·c of them correct
    conf, correct = [], []
    for c in np.arange(0.05, 1.0, 0.1):
        n_ok = int(round(20 * c))
        conf += [c] * 20
        correct += [True] * n_ok + [False] * (20 - n_ok)
    assert metrics.expected_calibration_error(np.array(conf), np.array(correct)) == pytest.approx(0.0, abs=1e-12)
    # drawn: correct with probability = confidence; ECE -> 0 as the sample grows
    rng = np.random.default_rng(0)
    c = rng.uniform(size=200_000)
    assert metrics.expected_calibration_error(c, rng.uniform(size=c.size) < c) < 0.01
    # and an overconfident predictor is not: confidence c, correct with probability c / 2
    assert metrics.expected_calibration_error(c, rng.uniform(size=c.size) < c / 2) == pytest.approx(0.25, abs=0.01)


def test_certain_and_always_wrong_is_ece_one_brier_two():
    assert metrics.expected_calibration_error(np.ones(7), np.zeros(7, bool)) == 1.0
    truth = np.zeros((5, 2, 2))
    modes = np.zeros((5, 3, 2, 2))
    modes[:, 0] += 10.0  # the mode given all the probability is far from the truth
    logp = np.array([[0.0, -np.inf, -np.inf]] * 5)  # probability 1 for mode 0, 0 for the others
    cal = metrics.mode_calibration(modes, truth, logp)
    assert cal["ece"] == 1.0 and cal["brier"] == 2.0 and cal["top_mode_acc"] == 0.0
    assert cal["bins"]["count"] == [0] * 9 + [5] and cal["bins"]["accuracy"][-1] == 0.0
    assert cal["bins"]["confidence"][0] is None  # empty bin


def test_brier_hand_values():
    assert metrics.brier_score(np.array([[0.5, 0.5]]), np.array([0])) == pytest.approx(0.5)
    assert metrics.brier_score(np.full((3, 9), 1 / 9), np.array([0, 4, 8])) == pytest.approx(1 - 1 / 9)
    assert metrics.brier_score(np.eye(4), np.arange(4)) == 0.0


def test_reliability_bins_edges():
    t = metrics.reliability_bins(np.array([0.0, 0.1, 0.5, 0.99, 1.0]), np.array([1, 0, 1, 1, 0], bool))
    assert t["count"] == [1, 1, 0, 0, 0, 1, 0, 0, 0, 2]
    assert t["accuracy"][9] == 0.5 and t["confidence"][9] == pytest.approx(0.995)
    assert t["edges"][0] == 0.0 and t["edges"][-1] == 1.0 and len(t["edges"]) == 11


def test_mode_probabilities_renormalise():
    lp = np.array([[0.0, 1.0, 2.0], [5.0, 5.0, -np.inf]])
    p = metrics.mode_probabilities(lp)
    np.testing.assert_allclose(p.sum(axis=1), 1.0)
    np.testing.assert_allclose(p[1], [0.5, 0.5, 0.0])
    np.testing.assert_allclose(metrics.mode_probabilities(lp - 7.0), p)


def test_multimodal_input_errors_are_clear():
    modes, truth, logp = _random_case(0, W=4)
    with pytest.raises(HitEdgeError, match=r"\(W, M, F, 2\)"):
        metrics.top_k_mode_errors(modes[:, :, :-1], truth, logp, 3)
    with pytest.raises(HitEdgeError, match="mode_logp must be"):
        metrics.top_k_mode_errors(modes, truth, logp[:, :3], 3)
    with pytest.raises(HitEdgeError, match="NaN"):
        metrics.top_k_mode_errors(modes, truth, np.full_like(logp, np.nan), 3)
    with pytest.raises(HitEdgeError, match="positive integer"):
        metrics.min_fde_k(modes, truth, logp, 0)
    with pytest.raises(HitEdgeError, match="threshold"):
        metrics.miss_rate(modes, truth, logp, 3, threshold_m=0.0)
    with pytest.raises(HitEdgeError, match=r"\[0, 1\]"):
        metrics.expected_calibration_error(np.array([0.5, 1.2]), np.array([True, False]))
    with pytest.raises(HitEdgeError, match="equal length"):
        metrics.expected_calibration_error(np.array([0.5]), np.array([True, False]))
    with pytest.raises(HitEdgeError, match="sum to 1"):
        metrics.brier_score(np.array([[0.5, 0.2]]), np.array([0]))
    with pytest.raises(HitEdgeError, match="indices"):
        metrics.brier_score(np.array([[0.5, 0.5]]), np.array([2]))
    with pytest.raises(HitEdgeError, match="every mode is -inf"):
        metrics.mode_probabilities(np.full((1, 3), -np.inf))
