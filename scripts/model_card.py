"""Ship the weights trained by scripts/train_all.sh and write hit/weights/MODEL_CARD.md.

    .venv/bin/python scripts/model_card.py ship [RUN_DIR]   copy each model's best.pt into hit/weights/
                                                            and export the fp32 ONNX graphs
    bash scripts/derive_weights.sh                          pruned and int8 files, chosen on validation
    .venv/bin/python scripts/model_card.py card [RUN_DIR]   read the test sets once: score every shipped
                                                            file, write MODEL_CARD.md and card-metrics.json
    .venv/bin/python scripts/model_card.py render [RUN_DIR] re-write the card's text from card-metrics.json
                                                            (reads no test split)

``card`` is the only step of the recipe that reads a test split (``calibration.card_eval``). It
writes ``hit/weights/card-metrics.json`` (every number of the card, the sha256 of every file scored,
a fingerprint that ``tests/test_model_card.py`` recomputes from the shipped files) and
``RUN_DIR/test-report.json`` (the same, for ``scripts/compare_runs.py``). RUN_DIR defaults to
runs/train. With ``SEEDS`` runs in RUN_DIR/seed-N (``SEEDS="1 2" bash scripts/train_all.sh``) the
card adds the behavior module's effect over 3 training seeds with a cluster-bootstrap interval
(``hit.bootstrap``); with RUN_DIR/finetune/report.json (``scripts/finetune_example.sh``) the
fine-tuning example.
"""
from __future__ import annotations

import json
import shutil
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
from calibration.card_eval import evaluate_shipped  # noqa: E402
from hit.paths import file_sha256 as sha256  # noqa: E402
from scripts.scene_plan import load_plan  # noqa: E402

WEIGHTS = ROOT / "hit" / "weights"
ARTIFACTS = {"hit": "hit-s.pt", "hit-ba": "hit-s-ba.pt", "vlstm": "vlstm.pt", "hit-scene": "hit-s-scene.pt",
             "hit-scene-strided": "hit-s-scene-strided.pt"}
LABELS = {"hit-s.pt": "HiT (S)", "hit-s-ba.pt": "-BA", "vlstm.pt": "V-LSTM", "hit-s-scene.pt": "scene-level",
          "hit-s-scene-strided.pt": "strided scene-level"}
SCENE_ONNX = "hit-s-scene.onnx"  # the scene-level variant's fp32 runtime graph (each agent encoded once per frame)
SCENE_DECODE_MODES = 3  # its decoder runs the 3 most probable of the 9 modes (quant.export decode_modes)
RUNTIME_INT8 = "hit-s-scene-strided-int8.onnx"  # edge's default model (hit.paths.RUNTIME_ONNX)
HORIZONS = (1, 2, 3, 4, 5)
RMSE_COLS = [f"rmse_{h}s" for h in HORIZONS] + ["ade", "fde"]
PLANNER_COLS = ["min_ade_3", "min_fde_3", "miss_rate_3", "min_ade_9", "min_fde_9", "miss_rate_9", "nll", "ece",
                "brier"]
HEADS = {**{f"rmse_{h}s": f"RMSE {h} s" for h in HORIZONS}, "ade": "ADE", "fde": "FDE",
         "min_ade_3": "minADE 3", "min_fde_3": "minFDE 3", "miss_rate_3": "miss 3", "min_ade_9": "minADE 9",
         "min_fde_9": "minFDE 9", "miss_rate_9": "miss 9", "nll": "NLL", "ece": "ECE", "brier": "Brier"}


