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
