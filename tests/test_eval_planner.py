"""`hit-edge eval`'s planner metrics (minADE/minFDE/miss rate over the K most probable modes) and
the calibration of the mode probabilities (ECE, Brier, reliability diagram) in the JSON / Markdown
report, checked against the plain-loop references of tests/test_metrics.py."""
from __future__ import annotations

import argparse
import json

import numpy as np
import pytest
import torch

from test_metrics import ref_brier, ref_closest_final_mode, ref_ece, ref_probs, ref_top_k_errors

torch.set_num_threads(1)

NEW_KEYS = {"min_ade_3", "min_fde_3", "miss_rate_3", "min_ade_9", "min_fde_9", "miss_rate_9"}
OLD_KEYS = {"rmse_1s", "rmse_2s", "rmse_3s", "rmse_4s", "rmse_5s", "ade", "fde", "min_ade"}


def _multimodal(seed, W=30, M=9, F=25):
    rng = np.random.default_rng(seed)
    fut = np.cumsum(rng.normal(size=(W, F, 2)), axis=1)
    modes = fut[:, None] + rng.normal(scale=1.5, size=(W, M, F, 2))
    logp = rng.normal(size=(W, M))
    logp -= np.log(np.exp(logp).sum(axis=1, keepdims=True))
    return modes, fut, logp


def test_single_mode_planner_metrics_are_ade_fde_and_fde_misses():
    from hit.eval import calibration_metrics, trajectory_metrics

    modes, fut, _ = _multimodal(0)
    pred = modes[:, 0]
    r = trajectory_metrics(pred, fut, 0.2)
    assert NEW_KEYS | OLD_KEYS <= set(r)
    final = np.linalg.norm(pred[:, -1] - fut[:, -1], axis=-1)
    for k in (3, 9):
        assert r[f"min_ade_{k}"] == pytest.approx(r["ade"], rel=1e-12)
        assert r[f"min_fde_{k}"] == pytest.approx(r["fde"], rel=1e-12)
        assert r[f"miss_rate_{k}"] == pytest.approx(float((final > 2.0).mean()))
    assert 0 < r["miss_rate_3"] < 1  # the case tests both sides of the threshold
    assert calibration_metrics(pred[:, None], fut, np.zeros((len(pred), 1))) == {}


def test_multimodal_planner_and_calibration_match_the_references():
    from hit.eval import calibration_metrics, trajectory_metrics

    modes, fut, logp = _multimodal(1)
    best = logp.argmax(axis=1)
    ml = modes[np.arange(len(modes)), best]
    r = trajectory_metrics(ml, fut, 0.2, modes, logp)
    for k in (3, 9):
        ra, rf = ref_top_k_errors(modes, fut, logp, k)
        assert r[f"min_ade_{k}"] == pytest.approx(np.mean(ra), rel=1e-12)
        assert r[f"min_fde_{k}"] == pytest.approx(np.mean(rf), rel=1e-12)
        assert r[f"miss_rate_{k}"] == pytest.approx(np.mean([v > 2.0 for v in rf]))
    assert r["min_ade_9"] == pytest.approx(r["min_ade"], rel=1e-12)  # all 9 modes
    assert r["min_fde_9"] <= r["min_fde_3"] <= r["fde"] + 1e-12
    assert r["miss_rate_9"] <= r["miss_rate_3"]
    # without the log-probabilities (the profile's call) the modes cannot be ranked: old keys only
    assert set(trajectory_metrics(ml, fut, 0.2, modes)) == OLD_KEYS

    c = calibration_metrics(modes, fut, logp)
    probs = ref_probs(logp)
    correct = ref_closest_final_mode(modes, fut)
    conf = [probs[w][best[w]] for w in range(len(probs))]
    hit = [best[w] == correct[w] for w in range(len(probs))]
    assert c["ece"] == pytest.approx(ref_ece(conf, hit), abs=1e-12)
    assert c["brier"] == pytest.approx(ref_brier(probs, correct), abs=1e-12)
    assert c["top_mode_acc"] == pytest.approx(np.mean(hit))
    assert sum(c["calibration_bins"]["count"]) == len(modes)


def _report(rows):
    return {"windows": 30, "split": "test", "paths": ["w.npz"], "results": rows}