# ------------------------------------------------------------------------------------ ship
def ship(run_dir: Path, out: Path = WEIGHTS) -> int:
    """Copy each run's ``best.pt`` to its shipped name; export ``hit-s.onnx`` and ``hit-s-scene.onnx``."""
    from quant.export import export_checkpoint  # noqa: PLC0415 (torch only here)

    for name, fname in ARTIFACTS.items():
        shutil.copyfile(run_dir / name / "best.pt", out / fname)
        print(f"{run_dir / name / 'best.pt'} -> {out / fname}")
    # the per-target graph with ONNX GRU ops; the NPU-friendly exports unroll them
    export_checkpoint(out / "hit-s.pt", out / "hit-s.onnx", unroll=False)
    export_checkpoint(out / ARTIFACTS["hit-scene"], out / SCENE_ONNX, decode_modes=SCENE_DECODE_MODES)
    print(f"exported {out / 'hit-s.onnx'}, {out / SCENE_ONNX}; next: bash scripts/derive_weights.sh")
    return 0


# ------------------------------------------------------------------------------------ facts
def checkpoint_payload(path: Path) -> dict:
    from hit.checkpoint import load_checkpoint  # noqa: PLC0415

    return load_checkpoint(path)[1]


def scored_files(out: Path = WEIGHTS) -> dict[str, Path]:
    """Every shipped model file the card scores: the checkpoints (trained and pruned) and the
    int8 ONNX files (the fp32 ONNX graphs equal their checkpoints to 1e-5, tests/test_shipped_weights.py)."""
    pts = sorted(p for p in out.glob("*.pt"))
    onnx = sorted(p for p in out.glob("*-int8.onnx"))
    return {p.name: p for p in pts + onnx}


def onnx_source(path: Path) -> str:
    from quant.int8 import metadata  # noqa: PLC0415

    return metadata(path).get("hit_edge.source_checkpoint", "?")


def split_facts(run_dir: Path) -> dict:
    """Window counts per split of each windows file and the US-101 time periods."""
    from hit.data.windows import load_windows  # noqa: PLC0415

    facts = {}
    for name in ("w-sim-train.npz", "w-sim-val.npz", "w-sim-test.npz", "w-us101.npz"):
        w = load_windows(run_dir / name)
        facts[name] = {"counts": np.bincount(w.split, minlength=3).tolist(), "sources": list(w.sources),
                       "split_info": w.split_info, "guard_drops": int(sum(v for k, v in w.drops.items() if "guard" in k))}
    return facts


# ------------------------------------------------------------------------------------ tables
def _fmt(key: str, v) -> str:
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "-"
    if key.startswith("miss_rate"):
        return f"{100 * v:.1f} %"
    if key in ("ece", "brier"):
        return f"{v:.3f}"
    return f"{v:.2f}"


def metrics_tables(test_set: dict) -> str:
    """The two Markdown tables of one test set: RMSE / ADE / FDE, then the planner metrics."""
    res = test_set["results"]
    out = []
    for cols in (RMSE_COLS, PLANNER_COLS):
        out += ["| predictor | " + " | ".join(HEADS[c] for c in cols) + " |", "|---|" + "---|" * len(cols)]
        for name, row in res.items():
            out.append(f"| {name} | " + " | ".join(_fmt(c, row.get(c)) for c in cols) + " |")
        out.append("")
    return "\n".join(out).strip()


def rel(a: float, b: float) -> float:
    return 100.0 * (a / b - 1.0)


def int8_rows(report: dict, out: Path = WEIGHTS) -> tuple[str, list[tuple[str, float]]]:
    """Each int8 file against its fp32 source checkpoint, per horizon and test set; and the worst
    change of each (file, test set)."""
    lines = ["| int8 file | fp32 source | test set | " + " | ".join(f"{h} s" for h in HORIZONS) + " |",
             "|---|---|---|" + "---|" * len(HORIZONS)]
    worst = []
    for f in sorted(p.name for p in out.glob("*-int8.onnx")):
        src = onnx_source(out / f)
        for key, ts in report["test_sets"].items():
            a, b = ts["results"][f], ts["results"].get(src)
            if b is None:
                continue
            d = [rel(a[f"rmse_{h}s"], b[f"rmse_{h}s"]) for h in HORIZONS]
            worst.append((f"{f} on {ts['title']}", max(d)))
            lines.append(f"| `{f}` | `{src}` | {ts['title']} | " + " | ".join(f"{x:+.2f} %" for x in d) + " |")
    return "\n".join(lines), worst


