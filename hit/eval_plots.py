"""Plots of ``hit-edge eval`` reports: the reliability diagram of the mode probabilities.

Numpy only; matplotlib (the optional ``[plots]`` extra) is imported inside the plotting function,
so importing this module never needs it and ``hit.eval`` can say "skipped" when it is missing.
"""
from __future__ import annotations

import importlib.util
from pathlib import Path

from hit.errors import HitEdgeError


def matplotlib_available() -> bool:
    """True when matplotlib can be imported (the ``[plots]`` extra is installed)."""
    return importlib.util.find_spec("matplotlib") is not None


def calibrated_rows(report: dict) -> dict[str, dict]:
    """{predictor: its ``calibration_bins``} of the rows of ``report["results"]`` (an
    ``hit.eval.evaluate`` report) that have them: the multimodal predictors, in report order."""
    return {name: r["calibration_bins"] for name, r in report.get("results", {}).items() if "calibration_bins" in r}


def plot_mode_calibration(report: dict, path) -> Path:
    """Reliability diagram of every multimodal predictor in ``report`` to ``path`` (PNG).

    Left: per confidence bin (``hit.metrics.reliability_bins``: the top mode's probability, 10
    equal-width bins) the share of windows whose top mode is the correct one (the mode of smallest
    final error) against the bin's mean confidence, one line per predictor (its ECE in the legend),
    and the diagonal of perfect calibration. Right: the share of windows in each bin. Empty bins are
    left out. ``HitEdgeError`` if no row has calibration bins; ImportError without matplotlib."""
    rows = calibrated_rows(report)
    if not rows:
        raise HitEdgeError("the report has no multimodal predictor with calibration bins to plot")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, axn) = plt.subplots(1, 2, figsize=(10, 4.5), gridspec_kw={"width_ratios": [1.3, 1]})
    ax.plot([0, 1], [0, 1], color="0.6", ls="--", lw=1, label="perfectly calibrated")
    for name, b in rows.items():
        full = [i for i, n in enumerate(b["count"]) if n > 0]
        ece = report["results"][name].get("ece")
        label = name if ece is None else f"{name} (ECE {ece:.3f})"
        ax.plot([b["confidence"][i] for i in full], [b["accuracy"][i] for i in full], marker="o", ms=4, label=label)
        total = sum(b["count"])
        mids = [(lo + hi) / 2 for lo, hi in zip(b["edges"][:-1], b["edges"][1:])]
        axn.plot(mids, [n / total for n in b["count"]], marker="o", ms=3, label=name)
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_xlabel("top mode's probability (bin mean)")
    ax.set_ylabel("share of windows whose top mode is the correct one")
    ax.set_title("mode calibration (correct = smallest final error)", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper left")
    axn.set_xlim(0, 1)
    axn.set_xlabel("top mode's probability (bin centre)")
    axn.set_ylabel("share of windows in the bin")
    axn.grid(alpha=0.3)
    windows = report.get("windows")
    fig.suptitle(f"hit-edge eval, split {report.get('split', '?')}" + (f", {windows:,} windows" if windows else ""),
                 fontsize=10)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
