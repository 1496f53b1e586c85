"""Evaluate trained predictors and the kinematic baselines on the same windows.

  hit-edge eval WINDOWS.npz... [--split test] [--checkpoint NAME=PATH ...] [--out DIR]

Every predictor sees the same windows (``--split`` of every file: test by default, or
``all`` for a held-out recording such as an unseen SUMO seed). Metrics, all in metres
unless stated:

* RMSE at 1, 2, 3, 4, 5 s the CS-LSTM way: per horizon the square root of the mean
  squared displacement over windows, of the **most likely predicted** mode (the
  decoder never sees the ground-truth maneuver at test time).
* ADE, FDE (most likely mode); minADE over all modes (= ADE for one-mode predictors).
* planner metrics over the K most probable decoded modes (K = 3 and 9, ``hit.metrics.TOP_K_MODES``;
  ranked by the model's mode log-probabilities; one-mode predictors (CV, CA, V-LSTM) keep their one
  mode, so these equal their ADE / FDE): ``min_ade_K``, ``min_fde_K`` (each minimised on its own
  over the K modes, mean over windows) and ``miss_rate_K``, the share of windows whose minFDE over
  the K modes exceeds ``hit.metrics.MISS_THRESHOLD_M`` = 2.0 m (the Argoverse convention).
* NLL [nats per future point]: −log Σ_m P(m)·N(y_t | μ_m,t, Σ_m,t), per step (the
  CS-LSTM test NLL with maneuvers), averaged over steps and windows; for 2-D points in
  metres. Not defined for CV/CA.
* maneuver accuracy: argmax of the predicted 9-class distribution = 3·lat + lon label;
  also lateral and longitudinal accuracy separately.
* calibration of the mode probabilities (multimodal predictors only; a one-mode predictor's one
  mode is always "correct", so its perfect score would say nothing and the keys are left out):
  the correct mode of a window is the one with the smallest final displacement error
  (``hit.metrics.closest_final_mode`` says why, and why not the ground-truth maneuver label).
  ``ece``: expected calibration error of the top mode's probability against whether the top mode
  is the correct one, 10 equal-width bins (``hit.metrics.CALIBRATION_BINS``); ``brier``: the
  multiclass Brier score over all M modes against the one-hot correct mode (0..2);
  ``top_mode_acc``: share of windows whose top mode is the correct one; ``calibration_bins``:
  the reliability-diagram table. With ``--out`` and matplotlib (the ``[plots]`` extra) a
  reliability diagram ``DIR/mode_calibration.png`` with one line per multimodal predictor.

Diagnostics (``--mode-diagnostics``; never the reported metric, kept apart in the JSON under
``"diagnostics"``): RMSE at 1-5 s of multimodal predictors with the ground-truth maneuver mode
("oracle", the number public code that feeds the true maneuver reports), of the probability-
weighted mean of the modes, and of the most likely mode split into windows whose maneuver was
predicted right / wrong with the wrong ones' share of the squared error at 5 s. They say whether
a gap is in the modes or in the mode choice.

Featurizer criteria: each HiT checkpoint is evaluated on features computed with the criteria it
was trained with (``hit-edge train --criteria``, stored as ``extra.train_config.criteria``;
checkpoints without the key: "centrality"); the windows are featurized once per criteria used.

Constant velocity and constant acceleration (``hit.baselines_kinematic``) are always
added unless ``--no-baselines``. Output: ``DIR/metrics.json`` and ``DIR/metrics.md``
(Markdown tables: RMSE and the rest, then the planner and calibration metrics), the tables on
stdout, and ``DIR/mode_calibration.png`` (above).
"""
from __future__ import annotations

import argparse
import json
import platform
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from hit.baselines_kinematic import KINEMATIC_BASELINES, KinematicConfig
from hit.errors import ConfigError
from hit.losses import bivariate_nll
from hit.metrics import (
    HORIZONS_S,
    MISS_THRESHOLD_M,
    TOP_K_MODES,
    ade,
    fde,
    min_ade,
    min_ade_k,
    min_fde_k,
    miss_rate,
    mode_calibration,
    rmse_at,
)
from hit.checkpoint import load_checkpoint
from hit.model import HiT
from hit.train import (
    SPLIT_NAMES,
    WindowData,
    checkpoint_criteria,
    featurize,
    load_window_data,
    predict,
)


