"""`hit-edge train` / `hit-edge eval` on a tiny synthetic windows file: checkpoints, resume, reports."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from hit.errors import ModelLoadError
from hit.checkpoint import load_checkpoint
from test_model_overfit import save_synthetic_windows

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def windows_file(tmp_path_factory):
    return save_synthetic_windows(tmp_path_factory.mktemp("win") / "w.npz", B=96, seed=3)


def test_train_resume_and_eval(windows_file, tmp_path):
    from hit.eval import evaluate, markdown
    from hit.train import TrainConfig, train_main

    cfg = TrainConfig(model="hit", epochs=1, batch_size=16, threads=1, max_val_windows=32)
    res = train_main(cfg, [windows_file], tmp_path / "run", progress=False, log=lambda *_: None)
    assert res["train_windows"] == 32 and res["val_windows"] == 32  # split 0 / 1 only
    assert len(res["history"]) == 1 and res["stopped"] == "epochs"
    model, payload = load_checkpoint(tmp_path / "run" / "last.pt")
    assert payload["extra"]["epoch"] == 1 and payload["extra"]["train_config"]["model"] == "hit"
    assert float(model.beh_std.min()) > 0 and not torch.equal(model.beh_mean, torch.zeros(6))  # stats fitted
    for ck in ("last.pt", "best.pt"):  # what trained it: split 0 of the one synthetic recording, from scratch
        tc = load_checkpoint(tmp_path / "run" / ck)[1]["extra"]["train_config"]
        assert tc["train_sources"] == {"synthetic": 32} and tc["init"] is None
    first = dict(model.state_dict())

    # resume for one more epoch: continues after epoch 1, weights move on
    cfg2 = TrainConfig(model="hit", epochs=2, batch_size=16, threads=1, max_val_windows=32)
    res2 = train_main(cfg2, [windows_file], tmp_path / "run", resume=True, progress=False, log=lambda *_: None)
    assert [h["epoch"] for h in res2["history"]] == [1, 2]
    model2, payload2 = load_checkpoint(tmp_path / "run" / "last.pt")
    assert payload2["extra"]["epoch"] == 2
    assert any(not torch.equal(first[k], v) for k, v in model2.state_dict().items())
    with pytest.raises(ModelLoadError, match="batch_size"):
        train_main(TrainConfig(model="hit", epochs=3, batch_size=8, threads=1), [windows_file], tmp_path / "run",
                   resume=True, progress=False, log=lambda *_: None)

    report = evaluate([windows_file], "test", {"hit": tmp_path / "run" / "best.pt"}, threads=1, progress=False)
    assert report["windows"] == 32 and set(report["results"]) == {"CV", "CA", "hit"}
    r = report["results"]["hit"]
    assert {"rmse_1s", "rmse_5s", "ade", "fde", "min_ade", "nll", "maneuver_acc", "lat_acc"} <= set(r)
    assert r["min_ade"] <= r["ade"] + 1e-9
    md = markdown(report)
    assert "| hit |" in md and "| CV |" in md
    json.dumps(report)  # JSON-able


def test_vlstm_and_ba_train(windows_file, tmp_path):
    from hit.eval import evaluate
    from hit.train import TrainConfig, train_main

    for name in ("vlstm", "hit-ba"):
        res = train_main(TrainConfig(model=name, epochs=1, batch_size=16, threads=1), [windows_file],
                         tmp_path / name, progress=False, log=lambda *_: None)
        assert np.isfinite(res["best"]["val_rmse_mean"])
        model, payload = load_checkpoint(tmp_path / name / "best.pt")
        assert payload["kind"] == ("vlstm" if name == "vlstm" else "hit")
        # eval sees the model exactly as training validated it (regression: -BA once trained on zero polar)
        report = evaluate([windows_file], "val", {name: tmp_path / name / "best.pt"}, baselines=False, threads=1,
                          progress=False)
        for h in range(1, 6):
            assert report["results"][name][f"rmse_{h}s"] == pytest.approx(res["best"][f"val_rmse_{h}s"], rel=1e-5)


def test_eval_metrics_match_direct_computation(windows_file):
    from hit.baselines_kinematic import constant_velocity
    from hit.data.windows import load_windows
    from hit.eval import evaluate, mixture_nll

    w = load_windows(windows_file)
    test = w.split == 2
    report = evaluate([windows_file], "test", {}, threads=1, progress=False)
    pred = constant_velocity(w.hist[test])
    err2 = ((pred - w.fut[test]) ** 2).sum(-1)
    for h in range(1, 6):
        assert report["results"]["CV"][f"rmse_{h}s"] == pytest.approx(np.sqrt(err2[:, 5 * h - 1].mean()), rel=1e-6)
    # mixture NLL of one certain mode equals that mode's mean NLL
    traj = np.zeros((2, 1, 3, 5))
    traj[..., 2:4] = 1.0
    fut = np.ones((2, 3, 2))
    assert mixture_nll(traj, np.zeros((2, 1)), fut) == pytest.approx(np.log(2 * np.pi) + 1.0)
    # two equal modes: same NLL as one
    assert mixture_nll(np.repeat(traj, 2, 1), np.log(np.full((2, 2), 0.5)), fut) == pytest.approx(np.log(2 * np.pi) + 1.0)


def test_train_time_limit_stops_and_saves(windows_file, tmp_path):
    from hit.train import TrainConfig, train_main

    res = train_main(TrainConfig(model="vlstm", epochs=50, batch_size=4, threads=1, time_limit_min=1e-4),
                     [windows_file], tmp_path / "t", progress=False, log=lambda *_: None)
    assert res["stopped"] == "time limit" and len(res["history"]) == 1
    assert res["history"][0]["cut"] and res["history"][0]["batches"] < 8  # 32 windows / 4 = 8 batches
    # only a cut epoch ran: it is kept as best.pt (rather than nothing) and marked as cut
    assert res["best"]["cut"] and res["best"]["epoch"] == 1
    assert (tmp_path / "t" / "best.pt").exists() and (tmp_path / "t" / "history.json").exists()


def test_a_cut_epoch_never_replaces_a_complete_best(windows_file, tmp_path):
    from hit.train import TrainConfig, train_main

    quiet = dict(progress=False, log=lambda *_: None)
    train_main(TrainConfig(model="vlstm", epochs=1, batch_size=4, threads=1), [windows_file], tmp_path / "c", **quiet)
    best1 = load_checkpoint(tmp_path / "c" / "best.pt")[0].state_dict()
    res = train_main(TrainConfig(model="vlstm", epochs=5, batch_size=4, threads=1, time_limit_min=1e-4),
                     [windows_file], tmp_path / "c", resume=True, **quiet)
    assert res["stopped"] == "time limit" and res["history"][-1]["cut"]
    assert res["best"]["epoch"] == 1 and "cut" not in res["best"]
    best2 = load_checkpoint(tmp_path / "c" / "best.pt")[0].state_dict()
    assert all(torch.equal(best1[k], best2[k]) for k in best1)


def test_early_stop_is_checked_only_at_cycle_ends():
    from hit.train import TrainConfig, _should_stop

    cfg = TrainConfig(restart_epochs=4, patience=3)
    # after a restart (epochs 5-7) no improvement is expected: never stop there
    assert not any(_should_stop(e, 99, cfg) for e in (1, 2, 3, 5, 6, 7, 9))
    assert _should_stop(4, 3, cfg) and _should_stop(8, 4, cfg)
    assert not _should_stop(8, 2, cfg)  # improved within the last `patience` epochs
    assert not _should_stop(0, 99, cfg)


def test_training_is_reproducible_with_a_fixed_seed(windows_file, tmp_path):
    from hit.train import TrainConfig, train_main

    cfg = TrainConfig(model="hit", epochs=1, batch_size=16, threads=1, seed=5)
    states = []
    for run in ("a", "b"):
        train_main(cfg, [windows_file], tmp_path / run, progress=False, log=lambda *_: None)
        states.append(load_checkpoint(tmp_path / run / "last.pt")[0].state_dict())
    assert all(torch.equal(states[0][k], states[1][k]) for k in states[0])
    train_main(TrainConfig(model="hit", epochs=1, batch_size=16, threads=1, seed=6), [windows_file],
               tmp_path / "c", progress=False, log=lambda *_: None)
    other = load_checkpoint(tmp_path / "c" / "last.pt")[0].state_dict()
    assert any(not torch.equal(states[0][k], other[k]) for k in other)


def test_epoch_windows_fixes_the_step_budget_with_fresh_draws(windows_file, tmp_path):
    from hit.train import TrainConfig, train_main

    res = train_main(TrainConfig(model="vlstm", epochs=2, batch_size=4, threads=1, epoch_windows=10),
                     [windows_file], tmp_path / "e", progress=False, log=lambda *_: None)
    assert [h["batches"] for h in res["history"]] == [3, 3]  # ceil(10 / 4), not 32 / 4
    assert res["train_windows"] == 32


def test_mode_diagnostics_match_a_loop():
    from hit.eval import mode_diagnostics

    rng = np.random.default_rng(4)
    W, M, F = 7, 9, 25
    traj = rng.normal(0, 3, (W, M, F, 5))
    logits = rng.normal(0, 2, (W, M))
    logp = logits - np.log(np.exp(logits).sum(1, keepdims=True))
    fut = rng.normal(0, 3, (W, F, 2))
    label = rng.integers(0, M, W)
    d = mode_diagnostics(traj, logp, fut, label, 0.2)
    for h in range(1, 6):
        k = 5 * h - 1
        se_or, se_pm, se_ml = [], [], []
        for w in range(W):
            p = np.exp(logp[w])
            se_or.append(((traj[w, label[w], k, :2] - fut[w, k]) ** 2).sum())
            se_pm.append(((sum(p[m] * traj[w, m, k, :2] for m in range(M)) - fut[w, k]) ** 2).sum())
            se_ml.append(((traj[w, int(np.argmax(logp[w])), k, :2] - fut[w, k]) ** 2).sum())
        assert d["oracle_mode"][f"rmse_{h}s"] == pytest.approx(np.sqrt(np.mean(se_or)))
        assert d["prob_weighted_mean"][f"rmse_{h}s"] == pytest.approx(np.sqrt(np.mean(se_pm)))
        assert d["most_likely"][f"rmse_{h}s"] == pytest.approx(np.sqrt(np.mean(se_ml)))
    wrong = [int(np.argmax(logp[w])) != label[w] for w in range(W)]
    assert d["wrong_mode_fraction"] == pytest.approx(np.mean(wrong))
    assert d["wrong_mode_sq_error_share_last"] == pytest.approx(
        sum(e for e, bad in zip(se_ml, wrong) if bad) / sum(se_ml))
    # the oracle with the label = the argmax is the most likely mode
    same = mode_diagnostics(traj, logp, fut, logp.argmax(1), 0.2)
    assert same["oracle_mode"] == same["most_likely"] and same["wrong_mode_fraction"] == 0.0


def test_eval_cli_mode_diagnostics(windows_file, tmp_path):
    from hit.eval import evaluate, markdown
    from hit.train import TrainConfig, train_main

    train_main(TrainConfig(model="hit", epochs=1, batch_size=16, threads=1), [windows_file], tmp_path / "m",
               progress=False, log=lambda *_: None)
    rep = evaluate([windows_file], "test", {"hit": tmp_path / "m" / "best.pt"}, baselines=False, threads=1,
                   progress=False, diagnostics=True)
    d = rep["results"]["hit"]["diagnostics"]
    assert d["most_likely"]["rmse_5s"] == pytest.approx(rep["results"]["hit"]["rmse_5s"])
    assert "ground-truth mode (oracle)" in markdown(rep)
    plain = evaluate([windows_file], "test", {"hit": tmp_path / "m" / "best.pt"}, baselines=False, threads=1,
                     progress=False)
    assert "diagnostics" not in plain["results"]["hit"] and "oracle" not in markdown(plain)


def test_train_sources_count_the_training_windows_of_each_recording(tmp_path):
    """Two files, three recordings (one name in both files): counts of split 0 per name, sorted,
    after the --max-train-windows subset; the val/test windows are not in them."""
    from hit.data.windows import Windows, load_windows, save_windows
    from hit.train import TrainConfig, train_main

    def file(name, B, seed, sources, pick):
        w = load_windows(save_synthetic_windows(tmp_path / f"raw-{name}", B=B, seed=seed))
        return save_windows(tmp_path / name, Windows(**{**w.arrays(), "source": pick(len(w))}, sources=sources))

    a = file("a.npz", 60, 1, ("sumo-us101-seed1", "shared"), lambda n: np.arange(n) // 3 % 2)  # split = i % 3
    b = file("b.npz", 30, 2, ("shared",), lambda n: np.zeros(n))
    res = train_main(TrainConfig(model="vlstm", epochs=1, batch_size=16, threads=1), [b, a], tmp_path / "run",
                     progress=False, log=lambda *_: None)
    wa, wb = load_windows(a), load_windows(b)
    want = {"sumo-us101-seed1": int(((wa.split == 0) & (wa.source == 0)).sum()),
            "shared": int(((wa.split == 0) & (wa.source == 1)).sum() + (wb.split == 0).sum())}
    assert res["train_sources"] == want and list(res["train_sources"]) == ["shared", "sumo-us101-seed1"]  # sorted
    assert sum(want.values()) == res["train_windows"] == 30 and min(want.values()) > 0
    best_config = load_checkpoint(tmp_path / "run" / "best.pt")[1]["extra"]["train_config"]
    assert best_config["train_sources"] == res["train_sources"]
    sub = train_main(TrainConfig(model="vlstm", epochs=1, batch_size=16, threads=1, max_train_windows=7), [b, a],
                     tmp_path / "sub", progress=False, log=lambda *_: None)
    assert sum(sub["train_sources"].values()) == 7
