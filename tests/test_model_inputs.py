"""Random model inputs of the windows/featurizer shapes (shared by the model/loss/baseline tests) and tests of `model_inputs`."""
from __future__ import annotations

import numpy as np
import torch

T, N, F = 16, 25, 25


def random_inputs(B: int = 4, seed: int = 0, n_present=(3, 10, 25, 1)) -> dict[str, torch.Tensor]:
    """Keyword inputs of ``HiT.forward`` with plausible magnitudes.

    Window b has ``n_present[b % len]`` nodes present (node 0 = target); absent slots are 0.
    Some present neighbours miss their first history steps.
    """
    rng = np.random.default_rng(seed)
    hist = np.zeros((B, T, N, 6), np.float32)
    mask = np.zeros((B, T, N), bool)
    polar = np.zeros((B, T, N, 4), np.float32)
    bie = np.zeros((B, T, N, 3), np.float32)
    bfe = np.zeros((B, T, N, 3), np.float32)
    H = np.zeros((B, N, 3), np.float32)
    t = (np.arange(T) - (T - 1)) * 0.2
    for b in range(B):
        k = n_present[b % len(n_present)]
        for j in range(k):
            x0 = 0.0 if j == 0 else rng.uniform(-8, 8)
            y0 = 0.0 if j == 0 else rng.uniform(-60, 60)
            vx, vy = rng.normal(0, 0.5), rng.uniform(10, 30)
            ax, ay = rng.normal(0, 0.3), rng.normal(0, 1.0)
            first = 0 if j == 0 or rng.random() < 0.7 else int(rng.integers(1, T - 2))
            hist[b, first:, j, 0] = x0 + vx * t[first:]
            hist[b, first:, j, 1] = y0 + vy * t[first:] + 0.5 * ay * t[first:] ** 2
            hist[b, first:, j, 2] = vx
            hist[b, first:, j, 3] = vy + ay * t[first:]
            hist[b, first:, j, 4] = ax
            hist[b, first:, j, 5] = ay
            mask[b, first:, j] = True
            H[b, j, rng.integers(0, 3)] = 1.0
        rel = hist[b, :, :k, :2] - hist[b, :, :1, :2]
        polar[b, :, :k, 0] = np.hypot(rel[..., 0], rel[..., 1])
        polar[b, :, :k, 1] = np.arctan2(rel[..., 0], rel[..., 1])
        polar[b, :, :k, 2] = np.hypot(hist[b, :, :k, 2], hist[b, :, :k, 3])
        polar[b, :, :k, 3] = hist[b, :, :k, 5]
        bie[b, :, :k] = rng.random((T, k, 3))
        bfe[b, :, :k] = rng.random((T, k, 3))
        polar[b][~mask[b]] = 0
        bie[b][~mask[b]] = 0
        bfe[b][~mask[b]] = 0
    out = dict(hist=hist, hist_mask=mask, node_mask=mask[:, -1].copy(), polar=polar, bie=bie, bfe=bfe, H=H)
    return {k: torch.from_numpy(v) for k, v in out.items()}


def permute_neighbours(inputs: dict[str, torch.Tensor], perm: np.ndarray) -> dict[str, torch.Tensor]:
    """Reorder node slots 1..N-1 by ``perm`` (a permutation of 1..N-1); node 0 stays."""
    order = torch.from_numpy(np.concatenate([[0], perm]))
    out = {}
    for k, v in inputs.items():
        axis = 1 if k in ("node_mask", "H") else 2
        out[k] = v.index_select(axis, order)
    return out


def fill_absent_with_garbage(inputs: dict[str, torch.Tensor], seed: int = 1, nan: bool = False):
    """Garbage (huge, random, optionally NaN) in every slot the masks mark absent."""
    g = torch.Generator().manual_seed(seed)
    out = {k: v.clone() for k, v in inputs.items()}
    node = inputs["node_mask"]  # (B,N)
    step = inputs["hist_mask"] & node[:, None, :]  # (B,T,N)
    for k in ("hist", "polar", "bie", "bfe"):
        junk = 1e3 * torch.randn(out[k].shape, generator=g)
        if nan:
            junk[..., 0] = float("nan")
        out[k] = torch.where(step.unsqueeze(-1), out[k], junk)
    out["H"] = torch.where(node.unsqueeze(-1), out["H"], torch.rand(out["H"].shape, generator=g) * 5)
    # claim absent nodes are "observed" in hist_mask: node_mask must still win
    out["hist_mask"] = out["hist_mask"] | (~node[:, None, :] & (torch.rand(step.shape, generator=g) > 0.5))
    return out


# ------------------------------------------------------------------ tests of hit.model.model_inputs

def _numpy_windows(B=3, seed=0):
    inp = random_inputs(B, seed)
    windows = {"hist": inp["hist"].numpy(), "hist_mask": inp["hist_mask"].numpy()}
    feats = {k: inp[k].numpy() for k in ("polar", "bie", "bfe", "H")}
    return inp, windows, feats


def test_model_inputs_builds_forward_kwargs():
    import pytest
    from hit.model import INPUT_NAMES, model_inputs

    torch.set_num_threads(1)
    inp, windows, feats = _numpy_windows()
    got = model_inputs(windows, feats)
    assert tuple(got) == INPUT_NAMES
    for k in INPUT_NAMES:
        assert got[k].shape == inp[k].shape and got[k].dtype == inp[k].dtype, k
        assert torch.equal(got[k], inp[k]), k
    assert torch.equal(got["node_mask"], inp["hist_mask"][:, -1])

    class Obj:  # attribute access works too (a Windows dataclass)
        hist, hist_mask = windows["hist"], windows["hist_mask"]
    assert torch.equal(model_inputs(Obj, feats)["hist"], inp["hist"])
    none = model_inputs(windows, None)
    assert float(none["bie"].abs().sum()) == 0.0 and none["H"].shape == (3, N, 3)

    from hit.errors import ConfigError
    bad = dict(feats, bie=feats["bie"][:, :, :, :2])
    with pytest.raises(ConfigError, match="bie"):
        model_inputs(windows, bad)
    with pytest.raises(ConfigError, match="hist"):
        model_inputs({"hist": windows["hist"][..., :4], "hist_mask": windows["hist_mask"]}, feats)


def test_model_inputs_from_the_featurizer():
    """featurizer.api.Features plugs into model_inputs; HiT runs on it; behavior stats are finite."""
    from featurizer.api import featurize_windows
    from hit.model import HiT, behavior_stats, model_inputs

    torch.manual_seed(0)
    _, windows, _ = _numpy_windows(B=4)
    feats = featurize_windows(windows["hist"], windows["hist_mask"], n_threads=1)
    got = model_inputs(windows, feats)
    assert torch.equal(got["bie"], torch.from_numpy(feats.bie)) and torch.equal(got["H"], torch.from_numpy(feats.H))
    mean, std = behavior_stats(feats.bie, feats.bfe, windows["hist_mask"])
    assert mean.shape == (6,) and np.isfinite(mean).all() and (std > 0).all()
    model = HiT().eval()
    model.set_behavior_stats(mean, std)
    with torch.no_grad():
        out = model(**got)
    assert torch.isfinite(out.traj).all()
