"""Write the ``hit-edge profile`` results: CSV, Markdown tables and PNG plots.

Rows are flat dicts (one per variant) with keys ``variant, prune, precision, method,
parameters, size_kib, int8_matmul, {ds}_{metric}`` (ds a ``DATASETS`` key: ``us101_val``, the US-101
extract's validation period, or ``sim_val``, the SUMO validation scenes; metrics
``rmse_1s..rmse_5s, ade, fde, min_ade, nll, maneuver_acc``; metres, nats/point, fraction)
and ``lat_b{B}_t{T}_{median,p99}_ms``.
"""
from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from hit.metrics import HORIZONS_S

RMSE_KEYS = tuple(f"rmse_{int(h)}s" for h in HORIZONS_S)
#: the profile's validation sets (split 1 of each file; the profile never reads a test split)
DATASETS = {"us101_val": "US-101 extract, validation period (split 1)",
            "sim_val": "SUMO validation scenes (split 1)"}
SELECT_ON = "us101_val"  # the set the shipped int8 file is chosen on (calibration.profile.choose_default)


def write_csv(rows: list[dict], path) -> Path:
    """All rows, union of keys in first-seen order, to ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    keys: list[str] = []
    for r in rows:
        keys += [k for k in r if k not in keys]
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})
    return path


def _f(v, fmt="{:.2f}") -> str:
    return "-" if v is None or (isinstance(v, float) and not np.isfinite(v)) else fmt.format(v)


def accuracy_table(rows: list[dict], ds: str, ref: dict | None, tol: float) -> str:
    """Markdown: RMSE 1-5 s (and its change vs ``ref``), ADE, FDE, maneuver accuracy on ``ds``."""
    head = ["variant", *(f"RMSE {int(h)} s" for h in HORIZONS_S), "max ΔRMSE vs fp32", "ADE", "FDE",
            "man. acc.", "params", "size"]
    lines = ["| " + " | ".join(head) + " |", "|---" * len(head) + "|"]
    for r in rows:
        if f"{ds}_rmse_1s" not in r:
            continue
        delta = "-"
        if ref is not None and r is not ref:
            d = max(r[f"{ds}_{k}"] / ref[f"{ds}_{k}"] - 1.0 for k in RMSE_KEYS)
            delta = f"{100 * d:+.2f} %" + (" ✓" if d <= tol else "")
        cells = [r["variant"], *(_f(r[f"{ds}_{k}"], "{:.3f}") for k in RMSE_KEYS), delta,
                 _f(r[f"{ds}_ade"], "{:.3f}"), _f(r[f"{ds}_fde"], "{:.3f}"),
                 _f(100 * r[f"{ds}_maneuver_acc"], "{:.1f} %"), f"{r['parameters']:,}", f"{r['size_kib']:.0f} KiB"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def latency_table(rows: list[dict], batches, threads) -> str:
    """Markdown: median / p99 ms per (batch, threads)."""
    head = ["variant", *(f"B={b}, {t} thr" for b in batches for t in threads)]
    lines = ["| " + " | ".join(head) + " |", "|---" * len(head) + "|"]
    for r in rows:
        cells = [r["variant"]]
        for b in batches:
            for t in threads:
                m, p = r.get(f"lat_b{b}_t{t}_median_ms"), r.get(f"lat_b{b}_t{t}_p99_ms")
                cells.append("-" if m is None else f"{m:.2f} / {p:.2f}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot_rmse(rows: list[dict], path) -> Path:
    """RMSE vs horizon per variant, one panel per dataset."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    dss = [ds for ds in DATASETS if any(f"{ds}_rmse_1s" in r for r in rows)]
    fig, axes = plt.subplots(1, len(dss), figsize=(6 * len(dss), 4.5), squeeze=False)
    for ax, ds in zip(axes[0], dss):
        for r in rows:
            if f"{ds}_rmse_1s" in r:
                ls = "-" if r["precision"].startswith("fp32") else "--"
                ax.plot(HORIZONS_S, [r[f"{ds}_{k}"] for k in RMSE_KEYS], ls, marker="o", ms=3, label=r["variant"])
        ax.set_xlabel("horizon [s]")
        ax.set_ylabel("RMSE, most likely mode [m]")
        ax.set_title(DATASETS[ds])
        ax.grid(alpha=0.3)
    axes[0][-1].legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_accuracy_latency(rows: list[dict], path, batch: int, threads) -> Path:
    """RMSE at 5 s on the ``SELECT_ON`` set (US-101 validation) vs median latency at ``batch`` (one marker per
    thread count)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.8))
    markers = {1: "o", 2: "s"}
    for t in threads:
        xs, ys, names = [], [], []
        for r in rows:
            m = r.get(f"lat_b{batch}_t{t}_median_ms")
            if m is not None and f"{SELECT_ON}_rmse_5s" in r:
                xs.append(m)
                ys.append(r[f"{SELECT_ON}_rmse_5s"])
                names.append(r["variant"])
        ax.scatter(xs, ys, marker=markers.get(t, "^"), label=f"{t} thread(s)")
        for x, y, n in zip(xs, ys, names):
            ax.annotate(n, (x, y), fontsize=6, xytext=(3, 3), textcoords="offset points")
    ax.set_xlabel(f"median latency per call, batch {batch} x 25 nodes [ms]")
    ax.set_ylabel(f"RMSE at 5 s, {DATASETS[SELECT_ON]} [m]")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