def test_markdown_has_the_planner_table_and_keeps_the_first_one():
    from hit.eval import calibration_metrics, markdown, trajectory_metrics

    modes, fut, logp = _multimodal(2)
    ml = modes[np.arange(len(modes)), logp.argmax(axis=1)]
    multi = {**trajectory_metrics(ml, fut, 0.2, modes, logp), **calibration_metrics(modes, fut, logp), "nll": 1.5,
             "maneuver_acc": 0.5}
    cv = trajectory_metrics(modes[:, 0], fut, 0.2)
    md = markdown(_report({"CV": cv, "hit": multi}))
    lines = md.splitlines()
    first = next(i for i, ln in enumerate(lines) if ln.startswith("| predictor |"))
    assert lines[first] == ("| predictor | RMSE 1 s | RMSE 2 s | RMSE 3 s | RMSE 4 s | RMSE 5 s | ADE | FDE | minADE "
                            "| NLL | man. acc. |")  # unchanged for the model card
    planner_head = next(ln for ln in lines[first + 1:] if ln.startswith("| predictor |"))
    assert "minFDE K=3" in planner_head and "miss K=9" in planner_head and "ECE" in planner_head
    hit_row = [ln for ln in lines if ln.startswith("| hit |")][1]
    assert f"{100 * multi['miss_rate_3']:.1f} %" in hit_row and f"{multi['ece']:.3f}" in hit_row
    cv_row = [ln for ln in lines if ln.startswith("| CV |")][1]
    assert cv_row.endswith("| - | - | - |")  # no calibration for a one-mode predictor
    assert f"| {cv['min_fde_3']:.2f} |" in cv_row
    # a report written before these metrics: the first table only
    old = {k: v for k, v in multi.items() if k in OLD_KEYS}
    assert "minFDE K=3" not in markdown(_report({"hit": old}))


def test_calibration_plot_is_written_or_skipped(tmp_path, monkeypatch):
    from hit import eval_plots
    from hit.eval import calibration_metrics, write_calibration_plot

    modes, fut, logp = _multimodal(3)
    rep = _report({"hit": calibration_metrics(modes, fut, logp), "CV": {"ade": 1.0}})
    assert list(eval_plots.calibrated_rows(rep)) == ["hit"]
    msg = write_calibration_plot(rep, tmp_path / "c.png")
    assert msg.startswith("wrote") and (tmp_path / "c.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "no multimodal" in write_calibration_plot(_report({"CV": {"ade": 1.0}}), tmp_path / "n.png")
    monkeypatch.setattr(eval_plots, "matplotlib_available", lambda: False)
    assert "[plots] extra" in write_calibration_plot(rep, tmp_path / "s.png")
    assert not (tmp_path / "n.png").exists() and not (tmp_path / "s.png").exists()


def test_eval_run_writes_the_new_keys_and_the_diagram(tmp_path):
    """End to end: an untrained HiT (9 modes) and V-LSTM (1 mode) and CV/CA on synthetic windows."""
    from test_model_overfit import save_synthetic_windows

    from hit.baselines import VLSTM
    from hit.checkpoint import save_checkpoint
    from hit.eval import run
    from hit.model import HiT, HiTConfig

    wf = save_synthetic_windows(tmp_path / "w.npz", B=48, seed=5)
    torch.manual_seed(0)
    hit_ck = save_checkpoint(tmp_path / "hit.pt", HiT(HiTConfig()))
    vl_ck = save_checkpoint(tmp_path / "vlstm.pt", VLSTM())
    out = tmp_path / "eval"
    args = argparse.Namespace(paths=[wf], split="test", checkpoint=[f"hit={hit_ck}", f"vlstm={vl_ck}"],
                              no_baselines=False, max_windows=0, seed=0, threads=1, no_progress=True,
                              mode_diagnostics=False, out=out)
    assert run(args) == 0
    rep = json.loads((out / "metrics.json").read_text())
    res = rep["results"]
    assert set(res) == {"CV", "CA", "hit", "vlstm"}
    for name, r in res.items():
        assert NEW_KEYS | OLD_KEYS <= set(r), name
        assert all(0.0 <= r[f"miss_rate_{k}"] <= 1.0 for k in (3, 9))
        if name != "hit":  # one mode
            assert r["min_fde_3"] == pytest.approx(r["fde"]) and r["min_ade_9"] == pytest.approx(r["ade"])
            assert "ece" not in r and "brier" not in r
    h = res["hit"]
    assert {"nll", "maneuver_acc", "ece", "brier", "top_mode_acc", "calibration_bins"} <= set(h)
    assert 0.0 <= h["ece"] <= 1.0 and 0.0 <= h["brier"] <= 2.0
    assert sum(h["calibration_bins"]["count"]) == rep["windows"] == 16
    assert h["min_ade_9"] == pytest.approx(h["min_ade"]) and h["min_fde_9"] <= h["min_fde_3"] <= h["fde"] + 1e-9
    md = (out / "metrics.md").read_text()
    assert "minFDE K=3" in md and "| vlstm |" in md
    png = (out / "mode_calibration.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
