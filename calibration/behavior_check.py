"""Does the aggressiveness score mean anything? (issue 3, item 6)

    .venv/bin/python -m calibration.behavior_check --scene runs/demo/us101-seed1 [--calib calib-vN.json]

Reads a SUMO scene written by ``hit-edge sim`` (``tracks.npz`` + ``drivers.csv`` with the
per-vehicle ``label`` and generator ``aggressiveness``), cuts paper-protocol windows
(``hit.data.windows``), featurizes them and averages, per vehicle, the score s of the node that
is that vehicle (as target, node 0, by default; ``--all-nodes`` also counts its appearances as a
neighbour). Reports ROC AUC aggressive vs calm (rank formula) and Spearman's ρ between the mean
score and the generator's aggressiveness, plus the same two figures for each intermediate
quantity of the chain (mean BIE/BFE per criterion, mean step score) so a loss of signal can be
located.
"""
from __future__ import annotations

import argparse
import csv
from pathlib import Path

import numpy as np
from scipy.stats import rankdata, spearmanr

from featurizer.api import featurize_windows
from featurizer.config import Calibration, FeaturizerConfig
from hit.errors import DataFormatError


def roc_auc(pos, neg) -> float:
    """P(score_pos > score_neg) + 0.5 P(tie), by the Mann-Whitney rank formula."""
    pos = np.asarray(pos, float)
    neg = np.asarray(neg, float)
    if len(pos) == 0 or len(neg) == 0:
        return float("nan")
    r = rankdata(np.concatenate([pos, neg]))
    return float((r[:len(pos)].sum() - len(pos) * (len(pos) + 1) / 2) / (len(pos) * len(neg)))


def read_drivers(path):
    """track_id -> (label, aggressiveness, vehicle_class)."""
    out = {}
    try:
        with open(path, newline="") as fh:
            for row in csv.DictReader(fh):
                out[int(row["track_id"])] = (row["label"], float(row["aggressiveness"]), row["vehicle_class"])
    except (OSError, KeyError, ValueError) as exc:
        raise DataFormatError(path, f"cannot read drivers table: {exc}") from exc
    return out


def per_vehicle(values, node_ids, valid, all_nodes=False):
    """Mean of ``values`` (W, N) per track id over valid nodes (node 0 only unless all_nodes)."""
    cols = slice(None) if all_nodes else slice(0, 1)
    ids = node_ids[:, cols].ravel()
    v = values[:, cols].ravel()
    ok = valid[:, cols].ravel() & (ids >= 0)
    sums: dict[int, list[float]] = {}
    for i, x in zip(ids[ok].tolist(), v[ok].tolist()):
        sums.setdefault(i, []).append(x)
    return {i: float(np.mean(xs)) for i, xs in sums.items()}


def separation(means: dict, drivers: dict, cars_only=True):
    ids = [i for i in means if i in drivers and (not cars_only or drivers[i][2] == "car")]
    x = np.array([means[i] for i in ids])
    lab = np.array([drivers[i][0] for i in ids])
    agg = np.array([drivers[i][1] for i in ids])
    auc = roc_auc(x[lab == "aggressive"], x[lab == "calm"])
    rho = float(spearmanr(x, agg).statistic) if len(ids) > 2 else float("nan")
    return auc, rho, len(ids), int((lab == "aggressive").sum()), int((lab == "calm").sum())


def check(scene_dir: Path, calib: Calibration | None = None, all_nodes: bool = False, stride: int = 1,
          cfg: FeaturizerConfig | None = None, windows=None):
    from hit.data.store import load_tracks
    from hit.data.windows import WindowConfig, make_windows

    scene_dir = Path(scene_dir)
    drivers = read_drivers(scene_dir / "drivers.csv")
    tracks = load_tracks(scene_dir / "tracks.npz")
    w = windows if windows is not None else make_windows(tracks, WindowConfig(stride=stride), progress=True)
    f = featurize_windows(w.hist, w.hist_mask, cfg or FeaturizerConfig(), calib)
    valid = f.score_valid
    rows = []
    # the chain, quantity by quantity: where is the signal?
    pres = w.hist_mask
    for name, arr in (("bie", f.bie), ("bfe", f.bfe)):
        for k, crit in enumerate(("D", "C", "E")):
            m = (arr[..., k] * pres).sum(1) / np.maximum(pres.sum(1), 1)
            rows.append((f"mean {name.upper()}({crit})", separation(per_vehicle(m, w.node_ids, valid, all_nodes), drivers)))
    zs = (f.step_score * (f.step_score > 0)).sum(1) / np.maximum((f.step_score > 0).sum(1), 1)
    rows.append(("mean step score z", separation(per_vehicle(zs, w.node_ids, valid, all_nodes), drivers)))
    rows.append(("score s (q-ROFWEBM)", separation(per_vehicle(f.score, w.node_ids, valid, all_nodes), drivers)))
    speed = f.polar[:, -1, :, 2]
    rows.append(("(baseline) speed at t0", separation(per_vehicle(speed, w.node_ids, valid, all_nodes), drivers)))
    return len(w), rows, w


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m calibration.behavior_check", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", type=Path, required=True, help="directory with tracks.npz + drivers.csv")
    ap.add_argument("--calib", type=Path, help="featurizer calibration JSON (default: shipped)")
    ap.add_argument("--all-nodes", action="store_true", help="also average the vehicle's neighbour appearances")
    ap.add_argument("--stride", type=int, default=1, help="window stride in grid steps")
    a = ap.parse_args(argv)
    calib = Calibration.load(a.calib) if a.calib else None
    n, rows, _w = check(a.scene, calib, a.all_nodes, a.stride)
    print(f"{a.scene}: {n} windows (cars only; AUC aggressive vs calm, Spearman vs generator aggressiveness)")
    print(f"{'quantity':28s} {'AUC':>6s} {'rho':>7s}  vehicles (aggr/calm)")
    for name, (auc, rho, nv, na, nc) in rows:
        print(f"{name:28s} {auc:6.3f} {rho:7.3f}  {nv} ({na}/{nc})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
