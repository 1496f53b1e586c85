"""The test sets, read once: every shipped model file scored on both test sets for the model card.

``evaluate_shipped(run_dir, weights_dir)`` loads the two test sets of a training run
(``scripts/train_all.sh``) -- the US-101 extract's temporal test period (split 2 of
``w-us101.npz``) and the held-out SUMO layout family (``w-sim-test.npz``) -- and scores CV, CA and
every shipped file on them: the PyTorch checkpoints (HiT (S), -BA, V-LSTM, the scene-level
variants, the pruned ones) and the int8 ONNX files (``calibration.profile_eval.onnx_predict``),
both with ``hit.eval.prediction_metrics``. Nothing else in the project reads a test split to
make a choice; ``scripts/model_card.py`` writes what this returns into the card.

Graphs that decode only their 3 most probable modes (the scene-level ONNX files) are scored on
those 3 modes with their probabilities renormalised over them (what the runtime publishes): their
minADE/minFDE/miss over 9 modes are undefined (None), and their NLL, ECE and Brier are those of
the 3-mode distribution.

Per-window squared errors at 1-5 s of every checkpoint are kept too (``sq_err``, (W, 5) m^2,
most likely mode) for the seed comparison (``hit.bootstrap``), with each window's cluster (its
target vehicle) in ``clusters``. ``fingerprint`` is the RMSE at 1-5 s of every file on the first
``FINGERPRINT_WINDOWS`` US-101 test windows: ``tests/test_model_card.py`` recomputes it from the
files in ``hit/weights`` and fails when the card's numbers did not come from them.
"""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from hit.metrics import HORIZONS_S, rmse_at
from hit.paths import file_sha256 as sha256
from hit.protocol import PAPER

FINGERPRINT_WINDOWS = 128
TEST_SETS = {"us101": ("w-us101.npz", "US-101 extract, temporal test period"),
             "sim": ("w-sim-test.npz", "SUMO, held-out layout family")}
TEST_SPLIT = 2


def load_test_set(path: Path, criteria: tuple[str, ...], threads: int = 2, progress: bool = False,
                  max_windows: int = 0) -> dict:
    """The test split of one windows file, featurized once per featurizer criteria:
    ``{"data": WindowData, "features": {criteria: dict}}``."""
    from hit.train import featurize, load_window_data  # noqa: PLC0415 (torch)

    data = load_window_data([path], TEST_SPLIT, max_windows, 0, False, threads, progress)
    feats = {c: featurize(data.hist, data.hist_mask, threads, progress=progress, criteria=c) for c in criteria}
    return {"data": data, "features": feats}


def _clusters(data) -> np.ndarray:
    """(W,) int64 cluster of each window: its target vehicle within its recording."""
    keys = np.char.add(np.char.add(data.source.astype(str), "#"), data.node_ids[:, 0].astype(str))
    return np.unique(keys, return_inverse=True)[1].astype(np.int64)


def _sq_err(ml: np.ndarray, fut: np.ndarray, dt: float = PAPER.dt_s) -> np.ndarray:
    """(W, 5) squared displacement of the most likely mode at 1-5 s, m^2."""
    k = [int(round(h / dt)) - 1 for h in HORIZONS_S]
    return ((ml[:, k] - fut[:, k]) ** 2).sum(-1)


def onnx_metrics(path: Path, data, threads: int = 2) -> tuple[dict, np.ndarray]:
    """Metrics of one ONNX file (see the module doc for 3-mode graphs) and its most likely mode (W, F, 2)."""
    from calibration.profile_eval import onnx_predict  # noqa: PLC0415
    from hit.eval import prediction_metrics  # noqa: PLC0415

    traj, logp = onnx_predict(path, data, threads=threads)
    decoded = np.isfinite(traj[:, :, 0, 0])  # (W, M)
    m = int(decoded[0].sum())
    if not np.all(decoded.sum(1) == m):
        raise ValueError(f"{path}: windows decode different numbers of modes")
    if m < traj.shape[1]:  # keep the decoded modes, probabilities renormalised over them
        idx = np.argsort(~decoded, axis=1, kind="stable")[:, :m]
        traj = np.take_along_axis(traj, idx[:, :, None, None], axis=1)
        logp = np.take_along_axis(logp, idx, axis=1).astype(np.float64)
        logp = logp - np.logaddexp.reduce(logp, axis=1, keepdims=True)
    out = prediction_metrics(traj, logp, data, PAPER.dt_s)
    if m < PAPER.n_modes:
        for key in [k for k in out if k.endswith(f"_{PAPER.n_modes}")] + ["min_ade"]:
            out[key] = None
    out["decoded_modes"] = m
    return out, _most_likely(traj, logp)


