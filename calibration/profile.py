"""``hit-edge profile``: the accuracy / latency trade-off of every deployable HiT (S) variant.

  hit-edge profile                       (full run: writes docs/quant-profile.md and docs/profile/)
  hit-edge profile --quick --out DIR     (CI smoke size: few windows, MinMax only, short latency)

Variants (each an ONNX file built in ``--work``, default ``runs/profile``):

* ``fp32``: the NPU-friendly export (``quant.export``: GRUs unrolled), after onnxruntime's
  ``quant_pre_process``; ``fp32-gru``: the legacy export with ONNX ``GRU`` ops (what
  ``hit/weights/hit-s.onnx`` is), for the latency comparison;
* ``int8-{minmax,entropy,percentile}``: static QDQ int8 (``quant.int8``: per-channel symmetric
  int8 weights, int8 activations, MatMul/Gemm in int8, element-wise ops fp32), calibrated on
  ``--calib-samples`` TRAIN-split windows of ``--calib-windows``;
* ``int8-allops-minmax``: every op onnxruntime can quantize in int8 (shows why the element-wise
  GRU arithmetic stays fp32); ``int8-dynamic``: ``quantize_dynamic`` (weights int8, activations
  quantized per call);
* ``p25-*`` / ``p50-*``: the pruned checkpoints (``--pruned``; ``quant.prune``), fp32, int8
  static with each method and int8 dynamic; skipped with a note when a checkpoint does not exist.

For each: parameters, file size, RMSE at 1-5 s / ADE / FDE / minADE / NLL / maneuver accuracy
(most likely *predicted* mode, ``hit.eval``'s definitions) on two **validation** sets
(``VALIDATION``, split 1 of each file): the US-101 extract's validation period (``--us101``,
its time split's middle 15 %) and the SUMO validation scenes (``--sim``, default
``w-sim-val.npz``, whose every window is split 1), and latency median / p99 per ``session.run``
at batch 1, 24, 64 (x 25 nodes, random inputs) with 1 and 2 intra-op threads. The shipped int8
file is chosen as the most pruned int8 static variant whose RMSE stays within +2 % of ``fp32``
at every horizon on the US-101 validation period (static QDQ: what an NPU toolchain takes).
Choices are made on validation only: no test split (split 2) is read here; the test sets
(``w-us101.npz`` split 2, ``w-sim-test.npz``) are scored once, by the model card
(``scripts/model_card.py``). With ``--cpu-default`` (the scene-level runtime graph, which ONNX
Runtime runs on the CPU) dynamic int8 variants compete too, and among the most pruned
qualifying ones the fastest at B = 24, 1 thread is chosen: on this CPU ONNX Runtime runs a
static QDQ graph as DequantizeLinear -> fp32 op -> QuantizeLinear (slower than fp32), while a
dynamic one runs integer MatMuls on int8 weights.

Outputs in ``--out`` (default ``docs``): ``quant-profile.md`` and ``profile/profile.csv``,
``profile/profile.json``, ``profile/rmse_horizon.png``, ``profile/accuracy_latency.png``,
``profile/qdq_error.csv`` (per-tensor SQNR of the chosen int8 variant, ``qdq_loss_debug``).

The windows files are not in git: ``scripts/train_all.sh`` builds them (its "scenes" and
"windows" steps: ``hit-edge sim``, then ``hit-edge data windows`` for ``w-sim-train.npz``,
``w-sim-val.npz``, ``w-sim-test.npz`` and ``w-us101.npz`` in ``runs/train``). When the
default files are missing (a clean checkout) the command builds them first with
``PREP_ONLY=1 bash scripts/train_all.sh runs/train`` (~2 min, deterministic by seed).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from calibration.profile_eval import (
    LatencyConfig,
    latency_interleaved,
    onnx_predict,
    prediction_metrics,
)
from calibration.profile_report import (
    DATASETS,
    RMSE_KEYS,
    SELECT_ON,
    accuracy_table,
    latency_table,
    plot_accuracy_latency,
    plot_rmse,
    write_csv,
)
from hit.config_checks import bad, check_fields
from hit.data.split import VAL
from hit.errors import ConfigError, DataFormatError
from hit.protocol import PAPER
from quant.calib_data import (
    REGENERATE_HINT,
    CalibConfig,
    calibration_inputs,
    require_windows,
)
from quant.int8 import CALIB_METHODS, int8_matmul_report

ROOT = Path(__file__).resolve().parent.parent
RUNS = ROOT / "runs" / "train"
WEIGHTS = ROOT / "hit" / "weights"
RMSE_TOL = 0.02  # the int8 accuracy bar: within +2 % of fp32 at every horizon
VALIDATION = VAL  # the split the profile scores and chooses on (1); never TEST (2)


@dataclass(frozen=True)
class ProfileConfig:
    """Everything ``hit-edge profile`` measures; defaults = the full documented run."""

    checkpoint: str = str(WEIGHTS / "hit-s.pt")
    pruned: tuple[str, ...] = (str(WEIGHTS / "hit-s-p25.pt"), str(WEIGHTS / "hit-s-p50.pt"))
    us101: str = str(RUNS / "w-us101.npz")
    sim: str = str(RUNS / "w-sim-val.npz")
    methods: tuple[str, ...] = CALIB_METHODS
    extras: bool = True  # fp32-gru and int8-allops rows
    calib: CalibConfig = field(default_factory=CalibConfig)
    latency: LatencyConfig = field(default_factory=LatencyConfig)
    max_windows: int = 0  # per validation set, 0 = all
    decode_modes: int = PAPER.n_modes  # modes the exported decoders run (quant.export; < 9: NLL/minADE not computable)
    eval_threads: int = 2
    eval_batch: int = 256
    qdq_debug: bool = True
    cpu_default: bool = False  # choose_default among static and dynamic int8, the fastest (see module doc)
    work: str = str(ROOT / "runs" / "profile")
    out: str = str(ROOT / "docs")

    def __post_init__(self) -> None:
        check_fields(self)
        if not self.methods or any(m not in CALIB_METHODS for m in self.methods):
            bad(self, "methods", f"must be a non-empty selection from {CALIB_METHODS}")


def quick_config(**kw) -> ProfileConfig:
    """The CI size: 64 windows per validation set, 300 calibration windows, MinMax only, short latency."""
    base = dict(methods=("minmax",), extras=False, calib=CalibConfig(samples=300),
                latency=LatencyConfig(batches=(1, 24), threads=(1,), warmup=1, reps=3, reps_b1=5),
                max_windows=64, qdq_debug=False)
    base.update(kw)
    return ProfileConfig(**base)


@dataclass(frozen=True)
class Variant:
    name: str
    checkpoint: str
    prune: str  # "-" or e.g. "p25"
    precision: str  # "fp32" | "fp32 (GRU op)" | "int8 static" | "int8 static, all ops" | "int8 dynamic"
    method: str = "-"


def variants(cfg: ProfileConfig) -> tuple[list[Variant], list[str]]:
    """The variants to profile, and notes on the skipped ones."""
    out = [Variant("fp32", cfg.checkpoint, "-", "fp32")]
    if cfg.extras:
        out.append(Variant("fp32-gru", cfg.checkpoint, "-", "fp32 (GRU op)"))
    out += [Variant(f"int8-{m}", cfg.checkpoint, "-", "int8 static", m) for m in cfg.methods]
    if cfg.extras:
        out.append(Variant("int8-allops-minmax", cfg.checkpoint, "-", "int8 static, all ops", "minmax"))
    out.append(Variant("int8-dynamic", cfg.checkpoint, "-", "int8 dynamic", "dynamic"))
    notes = []
    for p in cfg.pruned:
        tag = Path(p).stem.rsplit("-", 1)[-1]  # hit-s-p25 -> p25
        if not Path(p).is_file():
            notes.append(f"pruned checkpoint `{p}` not found: its rows are skipped "
                         "(build it with `python -m quant.prune`)")
            continue
        out.append(Variant(f"{tag}-fp32", p, tag, "fp32"))
        out += [Variant(f"{tag}-int8-{m}", p, tag, "int8 static", m) for m in cfg.methods]
        out.append(Variant(f"{tag}-int8-dynamic", p, tag, "int8 dynamic", "dynamic"))
    return out, notes


def build(v: Variant, work: Path, calib_inputs: dict, cfg: ProfileConfig, cache: dict) -> Path:
    """The ONNX file of variant ``v`` in ``work`` (fp32 exports cached per checkpoint)."""
    from quant.export import export_checkpoint
    from quant.int8 import (
        Int8Config,
        export_fp32_npu,
        quantize_dynamic_model,
        quantize_static_model,
    )

    stem = Path(v.checkpoint).stem
    if v.checkpoint not in cache:
        cache[v.checkpoint] = export_fp32_npu(v.checkpoint, work / f"{stem}-fp32.onnx", cfg.decode_modes)
    fp32 = cache[v.checkpoint]
    out = work / f"{stem}-{v.name}.onnx"
    if v.precision == "fp32":
        return fp32
    if v.precision == "fp32 (GRU op)":
        return export_checkpoint(v.checkpoint, out, unroll=False)  # always 9 modes (top-k needs unroll)
    if v.precision == "int8 dynamic":
        return quantize_dynamic_model(fp32, out)
    op_types = None if v.precision.endswith("all ops") else ("MatMul", "Gemm")
    return quantize_static_model(fp32, out, calib_inputs, Int8Config(method=v.method, op_types=op_types,
                                                                     calib=cfg.calib, decode_modes=cfg.decode_modes))


def _parameters(checkpoint: str) -> int:
    from hit.checkpoint import load_checkpoint

    model, _ = load_checkpoint(checkpoint)
    return int(sum(p.numel() for p in model.parameters()))


def choose_default(rows: list[dict], tol: float = RMSE_TOL, cpu: bool = False,
                   latency_key: str = "lat_b24_t1_median_ms") -> tuple[dict | None, str]:
    """The most pruned int8 static variant within ``tol`` of fp32 at every horizon on the US-101
    validation period (row keys ``SELECT_ON``_rmse_*; ties: the lower mean RMSE). ``cpu``: int8
    static and dynamic variants compete, and among the most pruned qualifying ones the one with
    the lowest ``latency_key`` wins. Returns (row or None, the reason in words)."""
    ref = next(r for r in rows if r["variant"] == "fp32")
    kinds = ("int8 static", "int8 dynamic") if cpu else ("int8 static",)
    what = "int8 (static or dynamic)" if cpu else "int8 static"

    def ok(r):
        return all(r[f"{SELECT_ON}_{k}"] <= (1.0 + tol) * ref[f"{SELECT_ON}_{k}"] for k in RMSE_KEYS)

    def ratio(r):
        return 0 if r["prune"] == "-" else int("".join(c for c in r["prune"] if c.isdigit()) or 0)

    cand = [r for r in rows if r["precision"] in kinds and ok(r)]
    if not cand:
        return None, (f"no {what} variant stays within +{100 * tol:.0f} % of fp32 at every horizon on the "
                      f"{DATASETS[SELECT_ON]}")
    if cpu:
        most = max(ratio(r) for r in cand)
        best = min((r for r in cand if ratio(r) == most), key=lambda r: float(r[latency_key]))
        return best, (f"`{best['variant']}`: among the most pruned {what} variants within +{100 * tol:.0f} % of "
                      f"fp32 at every horizon on the {DATASETS[SELECT_ON]} ({len(cand)} qualify), the fastest at "
                      f"B = 24, 1 thread (the CPU runtime's rule, `--cpu-default`)")
    best = max(cand, key=lambda r: (ratio(r), -float(np.mean([r[f"{SELECT_ON}_{k}"] for k in RMSE_KEYS]))))
    return best, (f"`{best['variant']}`: the most pruned {what} variant within +{100 * tol:.0f} % of fp32 "
                  f"at every horizon on the {DATASETS[SELECT_ON]} ({len(cand)} qualify)")


def validation_data(path, cfg: ProfileConfig, criteria: str, progress: bool = True):
    """The validation windows (split ``VALIDATION``) of ``path`` (a seeded subset of
    ``cfg.max_windows``, 0 = all), featurized with ``criteria``: ``hit.train.WindowData``.
    DataFormatError naming the file when it has none (e.g. a held-out test-scene file)."""
    from hit.train import load_window_data

    try:
        return load_window_data([path], VALIDATION, cfg.max_windows, 0, True, cfg.eval_threads, progress, criteria)
    except DataFormatError as exc:
        if not exc.reason.startswith("no windows of split"):
            raise
        raise DataFormatError(path, "no validation windows (split 1): the profile chooses on validation only; "
                                    "give a time-split file (hit-edge data windows, default --split-by time) or "
                                    "scenes windowed with --split-by val") from exc


def profile(cfg: ProfileConfig, progress: bool = True) -> dict:
    """Build, evaluate and time every variant; returns {"rows", "notes", "meta", "default", ...}."""
    from hit.checkpoint import load_checkpoint
    from hit.train import checkpoint_criteria

    t_start = time.perf_counter()
    load0 = os.getloadavg()
    require_windows([cfg.us101, cfg.sim, *cfg.calib.paths])
    work = Path(cfg.work)
    work.mkdir(parents=True, exist_ok=True)
    vs, notes = variants(cfg)
    crit = checkpoint_criteria(load_checkpoint(cfg.checkpoint)[1])  # the variants share the source's features
    calib_inputs = calibration_inputs(replace(cfg.calib, criteria=crit), progress=progress)
    files = {"us101_val": cfg.us101, "sim_val": cfg.sim}  # DATASETS keys
    val_sets = {ds: validation_data(path, cfg, crit, progress) for ds, path in files.items()}
    rows, cache, paths = [], {}, {}
    params: dict[str, int] = {}
    for v in tqdm(vs, desc="profile", unit="variant", disable=not progress):
        path = build(v, work, calib_inputs, cfg, cache)
        paths[v.name] = path
        if v.checkpoint not in params:
            params[v.checkpoint] = _parameters(v.checkpoint)
        mm = int8_matmul_report(path)
        row = {"variant": v.name, "prune": v.prune, "precision": v.precision, "method": v.method,
               "checkpoint": Path(v.checkpoint).name, "checkpoint_path": v.checkpoint, "parameters": params[v.checkpoint],
               "size_kib": path.stat().st_size / 1024, "int8_matmul": f"{len(mm['int8'])}/{mm['total']}"}
        for ds, data in val_sets.items():
            traj, logp = onnx_predict(path, data, cfg.eval_batch, cfg.eval_threads, progress, desc=f"{v.name} {ds}")
            row.update({f"{ds}_{k}": val for k, val in prediction_metrics(traj, logp, data).items()})
        rows.append(row)
    points = [(b, t) for b in cfg.latency.batches for t in cfg.latency.threads]
    for b, t in tqdm(points, desc="latency", unit="point", disable=not progress):
        lat = latency_interleaved(paths, b, t, cfg.latency)  # round-robin over variants: same load for all
        for row in rows:
            row[f"lat_b{b}_t{t}_median_ms"] = lat[row["variant"]]["median_ms"]
            row[f"lat_b{b}_t{t}_p99_ms"] = lat[row["variant"]]["p99_ms"]
    lat_key = f"lat_b{24 if 24 in cfg.latency.batches else cfg.latency.batches[-1]}_t1_median_ms"
    default, why = choose_default(rows, cpu=cfg.cpu_default, latency_key=lat_key)
    qdq = None
    if cfg.qdq_debug and default is not None and default["precision"] == "int8 static":  # QDQ tensors to match
        from quant.int8 import qdq_error_report

        qdq = qdq_error_report(cache[default["checkpoint_path"]], paths[default["variant"]], calib_inputs)
    meta = {"wall_s": time.perf_counter() - t_start, "loadavg_start": load0, "loadavg_end": os.getloadavg(),
            "windows": {ds: len(d) for ds, d in val_sets.items()}, "split": VALIDATION,
            "calib_windows": len(calib_inputs["hist"]),
            "python": platform.python_version(), "cpus": os.cpu_count(), "date": time.strftime("%Y-%m-%d %H:%M UTC",
                                                                                              time.gmtime())}
    try:
        import onnxruntime

        meta["onnxruntime"] = onnxruntime.__version__
    except ImportError:  # pragma: no cover
        pass
    return {"rows": rows, "notes": notes, "meta": meta, "default": default, "default_reason": why,
            "qdq": qdq, "config": cfg}


# ------------------------------------------------------------------------------ output

def _rel(p) -> str:
    try:
        return str(Path(p).resolve().relative_to(ROOT))
    except ValueError:
        return str(p)


def _qdq_rows(qdq: dict) -> list[dict]:
    rows = [{"kind": "weight", "tensor": k, "sqnr_db": v, "xmodel_sqnr_db": ""} for k, v in qdq["weights"].items()]
    rows += [{"kind": "activation", "tensor": k, "sqnr_db": v.get("qdq_err"), "xmodel_sqnr_db": v.get("xmodel_err", "")}
             for k, v in qdq["activations"].items()]
    return sorted(rows, key=lambda r: (r["kind"], r["sqnr_db"]))


def markdown(res: dict, command: str) -> str:
    cfg: ProfileConfig = res["config"]
    rows, meta = res["rows"], res["meta"]
    ref = next(r for r in rows if r["variant"] == "fp32")
    d = res["default"]
    lat = cfg.latency
    artifact = f"hit/weights/{Path(cfg.checkpoint).stem}-int8.onnx"  # hit-s-int8.onnx, hit-s-scene-int8.onnx
    parts = [
        "# Quantization and pruning profile: accuracy vs latency",
        "",
        f"Generated by `{command}` on {meta['date']} in **{meta['wall_s'] / 60:.1f} min** wall time "
        f"({meta['cpus']} CPUs shared with other work: load average {meta['loadavg_start'][0]:.1f} at the start, "
        f"{meta['loadavg_end'][0]:.1f} at the end; onnxruntime {meta.get('onnxruntime', '?')}). "
        f"Regenerate with `hit-edge profile` (module `calibration/profile.py`; "
        "`hit-edge profile --help`). Windows files: see \"Data\" below.",
        "",
        "## Shipped int8 file",
        "",
        (f"**{d['variant']}** — {res['default_reason']}. Artifact: `{artifact}`, built by "
         f"`.venv/bin/python -m quant.int8 {_rel(d['checkpoint_path'])} {artifact} --method {d['method']}"
         + (f" --decode-modes {cfg.decode_modes}" if cfg.decode_modes != 9 else "")
         + "` (sha256 and calibration data in `hit/weights/MODEL_CARD.md`)."
         if d is not None else f"**none**: {res['default_reason']}."),
        "",
    ]
    if res["notes"]:
        parts += ["Skipped:", "", *(f"- {n}" for n in res["notes"]), ""]
    parts += ["## Findings (computed from the tables below)", "", *findings(rows, lat), ""]
    for ds, title in DATASETS.items():
        parts += [f"## Accuracy: {title} ({meta['windows'][ds]:,} windows)", "",
                  "Most likely predicted mode; metres. ΔRMSE = the worst horizon's change vs `fp32` "
                  f"(✓ = within +{100 * RMSE_TOL:.0f} % at every horizon).", "",
                  accuracy_table(rows, ds, ref, RMSE_TOL), ""]
    parts += [f"## Latency (ms per `session.run`, median / p99; batch B targets x {lat.n_nodes} nodes)", "",
              "Random inputs, onnxruntime CPU with the runtime's session options (`edge.ort_session.RUNTIME`: "
              "sequential, inter-op 1, int8 QDQ graphs unfused), intra-op threads as given, "
              f"{lat.warmup} warm-up calls, "
              f"{lat.reps} timed calls ({lat.reps_b1} at B=1) per variant, measured round-robin over the variants "
              "(one call of each in turn) so that background load hits all alike. The machine was shared with "
              "other jobs (load average above), so absolute figures are inflated and noisy: compare rows of this "
              "run with each other, not with other runs; `benchmarks/` and the budget harness own the "
              "absolute targets.", "",
              latency_table(rows, lat.batches, lat.threads), "",
              "## int8 coverage", "",
              "| variant | MatMul/Gemm in int8 | file size |", "|---|---|---|",
              *(f"| {r['variant']} | {r['int8_matmul']} | {r['size_kib']:.0f} KiB |" for r in rows), "",
              "MatMul/Gemm counted as int8 when both matrix inputs come from a DequantizeLinear of int8 data "
              "(`quant.int8.int8_matmul_report`); dynamic quantization uses MatMulInteger for the constant-weight "
              "MatMuls and leaves the activation x activation products (attention, hypergraph) fp32.", "",
              "## Mixed precision: what stays fp32 and why", "",
              "Static int8 variants quantize every MatMul and Gemm (weights per-channel symmetric int8, activation "
              "inputs int8 with a zero point). Kept in fp32 (op types not quantized):", "",
              "- the unrolled GRU gate arithmetic (Add, Mul, Sub, Sigmoid, Tanh between the MatMuls): its error "
              "compounds over 16 + 25 recurrent steps (compare row `int8-allops-minmax`);",
              "- the output head (μ = constant-velocity anchor + deviation in metres, softplus σ, tanh ρ) and the "
              "anchor: positions up to ~150 m, an int8 step would be ~1 m;",
              "- input scaling, masks (Where, the -1e9 masked-attention logit), LayerNorm / GroupNorm, softmax, "
              "log1p standardisation of BIE/BFE.", ""]
    if res["qdq"] is not None:
        q = res["qdq"]
        worst_a = sorted(q["activations"].items(), key=lambda kv: kv[1]["qdq_err"])[:8]
        worst_w = sorted(q["weights"].items(), key=lambda kv: kv[1])[:8]
        parts += [f"### Per-tensor error of `{d['variant']}` (`qdq_loss_debug`, SQNR dB, higher is better)", "",
                  "Full list: `profile/qdq_error.csv`. Activations: `qdq` = the tensor's own quantization, "
                  "`x-model` = against the fp32 model's tensor (accumulated).", "",
                  "| worst activations | qdq | x-model |", "|---|---|---|",
                  *(f"| `{k}` | {v['qdq_err']:.1f} | {v.get('xmodel_err', float('nan')):.1f} |" for k, v in worst_a),
                  "", "| worst weights | SQNR |", "|---|---|", *(f"| `{k}` | {v:.1f} |" for k, v in worst_w), "",
                  f"Median over all: activations {np.median([v['qdq_err'] for v in q['activations'].values()]):.1f} dB, "
                  f"weights {np.median(list(q['weights'].values())):.1f} dB.", ""]
    parts += ["## Plots", "", "![RMSE vs horizon](profile/rmse_horizon.png)", "",
              "![accuracy vs latency](profile/accuracy_latency.png)", "",
              "## Data", "",
              f"- Calibration: {meta['calib_windows']} windows of the **train** split only (split 0), "
              + ", ".join(f"`{Path(p).name}`" for p in cfg.calib.paths)
              + f" (evenly, seed {cfg.calib.seed}), featurized by `featurizer.api`, batches of {cfg.calib.batch} "
              "windows x all 25 node slots (`quant/calib_data.py`); Entropy: 2048-bin histograms, 128 quantized "
              "bins; Percentile: 99.999 % of |x|.",
              f"- Scored and chosen on validation only: `{Path(cfg.us101).name}` split 1 (the US-101 extract's "
              f"validation period) and `{Path(cfg.sim).name}` split 1 (the SUMO validation scenes: every window)"
              + (f", seeded subsets of {cfg.max_windows}" if cfg.max_windows else "")
              + ". No test split is read here: the test sets are scored once, in `hit/weights/MODEL_CARD.md`.",
              f"- Missing windows files: {REGENERATE_HINT}.", ""]
    return "\n".join(parts)


def findings(rows: list[dict], lat: LatencyConfig) -> list[str]:
    """Bullet points: worst-horizon ΔRMSE per int8 method (US-101 and SUMO validation) and latency ratios at 1 thread."""
    by = {r["variant"]: r for r in rows}
    ref = by["fp32"]

    def worst(r, ds):
        return 100 * max(r[f"{ds}_{k}"] / ref[f"{ds}_{k}"] - 1.0 for k in RMSE_KEYS)

    out = []
    for r in rows:
        if r["precision"].startswith("int8") and r["prune"] == "-":
            out.append(f"- `{r['variant']}`: worst-horizon RMSE change vs fp32 {worst(r, 'us101_val'):+.1f} % on the "
                       f"US-101 validation period, {worst(r, 'sim_val'):+.1f} % on the SUMO validation scenes.")
    t = 1 if 1 in lat.threads else lat.threads[0]

    def ratio(a, b):
        if a not in by or b not in by:
            return None
        return ", ".join(f"B={bb}: {by[a][f'lat_b{bb}_t{t}_median_ms'] / by[b][f'lat_b{bb}_t{t}_median_ms']:.2f}"
                         for bb in lat.batches)

    for a, b, what in (("fp32", "fp32-gru", "unrolled fp32 / legacy GRU-op fp32 (`hit-s.onnx`)"),
                       ("int8-minmax", "fp32", "int8 static (MinMax) / fp32"),
                       ("int8-dynamic", "fp32", "int8 dynamic / fp32"),
                       ("p25-int8-minmax", "fp32-gru", "p25 int8 static (MinMax) / legacy GRU-op fp32"),
                       ("p50-fp32", "fp32", "p50 fp32 / fp32")):
        r = ratio(a, b)
        if r is not None:
            out.append(f"- Median latency ratio {what}, {t} thread: {r}.")
    return out


def write_outputs(res: dict, out: Path, command: str) -> list[Path]:
    out = Path(out)
    pdir = out / "profile"
    pdir.mkdir(parents=True, exist_ok=True)
    rows = res["rows"]
    cfg: ProfileConfig = res["config"]
    written = [write_csv(rows, pdir / "profile.csv")]
    j = {k: v for k, v in res.items() if k != "config"}
    j["config"] = {"checkpoint": cfg.checkpoint, "pruned": list(cfg.pruned), "us101": cfg.us101, "sim": cfg.sim,
                   "methods": list(cfg.methods), "calib": {"paths": list(cfg.calib.paths), "samples": cfg.calib.samples,
                                                          "batch": cfg.calib.batch, "seed": cfg.calib.seed},
                   "max_windows": cfg.max_windows}
    (pdir / "profile.json").write_text(json.dumps(j, indent=1, default=str) + "\n")
    written.append(pdir / "profile.json")
    if res["qdq"] is not None:
        written.append(write_csv(_qdq_rows(res["qdq"]), pdir / "qdq_error.csv"))
    written.append(plot_rmse(rows, pdir / "rmse_horizon.png"))
    b = 24 if 24 in cfg.latency.batches else cfg.latency.batches[-1]
    written.append(plot_accuracy_latency(rows, pdir / "accuracy_latency.png", b, cfg.latency.threads))
    md = out / "quant-profile.md"
    md.write_text(markdown(res, command))
    written.append(md)
    return written


def add_arguments(parser: argparse.ArgumentParser) -> None:
    d = ProfileConfig()
    parser.add_argument("--checkpoint", default=d.checkpoint, help="the unpruned HiT checkpoint (default %(default)s)")
    parser.add_argument("--pruned", nargs="*", default=list(d.pruned), metavar="CKPT",
                        help="pruned checkpoints (quant.prune), skipped with a note if missing (default %(default)s)")
    parser.add_argument("--us101", default=d.us101,
                        help="US-101 windows file; its validation split (1) is scored and chooses the shipped file "
                             "(default %(default)s)")
    parser.add_argument("--sim", default=d.sim,
                        help="SUMO validation-scene windows file; its split 1, i.e. every window of scenes windowed "
                             "with --split-by val (default %(default)s)")
    parser.add_argument("--calib-windows", nargs="+", default=list(d.calib.paths), metavar="W.npz",
                        help="calibration windows files; only their train split (default %(default)s)")
    parser.add_argument("--calib-samples", type=int, default=None, help="calibration windows (>= 300; default 512, quick 300)")
    parser.add_argument("--methods", nargs="+", default=None, choices=CALIB_METHODS, help="calibration methods")
    parser.add_argument("--max-windows", type=int, default=None, help="seeded subset per validation set (0 = all)")
    parser.add_argument("--threads", type=int, default=d.eval_threads, help="threads for featurizing and accuracy runs")
    parser.add_argument("--quick", action="store_true",
                        help="CI size: 64 windows per validation set, 300 calibration windows, MinMax only, short latency")
    parser.add_argument("--work", default=d.work, help="where the ONNX variants are built (default %(default)s)")
    parser.add_argument("--out", default=d.out, help="output directory: quant-profile.md and profile/ (default %(default)s)")
    from quant.export import add_decode_modes_argument

    add_decode_modes_argument(parser, d.decode_modes)  # e.g. 3 for the scene-level runtime graph
    parser.add_argument("--no-extras", action="store_true", help="skip the fp32 GRU-op and int8 all-ops rows")
    parser.add_argument("--cpu-default", action="store_true",
                        help="choose the shipped int8 file among static AND dynamic int8 variants: of the most "
                             "pruned ones within +2 %% of fp32, the fastest at B=24, 1 thread (the CPU runtime's "
                             "graph; default: static QDQ only, what NPU toolchains take)")
    parser.add_argument("--no-progress", action="store_true")


def config_from_args(args: argparse.Namespace) -> ProfileConfig:
    base = quick_config() if args.quick else ProfileConfig()
    calib = replace(base.calib, paths=tuple(args.calib_windows),
                    samples=args.calib_samples if args.calib_samples is not None else base.calib.samples,
                    threads=args.threads)
    return replace(base, checkpoint=args.checkpoint, pruned=tuple(args.pruned), us101=args.us101, sim=args.sim,
                   calib=calib, methods=tuple(args.methods) if args.methods else base.methods,
                   max_windows=args.max_windows if args.max_windows is not None else base.max_windows,
                   eval_threads=args.threads, work=args.work, out=args.out, decode_modes=args.decode_modes,
                   extras=base.extras and not args.no_extras, cpu_default=args.cpu_default)


def build_default_windows(paths) -> None:
    """Missing windows files at their default place (``runs/train``) are built by
    ``PREP_ONLY=1 bash scripts/train_all.sh runs/train`` (SUMO scenes + windows, deterministic by
    seed, ~2 min), so the profile runs on a clean checkout; others must exist."""
    missing = list(dict.fromkeys(Path(p) for p in paths if not Path(p).is_file()))
    if missing and all(p.resolve().parent == RUNS.resolve() for p in missing):
        print(f"hit-edge profile: building the missing windows files {[p.name for p in missing]} "
              "(PREP_ONLY=1 bash scripts/train_all.sh runs/train)", file=sys.stderr)
        env = {**os.environ, "PREP_ONLY": "1"}
        done = subprocess.run(["bash", str(ROOT / "scripts" / "train_all.sh"), str(RUNS)], cwd=ROOT, env=env)
        if done.returncode:
            raise ConfigError(f"scripts/train_all.sh (PREP_ONLY=1) failed with exit code {done.returncode}")


def _non_default_options(args: argparse.Namespace) -> str:
    """The options of ``args`` that differ from the defaults, as command-line text (for the report)."""
    d = ProfileConfig()
    out = []
    if args.checkpoint != d.checkpoint:
        out.append(f"--checkpoint {_rel(args.checkpoint)}")
    if tuple(args.pruned) != d.pruned:
        out.append("--pruned " + " ".join(_rel(p) for p in args.pruned))
    if args.methods:
        out.append("--methods " + " ".join(args.methods))
    if args.decode_modes != d.decode_modes:
        out.append(f"--decode-modes {args.decode_modes}")
    if args.no_extras:
        out.append("--no-extras")
    if args.cpu_default:
        out.append("--cpu-default")
    if args.work != d.work:
        out.append(f"--work {_rel(args.work)}")
    if args.out != d.out:
        out.append(f"--out {_rel(args.out)}")
    return "".join(" " + o for o in out)


def run(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    if not Path(cfg.checkpoint).is_file():
        raise ConfigError(f"--checkpoint {cfg.checkpoint}: not found")
    build_default_windows([cfg.us101, cfg.sim, *cfg.calib.paths])
    res = profile(cfg, progress=not args.no_progress)
    command = "hit-edge profile" + (" --quick" if args.quick else "") + _non_default_options(args)
    for p in write_outputs(res, Path(cfg.out), command):
        print(f"wrote {p}")
    print(f"default: {res['default_reason']}; wall time {res['meta']['wall_s']:.0f} s")
    return 0

