"""quant.npu_report's scoring of the NPU outputs: slots back to windows, most likely mode, RMSE per horizon."""
from __future__ import annotations

import numpy as np
import pytest

from quant.npu_feed import NpuConstants, npu_output_names
from quant.npu_report import accuracy

C = NpuConstants(hist_steps=16, fut_steps=25, dt=0.2, d_model=64, pos_scale=10.0, vel_scale=10.0, acc_scale=3.0,
                 out_scale=1.0, sigma_min=0.01, rho_max=0.99, cv_anchor=True, edge_weight=(1.0, 1.0, 1.0), dec_steps=5)


def _outputs(fut_of_slot, anchor, offset, best_mode):
    """Outputs whose mode ``best_mode`` is the most likely and whose μ is fut + offset (metres)."""
    calls, B = fut_of_slot.shape[:2]
    lat = np.zeros((calls, B, 3), np.float32)
    lon = np.zeros((calls, B, 3), np.float32)
    lat[..., best_mode // 3] = 5.0
    lon[..., best_mode % 3] = 5.0
    mu = np.zeros((calls, B, 9, 25, 2), np.float32)
    mu[:, :, best_mode] = fut_of_slot + offset - anchor
    mu[:, :, (best_mode + 1) % 9] = 50.0  # a far-off mode that must not be scored
    out = {"lat_logits": lat, "lon_logits": lon, "raw_sr": np.zeros((calls, B, 9, 25, 3), np.float32)}
    for j, name in enumerate(n for n in npu_output_names(5) if n.startswith("raw_mu")):
        out[name] = mu[:, :, :, 5 * j:5 * j + 5]
    return out


def test_accuracy_scores_each_window_once_with_its_most_likely_mode(tmp_path):
    rng = np.random.default_rng(0)
    fut = rng.normal(size=(3, 25, 2)).astype(np.float32) * 5
    windows = np.array([[0, 1], [2, -1]])  # the second call has an empty slot
    anchor = rng.normal(size=(2, 2, 25, 2)).astype(np.float32)
    slot_fut = np.zeros((2, 2, 25, 2), np.float32)
    for i, j in zip(*np.nonzero(windows >= 0)):
        slot_fut[i, j] = fut[windows[i, j]]
    np.savez(tmp_path / "val-sim.npz", fut=fut, windows=windows, anchor=anchor)
    fp32 = _outputs(slot_fut, anchor, np.float32([0.3, 0.4]), best_mode=4)  # 0.5 m off everywhere
    int8 = _outputs(slot_fut, anchor, np.float32([0.6, 0.8]), best_mode=7)  # 1.0 m off, another mode
    np.savez(tmp_path / "out-sim.npz", **{f"fp32_{k}": v for k, v in fp32.items()},
             **{f"int8_{k}": v for k, v in int8.items()})
    a = accuracy(tmp_path, "sim", C)
    assert a["windows"] == 3 and a["calls"] == 2
    for h in ("1s", "2s", "3s", "4s", "5s"):
        assert a["fp32"][h] == pytest.approx(0.5, abs=1e-5)
        assert a["int8"][h] == pytest.approx(1.0, abs=1e-5)
        assert a["delta_pct"][h] == pytest.approx(100.0, abs=1e-3)
    assert a["mode_agreement"] == 0.0