def _mark(ok: bool) -> str:
    return "**met**" if ok else "**not met**"


def acceptance(report: dict, out: Path = WEIGHTS) -> str:
    """The generalization checks, computed from the test report."""
    us, sim = report["test_sets"]["us101"]["results"], report["test_sets"]["sim"]["results"]
    lines = []
    for f in (RUNTIME_INT8, "hit-s.pt"):
        if f not in us:
            continue
        u, cu = us[f], us["CV"]
        r = {h: rel(u[f"rmse_{h}s"], cu[f"rmse_{h}s"]) for h in HORIZONS}
        lines.append(f"- `{f}`, US-101 temporal test: {r[5]:+.1f} % against CV at 5 s (need <= -6 %) {_mark(r[5] <= -6)}; "
                     f"{r[1]:+.1f} / {r[2]:+.1f} / {r[3]:+.1f} % at 1 / 2 / 3 s (need <= -10 %) "
                     f"{_mark(max(r[1], r[2], r[3]) <= -10)}.")
        s, cs = sim[f], sim["CV"]
        r5 = rel(s["rmse_5s"], cs["rmse_5s"])
        lines.append(f"- `{f}`, SUMO held-out family: {r5:+.1f} % against CV at 5 s (need <= -35 %) {_mark(r5 <= -35)}.")
    _, worst = int8_rows(report, out)
    for what, w in worst:
        if what.startswith(RUNTIME_INT8):
            lines.append(f"- `{what}`: worst horizon {w:+.2f} % against its fp32 source (need <= +2 %) {_mark(w <= 2)}.")
    return "\n".join(lines)


def seed_study(run_dir: Path, report: dict, out: Path = WEIGHTS) -> dict:
    """HiT (S) against -BA over every training seed present (seed 0 = the shipped files), with a
    cluster-bootstrap 95 % interval of the relative RMSE difference per horizon (``hit.bootstrap``).
    Returns ``{"seeds": [...], test set: {rmse_a, rmse_b, diff, lo, hi, per_seed: {model: [[h]]}}}``
    ({} without seed runs)."""
    from calibration.card_eval import _clusters, _sq_err, checkpoint_most_likely, load_test_set  # noqa: PLC0415
    from hit.bootstrap import paired_rmse_difference  # noqa: PLC0415

    seeds = sorted(int(p.name.split("-")[1]) for p in run_dir.glob("seed-*") if (p / "hit" / "best.pt").exists()
                   and (p / "hit-ba" / "best.pt").exists())
    if not seeds:
        return {}
    paths = {"hit": [out / "hit-s.pt"] + [run_dir / f"seed-{s}" / "hit" / "best.pt" for s in seeds],
             "hit-ba": [out / "hit-s-ba.pt"] + [run_dir / f"seed-{s}" / "hit-ba" / "best.pt" for s in seeds]}
    study: dict = {"seeds": [0, *seeds]}
    for key, ts in report["test_sets"].items():
        test = load_test_set(Path(ts["path"]), ("centrality",))
        sq = {m: np.stack([_sq_err(checkpoint_most_likely(p, test), test["data"].fut) for p in ps])
              for m, ps in paths.items()}
        res = paired_rmse_difference(sq["hit"], sq["hit-ba"], _clusters(test["data"]))
        study[key] = {k: v.tolist() for k, v in res.items()}
        study[key]["per_seed"] = {m: np.sqrt(v.mean(axis=1)).tolist() for m, v in sq.items()}  # (seeds, H)
    return study