def mixture_nll(traj: np.ndarray, mode_logp: np.ndarray, fut: np.ndarray) -> float:
    """Mean per-step GMM NLL: traj (W,M,F,5), mode_logp (W,M), fut (W,F,2) -> nats per point."""
    t = torch.from_numpy(traj.astype(np.float64))
    y = torch.from_numpy(fut.astype(np.float64))[:, None]  # (W,1,F,2)
    logp = torch.from_numpy(mode_logp.astype(np.float64))[:, :, None]  # (W,M,1)
    ll = torch.logsumexp(logp - bivariate_nll(t, y), dim=1)  # (W,F)
    return float(-ll.mean())


def planner_metrics(modes: np.ndarray, fut: np.ndarray, mode_logp: np.ndarray) -> dict:
    """``min_ade_K``, ``min_fde_K`` [m] and ``miss_rate_K`` [share of windows, minFDE_K > 2.0 m]
    for every K of ``TOP_K_MODES``: modes (W,M,F,2) m, fut (W,F,2) m, mode_logp (W,M) nats (ranks
    the modes). K > M keeps all M modes (a one-mode predictor: its ADE / FDE)."""
    out: dict[str, float] = {}
    for k in TOP_K_MODES:
        out[f"min_ade_{k}"] = min_ade_k(modes, fut, mode_logp, k)
        out[f"min_fde_{k}"] = min_fde_k(modes, fut, mode_logp, k)
        out[f"miss_rate_{k}"] = miss_rate(modes, fut, mode_logp, k, MISS_THRESHOLD_M)
    return out


def trajectory_metrics(pred: np.ndarray, fut: np.ndarray, dt: float, modes: np.ndarray | None = None,
                       mode_logp: np.ndarray | None = None) -> dict:
    """RMSE at 1..5 s, ADE, FDE, minADE for pred (W,F,2) [and all modes (W,M,F,2)] against fut (W,F,2), metres.

    Plus ``planner_metrics`` when the modes can be ranked: for a one-mode prediction (``modes``
    None: ``pred`` is the only mode) or with ``mode_logp`` (W,M) nats; all modes without their
    log-probabilities get no planner keys."""
    rm = rmse_at(pred, fut, dt, HORIZONS_S)
    out: dict[str, Any] = {f"rmse_{int(h)}s": v for h, v in rm.items()}
    out["ade"] = ade(pred, fut)
    out["fde"] = fde(pred, fut)
    out["min_ade"] = min_ade(modes if modes is not None else pred[:, None], fut)
    if modes is None:
        out.update(planner_metrics(pred[:, None], fut, np.zeros((len(pred), 1))))
    elif mode_logp is not None:
        out.update(planner_metrics(modes, fut, mode_logp))
    return out


def calibration_metrics(modes: np.ndarray, fut: np.ndarray, mode_logp: np.ndarray) -> dict:
    """``ece``, ``brier``, ``top_mode_acc`` and ``calibration_bins`` (``hit.metrics.mode_calibration``)
    of modes (W,M,F,2) m with mode_logp (W,M) nats against fut (W,F,2) m; {} for one mode (M = 1)."""
    if modes.shape[1] < 2:
        return {}
    cal = mode_calibration(modes, fut, mode_logp)
    return {"ece": cal["ece"], "brier": cal["brier"], "top_mode_acc": cal["top_mode_acc"],
            "calibration_bins": cal["bins"]}