def _most_likely(traj: np.ndarray, logp: np.ndarray) -> np.ndarray:
    """(W, F, 2) the most likely mode's positions."""
    return traj[np.arange(len(traj)), logp.argmax(axis=1), :, :2]


def checkpoint_predictions(path: Path, test: dict):
    """(model, data, traj (W,M,F,5), mode_logp (W,M), lat_logits, lon_logits) of one checkpoint on a
    test set (``load_test_set``), its featurizer criteria's features in ``data``."""
    from hit.checkpoint import load_checkpoint  # noqa: PLC0415
    from hit.model import HiT  # noqa: PLC0415
    from hit.train import checkpoint_criteria, predict  # noqa: PLC0415

    model, payload = load_checkpoint(path)
    data = test["data"]
    if isinstance(model, HiT):
        data = replace(data, features=test["features"][checkpoint_criteria(payload)])
    return (model, data, *predict(model, data))


def checkpoint_most_likely(path: Path, test: dict) -> np.ndarray:
    """(W, F, 2) the most likely mode of one checkpoint on a test set."""
    _, _, traj, logp, _, _ = checkpoint_predictions(path, test)
    return _most_likely(traj, logp)


def checkpoint_metrics(path: Path, test: dict) -> tuple[dict, np.ndarray]:
    """``hit.eval.prediction_metrics`` of one checkpoint on a test set and its most likely mode (W, F, 2)."""
    from hit.eval import prediction_metrics  # noqa: PLC0415

    model, data, traj, logp, lat, lon = checkpoint_predictions(path, test)
    out = prediction_metrics(traj, logp, data, model.cfg.dt, lat, lon)
    out["parameters"] = sum(p.numel() for p in model.parameters())
    return out, _most_likely(traj, logp)


def evaluate_shipped(run_dir: Path, files: dict[str, Path], threads: int = 2, progress: bool = True,
                     max_windows: int = 0) -> dict:
    """Every file of ``files`` ({name: .pt or .onnx path}) and CV / CA on both test sets of
    ``run_dir``. Returns ``{"test_sets": {key: {"title", "path", "windows", "results": {name:
    metrics}}}, "sha256": {name: hex}, "fingerprint": {name: [rmse 1-5 s]}, "sq_err": {set: {name:
    (W, 5)}}, "clusters": {set: (W,)}}`` (the last two are numpy arrays, not written to the card)."""
    from tqdm import tqdm  # noqa: PLC0415

    from hit.baselines_kinematic import KINEMATIC_BASELINES, KinematicConfig  # noqa: PLC0415
    from hit.eval import trajectory_metrics  # noqa: PLC0415
    from hit.train import checkpoint_criteria  # noqa: PLC0415
    from hit.checkpoint import load_checkpoint  # noqa: PLC0415

    crit = sorted({checkpoint_criteria(load_checkpoint(p)[1]) for p in files.values() if Path(p).suffix == ".pt"}
                  | {"centrality"})
    report: dict = {"test_sets": {}, "sha256": {n: sha256(p) for n, p in files.items()}, "fingerprint": {},
                    "sq_err": {}, "clusters": {}}
    for key, (fname, title) in TEST_SETS.items():
        test = load_test_set(Path(run_dir) / fname, tuple(crit), threads, progress, max_windows)
        data = test["data"]
        rows: dict[str, dict] = {}
        kcfg = KinematicConfig(fut_steps=data.fut.shape[1])
        for bname, fn in KINEMATIC_BASELINES.items():
            rows[bname.upper()] = trajectory_metrics(fn(data.hist, kcfg), data.fut, kcfg.dt)
        report["sq_err"][key] = {}
        for name, path in tqdm(files.items(), desc=f"test set {key}", unit="model", disable=not progress):
            path = Path(path)
            if path.suffix == ".onnx":
                d = replace(data, features=test["features"]["centrality"])
                rows[name], ml = onnx_metrics(path, d, threads)
            else:
                rows[name], ml = checkpoint_metrics(path, test)
            rows[name]["file"] = path.name
            report["sq_err"][key][name] = _sq_err(ml, data.fut)
            if key == "us101":
                n = FINGERPRINT_WINDOWS
                report["fingerprint"][name] = list(rmse_at(ml[:n], data.fut[:n]).values())
        report["clusters"][key] = _clusters(data)
        report["test_sets"][key] = {"title": title, "path": str(Path(run_dir) / fname), "windows": len(data),
                                    "sources": sorted(set(data.source.tolist())), "results": rows}
    return report
