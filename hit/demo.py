"""`hit-edge demo-offline`: the offline comparison (the main job before the streaming runtime).

``hit-edge demo`` (``edge/demo/cli.py``, what ``make demo`` runs) is the streaming runtime live
over Zenoh; this command is the offline evaluation beside it:

1. simulate a short SUMO freeway scene with heterogeneous, labelled drivers;
2. load the real NGSIM US-101 extract and the scene, cut paper-protocol windows
   (3 s history, 5 s horizon, 5 Hz) and print their statistics;
3. evaluate the shipped HiT (S) (fp32 ONNX, ``hit/weights/hit-s.onnx``, through the
   torch-free runtime path) and the constant-velocity / constant-acceleration baselines
   on the test split of both (RMSE at 1-5 s, ADE, FDE): ``WindowConfig``'s default time split,
   i.e. the last 25 % of each recording's time range after an 8 s guard (``hit.data.split``),
   the period training on these recordings' windows never reads.

Everything stays on this machine; nothing is downloaded.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from hit import metrics, paths
from hit.baselines_kinematic import KINEMATIC_BASELINES, KinematicConfig
from hit.data import stats
from hit.data.loaders import load
from hit.data.split import TEST
from hit.data.windows import WindowConfig, Windows, make_windows


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, default=Path("runs/demo"),
                        help="where the simulated scene is written (default: %(default)s)")
    parser.add_argument("--sim-minutes", type=float, default=2.0,
                        help="simulated minutes of the SUMO scene (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=7,
                        help="SUMO and driver seed (default: %(default)s; hit/weights/MODEL_CARD.md lists the "
                             "scenes the shipped weights were trained, validated and tested on)")
    parser.add_argument("--data", type=Path, default=None,
                        help="real recording to evaluate on (default: the shipped NGSIM US-101 extract, data/)")


def baseline_rows(name: str, w: Windows, dt: float) -> list[str]:
    """Markdown rows of the kinematic baselines on the test split of windows ``w``."""
    test = w.take(w.split == TEST)
    rows = []
    for model, fn in KINEMATIC_BASELINES.items():
        pred = fn(test.hist, KinematicConfig(dt=dt, fut_steps=test.fut.shape[1]))
        r = metrics.rmse_at(pred, test.fut, dt=dt)
        cells = " | ".join(f"{r[h]:.2f}" for h in metrics.HORIZONS_S)
        rows.append(f"| {name} | {model} | {len(test)} | {cells} | "
                    f"{metrics.ade(pred, test.fut):.2f} | {metrics.fde(pred, test.fut):.2f} |")
    return rows


def onnx_rows(name: str, w: Windows, onnx_path: Path, dt: float, batch: int = 512) -> list[str]:
    """Markdown row of the shipped HiT (S) fp32 ONNX model on the test split of ``w``:
    the most likely predicted mode per window (never the true maneuver), torch-free path
    (featurizer -> ``edge.assemble.model_inputs_np`` -> ONNX Runtime)."""
    from edge.assemble import model_inputs_np
    from edge.predictor import OnnxPredictor
    from featurizer.api import featurize_windows

    test = w.take(w.split == TEST)
    predictor = OnnxPredictor(onnx_path)
    best = np.zeros(test.fut.shape, np.float32)
    for lo in range(0, len(test), batch):
        part = test.take(np.arange(lo, min(lo + batch, len(test))))
        n = int((part.node_ids >= 0).sum(axis=1).max())  # absent slots trail; the model ignores them
        hist, mask = np.ascontiguousarray(part.hist[:, :, :n]), np.ascontiguousarray(part.hist_mask[:, :, :n])
        inputs = model_inputs_np({"hist": hist, "hist_mask": mask}, featurize_windows(hist, mask))
        traj, probs = predictor.predict(inputs)
        best[lo:lo + len(part)] = traj[np.arange(len(part)), probs.argmax(axis=1), :, :2]
    r = metrics.rmse_at(best, test.fut, dt=dt)
    cells = " | ".join(f"{r[h]:.2f}" for h in metrics.HORIZONS_S)
    return [f"| {name} | HiT (S) fp32 ONNX | {len(test)} | {cells} | "
            f"{metrics.ade(best, test.fut):.2f} | {metrics.fde(best, test.fut):.2f} |"]


def run(args: argparse.Namespace) -> int:
    from hit.sim.generate import generate_scene
    from hit.sim.scenario import SceneConfig

    t_start = time.perf_counter()
    real = args.data or paths.us101_extract()
    cfg = WindowConfig()

    print(f"[1/3] simulating {args.sim_minutes:g} min of the us101 layout (seed {args.seed}) ...")
    scene = generate_scene(SceneConfig(layout="us101", seed=args.seed, minutes=args.sim_minutes),
                           out_dir=args.out / f"us101-seed{args.seed}")
    print(f"      {scene.tracks_path}: {len(scene.tracks)} rows, {scene.tracks.n_tracks()} vehicles")

    print("[2/3] windows (3 s history, 5 s horizon, 5 Hz):")
    table = []
    for path in (Path(real), scene.tracks_path):
        tracks, report = load(path)
        w = make_windows(tracks, cfg, progress=False)
        print(stats.format_text(stats.to_dict(stats.summarize(path, tracks, report, w, cfg.dt, cfg.time_tol))))
        table += baseline_rows(path.name, w, cfg.dt)
        if paths.FP32_ONNX.is_file():
            table += onnx_rows(path.name, w, paths.FP32_ONNX, cfg.dt)

    print("[3/3] the shipped HiT (S) and the kinematic baselines on the test split (the last 25 % of each "
          "recording's time; RMSE in m):")
    print("| data | model | windows | 1 s | 2 s | 3 s | 4 s | 5 s | ADE | FDE |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    print("\n".join(table))
    print(f"demo finished in {time.perf_counter() - t_start:.1f} s")
    return 0