def mode_diagnostics(traj: np.ndarray, mode_logp: np.ndarray, fut: np.ndarray, label: np.ndarray,
                     dt: float) -> dict:
    """Diagnostics only (never the reported metric): traj (W,M,F,5), mode_logp (W,M), fut (W,F,2) m,
    label (W,) int ground-truth mode 3·lat + lon. Returns RMSE dicts {"1": m, ...} for the oracle
    (ground-truth) mode, the probability-weighted mean of the modes and the most likely mode, the
    fraction of windows whose most likely mode is wrong and their share of the squared error at
    the last horizon."""
    W = len(traj)
    mu = traj[..., :2]
    best = mode_logp.argmax(axis=1)
    ml = mu[np.arange(W), best]
    p = np.exp(mode_logp - mode_logp.max(axis=1, keepdims=True))
    p /= p.sum(axis=1, keepdims=True)
    weighted = (p[:, :, None, None] * mu).sum(axis=1)
    oracle = mu[np.arange(W), label]

    def table(pred):
        return {f"rmse_{int(h)}s": v for h, v in rmse_at(pred, fut, dt, HORIZONS_S).items()}

    wrong = best != label
    k = int(round(HORIZONS_S[-1] / dt)) - 1
    e2 = ((ml[:, k] - fut[:, k]) ** 2).sum(-1)
    return {"oracle_mode": table(oracle), "prob_weighted_mean": table(weighted), "most_likely": table(ml),
            "wrong_mode_fraction": float(wrong.mean()),
            "wrong_mode_sq_error_share_last": float(e2[wrong].sum() / max(e2.sum(), 1e-12))}


def prediction_metrics(traj: np.ndarray, logp: np.ndarray, data: WindowData, dt: float,
                       lat_logits: np.ndarray | None = None, lon_logits: np.ndarray | None = None,
                       diagnostics: bool = False) -> dict:
    """All metrics of predictions traj (W,M,F,5), mode_logp (W,M) against ``data`` (most likely
    predicted mode for RMSE / ADE / FDE). With lat/lon logits (a maneuver-mode model): maneuver,
    lateral and longitudinal accuracy, and with ``diagnostics`` ``"diagnostics"`` (``mode_diagnostics``)."""
    best = logp.argmax(axis=1)  # predicted probabilities only
    ml = traj[np.arange(len(traj)), best, :, :2]
    out = trajectory_metrics(ml, data.fut, dt, traj[..., :2], logp)
    out["nll"] = mixture_nll(traj, logp, data.fut)
    out.update(calibration_metrics(traj[..., :2], data.fut, logp))
    if lat_logits is not None:
        out["maneuver_acc"] = float((best == 3 * data.lat + data.lon).mean())
        out["lat_acc"] = float((lat_logits.argmax(1) == data.lat).mean())
        out["lon_acc"] = float((lon_logits.argmax(1) == data.lon).mean())
        if diagnostics:
            out["diagnostics"] = mode_diagnostics(traj, logp, data.fut, 3 * data.lat + data.lon, dt)
    return out


def model_metrics(model, data: WindowData, batch_size: int = 256, progress: bool = True, name: str = "",
                  diagnostics: bool = False) -> dict:
    """All metrics of one torch predictor on ``data`` (``prediction_metrics`` of its predictions)."""
    t0 = time.perf_counter()
    traj, logp, lat_logits, lon_logits = predict(model, data, batch_size, progress, desc=f"eval {name}")
    out = prediction_metrics(traj, logp, data, model.cfg.dt, lat_logits, lon_logits, diagnostics)
    out["seconds"] = time.perf_counter() - t0
    return out