def seed_table(doc: dict) -> str:
    """The behavior module's section, from ``doc["seed_study"]``."""
    study = doc.get("seed_study") or {}
    if not study:
        return NO_SEEDS
    lines = [f"HiT (S) against -BA, each trained with seeds {', '.join(map(str, study['seeds']))} by the same command "
             f"(seed 0: the shipped files); RMSE of the most likely mode over the seeds' mean squared error; relative "
             f"difference HiT (S) / -BA - 1 with a 95 % cluster-bootstrap interval (2,000 replicates resampling "
             f"target vehicles and, per model, training seeds; `hit.bootstrap`). An interval that contains 0 is "
             f"**no measurable effect**.", "",
             "| test set | horizon | HiT (S) | -BA | difference | 95 % interval | per-seed HiT (S) | per-seed -BA | verdict |",
             "|---|---|---|---|---|---|---|---|---|"]
    for key, ts in doc["test_sets"].items():
        r = study[key]
        for i, h in enumerate(HORIZONS):
            per = {m: ", ".join(f"{seed[i]:.3f}" for seed in r["per_seed"][m]) for m in ("hit", "hit-ba")}
            lo, hi = r["lo"][i], r["hi"][i]
            verdict = "no measurable effect" if lo <= 0 <= hi else ("HiT (S) lower" if hi < 0 else "HiT (S) higher")
            lines.append(f"| {ts['title']} | {h} s | {r['rmse_a'][i]:.3f} | {r['rmse_b'][i]:.3f} | "
                         f"{100 * r['diff'][i]:+.2f} % | [{100 * lo:+.2f}, {100 * hi:+.2f}] % | "
                         f"{per['hit']} | {per['hit-ba']} | {verdict} |")
    return "\n".join(lines)


def validation_gap(run_dir: Path, out: Path = WEIGHTS, threads: int = 2) -> dict:
    """RMSE at 1-5 s of CV, HiT (S) and the runtime's default file on the US-101 *validation*
    period (split 1): beside the test figures, it shows how far the last part of the recording
    differs from the part just before it. Reads no test split."""
    from calibration.card_eval import checkpoint_metrics, onnx_metrics  # noqa: PLC0415
    from hit.baselines_kinematic import KINEMATIC_BASELINES, KinematicConfig  # noqa: PLC0415
    from hit.eval import trajectory_metrics  # noqa: PLC0415
    from hit.train import featurize, load_window_data  # noqa: PLC0415

    data = load_window_data([run_dir / "w-us101.npz"], 1, 0, 0, False, threads, False)
    feats = featurize(data.hist, data.hist_mask, threads, progress=False)
    kcfg = KinematicConfig(fut_steps=data.fut.shape[1])
    rows = {"CV": trajectory_metrics(KINEMATIC_BASELINES["cv"](data.hist, kcfg), data.fut, kcfg.dt)}
    rows["hit-s.pt"] = checkpoint_metrics(out / "hit-s.pt", {"data": data, "features": {"centrality": feats}})[0]
    rows[RUNTIME_INT8] = onnx_metrics(out / RUNTIME_INT8, replace(data, features=feats), threads)[0]
    return {"windows": len(data), "results": {n: {f"rmse_{h}s": r[f"rmse_{h}s"] for h in HORIZONS}
                                                for n, r in rows.items()}}


def gap_table(doc: dict) -> str:
    """Validation period against test period, US-101: RMSE at 1-5 s and the change against CV."""
    val, test = doc["validation_gap"]["results"], doc["test_sets"]["us101"]["results"]
    lines = ["| period | predictor | " + " | ".join(f"{h} s" for h in HORIZONS) + " | vs CV at 1 / 3 / 5 s |",
             "|---|---|" + "---|" * len(HORIZONS) + "---|"]
    for period, res in (("validation", val), ("test", test)):
        for name in ("CV", "hit-s.pt", RUNTIME_INT8):
            r, cv = res[name], res["CV"]
            vs = " / ".join(f"{rel(r[f'rmse_{h}s'], cv[f'rmse_{h}s']):+.1f} %" for h in (1, 3, 5))
            lines.append(f"| {period} | {name} | " + " | ".join(f"{r[f'rmse_{h}s']:.2f}" for h in HORIZONS)
                         + f" | {vs if name != 'CV' else '-'} |")
    return "\n".join(lines)


