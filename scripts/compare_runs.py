"""Does a second run of scripts/train_all.sh reproduce the first? (The bar: within ±3 %.)

    .venv/bin/python scripts/compare_runs.py runs/train-v3 runs/repro [--tol 3] [--md OUT.md]

Reads ``test-report.json`` of both run directories (written by ``scripts/model_card.py card``) and,
for every model file present in both, on both test sets, the RMSE at 1-5 s (metres, most likely predicted mode). Prints a
Markdown table of the relative change per model and test set (worst horizon) and exits 0 only if
every change is within ``--tol`` per cent.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

SETS = {"us101": "US-101 temporal test", "sim": "SUMO held-out family"}
HORIZONS = (1, 2, 3, 4, 5)


def worst_changes(run_a: Path, run_b: Path) -> list[tuple[str, str, float, int]]:
    """[(test set, model, worst relative change in %, at which horizon s)] for models in both runs."""
    out = []
    rep_a = json.loads((run_a / "test-report.json").read_text())["test_sets"]
    rep_b = json.loads((run_b / "test-report.json").read_text())["test_sets"]
    for d, name in SETS.items():
        a, b = rep_a[d]["results"], rep_b[d]["results"]
        for model in a:
            if model not in b or f"rmse_{HORIZONS[0]}s" not in a[model]:
                continue
            rel = [100.0 * (b[model][f"rmse_{t}s"] / a[model][f"rmse_{t}s"] - 1.0) for t in HORIZONS]
            k = max(range(len(rel)), key=lambda i: abs(rel[i]))
            out.append((name, model, rel[k], HORIZONS[k]))
    return out


def markdown(rows, tol: float, run_a: Path, run_b: Path) -> str:
    lines = [f"RMSE of `{run_b}` against `{run_a}` (most likely mode, 1-5 s; worst horizon):", "",
             "| test set | model | worst change | at | within ±%g %% |" % tol, "|---|---|---|---|---|"]
    lines += [f"| {s} | {m} | {r:+.2f} % | {t} s | {'yes' if abs(r) <= tol else '**no**'} |" for s, m, r, t in rows]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run_a", type=Path, help="the reference run directory (e.g. the one the card was made from)")
    p.add_argument("run_b", type=Path, help="the repeated run")
    p.add_argument("--tol", type=float, default=3.0, help="allowed relative change, per cent (default %(default)s)")
    p.add_argument("--md", type=Path, default=None, help="also write the table to this file")
    args = p.parse_args(argv)
    try:
        rows = worst_changes(args.run_a, args.run_b)
    except (OSError, KeyError, ValueError) as exc:
        print(f"compare_runs: error: {exc}", file=sys.stderr)
        return 2
    if not rows:
        print("compare_runs: error: no model is in both runs", file=sys.stderr)
        return 2
    text = markdown(rows, args.tol, args.run_a, args.run_b)
    print(text, end="")
    if args.md is not None:
        args.md.write_text(text)
    return 0 if all(abs(r) <= args.tol for _, _, r, _ in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