def evaluate(paths, split: str, checkpoints: dict[str, Path], baselines: bool = True, max_windows: int = 0,
             seed: int = 0, threads: int = 2, progress: bool = True, diagnostics: bool = False) -> dict[str, Any]:
    """Metrics of every checkpoint (and CV/CA) on the same windows; returns the JSON-able report."""
    if split not in (*SPLIT_NAMES, "all"):
        raise ConfigError(f"--split {split!r}: choose from {(*SPLIT_NAMES, 'all')}")
    torch.set_num_threads(threads)
    models = {name: load_checkpoint(p) for name, p in checkpoints.items()}
    criteria = eval_criteria(models)
    used = list(dict.fromkeys(criteria.values()))  # first-seen order
    needs_features = bool(used)  # polar: featurizer
    data = load_window_data(paths, SPLIT_NAMES.get(split), max_windows, seed, needs_features, threads, progress,
                            used[0] if used else "centrality")
    feats = {c: (data.features if i == 0 else featurize(data.hist, data.hist_mask, threads, progress=progress,
                                                          criteria=c)) for i, c in enumerate(used)}
    rows: dict[str, dict] = {}
    if baselines:
        kcfg = KinematicConfig(fut_steps=data.fut.shape[1])
        for name, fn in KINEMATIC_BASELINES.items():
            rows[name.upper()] = trajectory_metrics(fn(data.hist, kcfg), data.fut, kcfg.dt)
    for name, (model, payload) in models.items():
        d = replace(data, features=feats[criteria[name]]) if name in criteria else data
        rows[name] = model_metrics(model, d, progress=progress, name=name, diagnostics=diagnostics)
        rows[name]["checkpoint"] = str(checkpoints[name])
        if name in criteria:
            rows[name]["criteria"] = criteria[name]
        rows[name]["parameters"] = sum(p.numel() for p in model.parameters())
    counts = np.bincount(3 * data.lat + data.lon, minlength=9)
    return {"windows": len(data), "split": split, "paths": [str(p) for p in paths],
            "maneuver_counts": counts.tolist(), "torch": torch.__version__, "python": platform.python_version(),
            "results": rows}


def eval_criteria(models: dict) -> dict[str, str]:
    """Featurizer criteria per featurized model: {name: "centrality" | "kinematic"} for every
    HiT in ``models`` ({name: (model, checkpoint payload)}), read from the checkpoint
    (:func:`hit.train.checkpoint_criteria`); models without features (V-LSTM) are left out."""
    return {name: checkpoint_criteria(payload) for name, (model, payload) in models.items() if isinstance(model, HiT)}


PLANNER_COLUMNS = (*(c for k in TOP_K_MODES for c in (f"min_ade_{k}", f"min_fde_{k}", f"miss_rate_{k}")),
                   "top_mode_acc", "ece", "brier")
PLANNER_HEADS = (*(c for k in TOP_K_MODES for c in (f"minADE K={k}", f"minFDE K={k}", f"miss K={k}")),
                 "top mode correct", "ECE", "Brier")
CALIBRATION_PLOT = "mode_calibration.png"  # the reliability diagram, in --out
_PERCENT = {"maneuver_acc", "top_mode_acc", *(f"miss_rate_{k}" for k in TOP_K_MODES)}


def _cell(report_row: dict, key: str) -> str:
    v = report_row.get(key)
    if v is None:
        return "-"
    return f"{100 * v:.1f} %" if key in _PERCENT else (f"{v:.3f}" if key in ("ece", "brier") else f"{v:.2f}")


def markdown(report: dict) -> str:
    """The report as Markdown: a table of RMSE 1-5 s, ADE, FDE, minADE, NLL, maneuver accuracy,
    then (for reports that have them) the planner metrics over the K most probable modes and the
    calibration of the mode probabilities; "-" where a metric is not defined for a predictor."""
    cols = [*(f"rmse_{int(h)}s" for h in HORIZONS_S), "ade", "fde", "min_ade", "nll", "maneuver_acc"]
    heads = [*(f"RMSE {int(h)} s" for h in HORIZONS_S), "ADE", "FDE", "minADE", "NLL", "man. acc."]
    lines = [f"{report['windows']:,} windows, split `{report['split']}` of "
             + ", ".join(f"`{Path(p).name}`" for p in report["paths"]) + " (metres; NLL nats/point)", "",
             "| predictor | " + " | ".join(heads) + " |", "|---" * (len(heads) + 1) + "|"]
    for name, r in report["results"].items():
        lines.append(f"| {name} | " + " | ".join(_cell(r, c) for c in cols) + " |")
    if any(PLANNER_COLUMNS[0] in r for r in report["results"].values()):
        lines += ["", f"Over the K most probable modes (metres; miss = minFDE > {MISS_THRESHOLD_M:.1f} m, share of "
                  "windows; one-mode predictors: their one mode). Calibration of the mode probabilities: the correct "
                  "mode is the one with the smallest final error, ECE of the top mode's probability over 10 bins, "
                  "Brier over all modes (0..2); \"-\" for one-mode predictors", "",
                  "| predictor | " + " | ".join(PLANNER_HEADS) + " |", "|---" * (len(PLANNER_HEADS) + 1) + "|"]
        for name, r in report["results"].items():
            lines.append(f"| {name} | " + " | ".join(_cell(r, c) for c in PLANNER_COLUMNS) + " |")
    diag = {n: r["diagnostics"] for n, r in report["results"].items() if "diagnostics" in r}
    if diag:
        lines += ["", "Diagnostics only (not the metric): RMSE 1-5 s by how the mode is chosen", "",
                  "| predictor | mode | " + " | ".join(heads[:len(HORIZONS_S)]) + " |",
                  "|---|---" + "|---" * len(HORIZONS_S) + "|"]
        for n, d in diag.items():
            for key, label in (("most_likely", "most likely (the metric)"), ("prob_weighted_mean", "prob.-weighted mean"),
                               ("oracle_mode", "ground-truth mode (oracle)")):
                lines.append(f"| {n} | {label} | " + " | ".join(f"{d[key][f'rmse_{int(h)}s']:.2f}" for h in HORIZONS_S)
                             + " |")
        lines.append("")
        lines += [f"- {n}: the most likely mode is the wrong maneuver in {100 * d['wrong_mode_fraction']:.1f} % of the "
                  f"windows, which hold {100 * d['wrong_mode_sq_error_share_last']:.0f} % of the squared error at "
                  f"{int(HORIZONS_S[-1])} s" for n, d in diag.items()]
    return "\n".join(lines) + "\n"