def calibration_plot(doc: dict, out: Path = WEIGHTS) -> str:
    """The reliability diagrams of the runtime's file and HiT (S) on both test sets, one PNG each
    (``docs/mode-calibration-<set>.png``); returns the Markdown that shows them."""
    from hit.eval_plots import matplotlib_available, plot_mode_calibration  # noqa: PLC0415

    if not matplotlib_available():
        return "(reliability diagrams skipped: matplotlib, the `[plots]` extra, is not installed)"
    md = []
    for key, ts in doc["test_sets"].items():
        keep = {n: ts["results"][n] for n in (RUNTIME_INT8, "hit-s.pt", "hit-s-ba.pt") if n in ts["results"]}
        path = ROOT / "docs" / f"mode-calibration-{key}.png"
        plot_mode_calibration({"results": keep, "split": f"test ({ts['title']})", "windows": ts["windows"]}, path)
        md.append(f"![Reliability of the mode probabilities, {ts['title']}](../../docs/{path.name})")
    return "\n\n".join(md)


# ------------------------------------------------------------------------------------ card
def artifact_rows(out: Path = WEIGHTS) -> str:
    rows = []
    for p in sorted(out.iterdir()):
        if p.suffix not in (".pt", ".onnx"):
            continue
        if p.name in LABELS:
            payload = checkpoint_payload(p)
            what = f"{LABELS[p.name]} (`--model {payload['extra']['train_config']['model']}`), trained"
            epochs = str(payload["extra"].get("best", {}).get("epoch", "-"))
        elif p.suffix == ".onnx" and p.name.endswith("-int8.onnx"):
            what, epochs = f"int8 of `{onnx_source(p)}` (`scripts/derive_weights.sh`)", "-"
        elif p.suffix == ".onnx":
            what, epochs = "fp32 ONNX export (`scripts/model_card.py ship`)", "-"
        else:
            what, epochs = "pruned (`quant.prune`, `scripts/derive_weights.sh`)", "-"
        rows.append(f"| `{p.name}` | {what} | {p.stat().st_size / 1024:.0f} KiB | {epochs} | `{sha256(p)}` |")
    return "\n".join(rows)


def data_section(run_dir: Path, facts: dict) -> str:
    plan = load_plan()
    def scenes(split):
        by = {}
        for s in plan.of(split):
            by.setdefault((s.family, s.minutes), []).append(str(s.seed))
        return "; ".join(f"`{f}` seeds {', '.join(v)} ({m:g} min each)" for (f, m), v in by.items())
    us = facts["w-us101.npz"]
    info = next(iter(us["split_info"].values()))
    p = info["periods"]
    t0 = p[0][0]
    c = {n: facts[n]["counts"] for n in facts}
    return f"""Splits that cannot leak (`hit.data.split`, `scripts/scenes.toml`):

- **SUMO, by whole scene** (`hit-edge sim --family`, `docs/sim.md`; windows every 1 s). Train:
  {scenes('train')} ({c['w-sim-train.npz'][0]:,} windows). Validation: {scenes('val')}
  ({c['w-sim-val.npz'][1]:,} windows). **Test: the held-out family `{plan.held_out_family}`**, never trained or
  validated on: {scenes('test')} ({c['w-sim-test.npz'][2]:,} windows).
- **NGSIM US-101 extract, by time** (`data/ngsim-us101/us101-0750-extract.csv.gz`, windows every 0.2 s):
  train {p[0][0] - t0:.0f}-{p[0][1] - t0:.0f} s, validation {p[1][0] - t0:.0f}-{p[1][1] - t0:.0f} s, **test
  {p[2][0] - t0:.1f}-{p[2][1] - t0:.0f} s** of the recording ({', '.join(f'{n:,}' for n in c['w-us101.npz'])} windows),
  with a {info['guard_s']:g} s guard gap around each cut ({us['guard_drops']:,} windows reaching into a guard dropped):
  no train window, target or neighbour shares a moment with a validation or test window.
  The US-101 training windows are listed `US101_WEIGHT` times in the training mix (the command above)."""