def _parse_checkpoints(items: list[str]) -> dict[str, Path]:
    out: dict[str, Path] = {}
    for it in items:
        name, _, path = it.rpartition("=") if "=" in it else ("", "", it)
        p = Path(path)
        name = name or (p.parent.name if p.stem in ("best", "last") else p.stem)
        if name in out:
            raise ConfigError(f"--checkpoint name {name!r} given twice; use NAME=PATH")
        out[name] = p
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("paths", nargs="+", type=Path, metavar="WINDOWS.npz", help="windows files (hit-edge data windows)")
    parser.add_argument("--split", default="test", help="train | val | test | all (default %(default)s)")
    parser.add_argument("--checkpoint", action="append", default=[], metavar="[NAME=]PATH",
                        help="a checkpoint from hit-edge train (repeatable); NAME defaults to its directory")
    parser.add_argument("--no-baselines", action="store_true", help="skip constant velocity / acceleration")
    parser.add_argument("--mode-diagnostics", action="store_true",
                        help="also report (apart, not as the metric) RMSE with the ground-truth mode and with the "
                             "probability-weighted mean of the modes")
    parser.add_argument("--max-windows", type=int, default=0, help="seeded random subset, 0 = all")
    parser.add_argument("--seed", type=int, default=0, help="seed of the subset")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--out", type=Path, default=None,
                        help="write metrics.json, metrics.md and (with matplotlib) mode_calibration.png here")
    parser.add_argument("--no-progress", action="store_true")


def run(args: argparse.Namespace) -> int:
    report = evaluate(args.paths, args.split, _parse_checkpoints(args.checkpoint), not args.no_baselines,
                      args.max_windows, args.seed, args.threads, not args.no_progress, args.mode_diagnostics)
    md = markdown(report)
    print(md, end="")
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "metrics.json").write_text(json.dumps(report, indent=1) + "\n")
        (args.out / "metrics.md").write_text(md)
        print(f"wrote {args.out / 'metrics.json'} and {args.out / 'metrics.md'}")
        print(write_calibration_plot(report, args.out / CALIBRATION_PLOT))
    return 0


def write_calibration_plot(report: dict, path: Path) -> str:
    """Write the reliability diagram of ``report``'s multimodal predictors to ``path`` (PNG) when
    there is one and matplotlib is installed; returns the line that says what happened."""
    from hit.eval_plots import calibrated_rows, matplotlib_available, plot_mode_calibration

    if not calibrated_rows(report):
        return f"no multimodal predictor: {path.name} not written"
    if not matplotlib_available():
        return f"matplotlib is not installed (the [plots] extra): {path.name} skipped"
    return f"wrote {plot_mode_calibration(report, path)}"