CHOSEN_BY = """| choice | chosen on |
|---|---|
| the epoch kept (`best.pt`, early stopping) | validation: SUMO validation scenes + US-101 validation period |
| pruned weights kept during the pruning fine-tune (`quant.prune`) | validation (same windows) |
| pruning ratio, int8 method and the shipped int8 files (`hit-edge profile`, `scripts/derive_weights.sh`) | validation (`docs/profile*/quant-profile.md`) |
| int8 calibration data | train split only |
| the behavior gate's initialisation, the strides 4 / 5 | fixed before these splits existed (see Limits); not re-chosen here |
| anything else | nothing reads a test split but `scripts/model_card.py card`, once per shipped file |"""


NO_SEEDS = 'Not measured in this run (train more seeds: `SEEDS="1 2" bash scripts/train_all.sh`).'


def render_card(run_dir: Path, doc: dict) -> str:
    """MODEL_CARD.md's text (without the int8 sections ``quant.int8`` adds) from ``doc``
    (``card-metrics.json``) and the run's files; reads no test split."""
    report, facts, finetune_md = doc, doc["splits"], finetune_section(run_dir)
    tcfg = checkpoint_payload(WEIGHTS / "hit-s.pt")["extra"]["train_config"]
    budget = (run_dir / "budget.txt").read_text().strip() if (run_dir / "budget.txt").exists() else ""
    wall = (run_dir / "wall_time.txt").read_text().strip() if (run_dir / "wall_time.txt").exists() else "?"
    commit = (run_dir / "commit.txt").read_text().strip() if (run_dir / "commit.txt").exists() else "?"
    int8_md, _ = int8_rows(report)
    sets = report["test_sets"]
    metrics = "\n\n".join(
        f"## Test: {ts['title']}\n\n{ts['windows']:,} windows (`{Path(ts['path']).name}`, split test); metres, "
        f"most likely predicted mode for RMSE / ADE / FDE; minADE / minFDE / miss over the K most probable modes "
        f"(miss: final error > 2 m); NLL nats per point; ECE (10 bins) and Brier of the mode probabilities, the "
        f"correct mode being the one closest at 5 s (`hit.metrics`). The scene-level int8 graphs decode their 3 most "
        f"probable modes only (\"-\" over 9).\n\n{metrics_tables(ts)}" for ts in sets.values())
    return f"""# Model card: HiT (S), -BA, V-LSTM and the scene-level variants

Trained by `{budget + " " if budget else ""}bash scripts/train_all.sh` ({wall}; 2-core CPU), then
`scripts/model_card.py ship`, `scripts/derive_weights.sh`, `scripts/model_card.py card`; code at commit
`{commit}` plus the working-tree changes of the commit that adds these weights. Every number below was
computed by `scripts/model_card.py card` from the files listed here (`card-metrics.json` holds them with the
sha256 of each file scored; `tests/test_model_card.py` recomputes a fingerprint from the shipped files).

## Artifacts

| file | what | size | best epoch | sha256 |
|---|---|---|---|---|
{artifact_rows()}

Each checkpoint stores its config, its training config (incl. `train_sources`: the recordings it was
trained on) and the input normalisation statistics; load with `hit.checkpoint.load_checkpoint`.

## Data

{data_section(run_dir, facts)}

## What was chosen on what

{CHOSEN_BY}

## Recipe

Adam {tcfg['lr']:g} -> {tcfg['lr_min']:g} (CosineAnnealingWarmRestarts, T_0 = {tcfg['restart_epochs']} epochs, stepped
per batch), batch {tcfg['batch_size']}, gradient clipping {tcfg['grad_clip']:g}, seed {tcfg['seed']}, one thread;
{tcfg['epochs']} epochs of {tcfg.get('epoch_windows') or 'all'} windows each (a fresh seeded draw per epoch), the same for
every model; the epoch with the lowest mean validation RMSE (1-5 s) is kept. Loss = Kendall-weighted bivariate
NLL + MSE + maneuver CE (paper §5.1, App. F), the trajectory terms on the ground-truth maneuver mode plus, with
weight {tcfg.get('selected_weight', 0):g}, on the model's own most likely mode (`hit.losses`).

{metrics}

## int8 against fp32 (RMSE change per horizon, test sets)

{int8_md}

## Against the generalization criteria

{acceptance(report)}

The US-101 test period is the last ~170 s of one morning's recording. The same files on the
validation period just before it (no test data; `scripts/model_card.py`, `validation_gap`):

{gap_table(doc)}

## Calibration of the mode probabilities (test sets)

{calibration_plot(doc)}

## What the behavior module adds

{seed_table(doc)}

{finetune_md}## Limits

- Short training (a fixed step budget on a shared 2-core machine): not converged weights.
- The US-101 extract holds only ~7 of the section's vehicles at a time (no lane numbers), so most
  neighbours are missing there; its temporal test period is {sets['us101']['windows']:,} windows of one
  morning's traffic: a small sample.
- The behavior gate's initialisation (`HiTConfig.beh_gate_init`) and the strides of the strided variant were
  set before the temporal split existed, from tables of an older split whose test vehicles overlap this test
  period in time; they are kept as fixed design constants, not re-chosen on these test sets.
"""


def finetune_section(run_dir: Path) -> str:
    f = run_dir / "finetune" / "report.md"
    return f"## Fine-tuning on a user's recording (measured example)\n\n{f.read_text().strip()}\n\n" if f.exists() else ""


def _jsonable(report: dict) -> dict:
    return {k: v for k, v in report.items() if k not in ("sq_err", "clusters")}


def update_int8_sections(out: Path = WEIGHTS) -> None:
    """Re-add the card sections of the int8 files present (``python -m quant.int8 ... --card``)."""
    from hit.checkpoint import load_checkpoint  # noqa: PLC0415
    from quant.int8 import card_heading, card_section, update_card  # noqa: PLC0415

    for p in sorted(out.glob("*-int8.onnx")):
        heading, note = card_heading(load_checkpoint(out / onnx_source(p))[0].cfg)
        update_card(out / "MODEL_CARD.md", card_section(p, out, note, heading))


def write_card(run_dir: Path, doc: dict, out: Path = WEIGHTS) -> None:
    (out / "MODEL_CARD.md").write_text(render_card(run_dir, doc))
    update_int8_sections(out)
    print(f"wrote {out / 'MODEL_CARD.md'}")
    print(acceptance(doc))


def card(run_dir: Path, out: Path = WEIGHTS, threads: int = 2) -> int:
    """Score every shipped file on both test sets (once), save card-metrics.json, write the card."""
    report = evaluate_shipped(run_dir, scored_files(out), threads)
    study = seed_study(run_dir, report)
    doc = _jsonable(report) | {"seed_study": study, "splits": split_facts(run_dir),
                                "validation_gap": validation_gap(run_dir, out, threads)}
    for path in (out / "card-metrics.json", run_dir / "test-report.json"):
        path.write_text(json.dumps(doc, indent=1, sort_keys=True) + "\n")
    write_card(run_dir, doc, out)
    return 0


def render(run_dir: Path, out: Path = WEIGHTS) -> int:
    """Re-write the card's text from card-metrics.json (no test split read; the numbers stay)."""
    path = out / "card-metrics.json"
    doc = json.loads(path.read_text())
    if "validation_gap" not in doc:
        doc["validation_gap"] = validation_gap(run_dir, out)
        path.write_text(json.dumps(doc, indent=1, sort_keys=True) + "\n")
    write_card(run_dir, doc, out)
    return 0


if __name__ == "__main__":
    args = sys.argv[1:]
    commands = {"ship": ship, "card": card, "render": render}
    if not args or args[0] not in commands:
        print(__doc__)
        sys.exit(2)
    sys.exit(commands[args[0]](Path(args[1]) if len(args) > 1 else ROOT / "runs" / "train"))
