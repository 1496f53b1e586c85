"""docs/npu.md: the Ethos-U compile (Vela) and the integer TFLite's accuracy on validation windows.

Reads the work folder of ``quant.npu_compile`` (``compile.json``, ``vela-<accelerator>/``,
``out-<set>.npz``) and of ``quant.npu_data`` (``val-<set>.npz``: ``fut``, ``anchor``, ``windows``),
decodes both the LiteRT int8 outputs and the fp32 ONNX outputs on the CPU side
(``quant.npu_feed.decode_outputs``, the 3 modes the runtime graph decodes) and scores the most
likely mode of each (RMSE at 1-5 s, ``hit.metrics.rmse_at``, metres) on the VAL windows only.
Writes ``docs/npu.md`` and ``docs/npu/summary.json`` (every number of the page) plus Vela's summary
and per-layer CSVs per accelerator (``docs/npu/vela-<accelerator>-*.csv``).

    .venv/bin/python -m quant.npu_report build/npu --out docs/npu.md
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

import numpy as np

from hit.metrics import HORIZONS_S, rmse_at
from quant.npu_feed import NpuConstants, decode_outputs
from quant.npu_vela import vela_report

DECODE_MODES = 3  # the runtime graph decodes its 3 most probable modes (hit/weights/MODEL_CARD.md)
TARGET_PCT = 1.0  # the accuracy goal: int8 RMSE within +1 % of fp32 at every horizon
SET_TITLES = {"us101": "US-101 extract, validation period (split 1)", "sim": "SUMO validation scenes (split 1)"}


def most_likely(out: dict[str, np.ndarray], prefix: str, anchor: np.ndarray, windows: np.ndarray,
                c: NpuConstants) -> tuple[np.ndarray, np.ndarray]:
    """(μ of the most likely mode (W,F,2) m, mode index (W,) int64) per window, in window order, from the
    stacked outputs ``<prefix>_<name>`` (calls, B, ...) of one model; ``windows (calls,B)``: -1 = empty slot."""
    n_win = int(windows.max()) + 1
    mu = np.zeros((n_win, c.fut_steps, 2), np.float32)
    mode = np.zeros(n_win, np.int64)
    for i in range(windows.shape[0]):
        o = {k[len(prefix) + 1:]: v[i] for k, v in out.items() if k.startswith(prefix + "_")}
        traj, _, idx = decode_outputs(o, anchor[i], c, DECODE_MODES)
        used = windows[i] >= 0
        mu[windows[i][used]] = traj[used, 0, :, :2]
        mode[windows[i][used]] = idx[used, 0]
    return mu, mode


def accuracy(work: Path, name: str, c: NpuConstants) -> dict:
    """RMSE per horizon (m) of fp32 and int8 on one validation set, the relative change (%), and
    the agreement of the most likely mode."""
    val = np.load(work / f"val-{name}.npz")
    out = dict(np.load(work / f"out-{name}.npz"))
    fut = val["fut"]
    res = {"windows": int(len(fut)), "calls": int(val["windows"].shape[0])}
    modes = {}
    for p in ("fp32", "int8"):
        mu, modes[p] = most_likely(out, p, val["anchor"], val["windows"], c)
        r = rmse_at(mu, fut, c.dt, HORIZONS_S)
        res[p] = {f"{int(h)}s": v for h, v in r.items()}
    res["delta_pct"] = {h: 100.0 * (res["int8"][h] / res["fp32"][h] - 1.0) for h in res["fp32"]}
    res["mode_agreement"] = float((modes["fp32"] == modes["int8"]).mean())
    return res


def venv_size_mib(path: Path) -> float | None:
    """Disk size of a folder in MiB (None if it does not exist)."""
    if not path.exists():
        return None
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file() and not f.is_symlink()) / 2**20


def _pct(a: float, b: float) -> str:
    return f"{100.0 * a / b:.1f} %" if b else "-"


def accelerator_section(acc: str, rep: dict, folder: Path) -> list[str]:
    """The Markdown lines of one accelerator: ``rep`` = ``vela_report(folder)``."""
    lines = [f"### {acc}", ""]
    cmd = (folder / "command.txt").read_text().strip() if (folder / "command.txt").exists() else ""
    lines += [f"`vela {cmd}`", ""]
    if not rep["ok"]:
        lines += ["**The compile failed.** Vela's last lines, verbatim:", "", "```", rep["error"], "```", ""]
        return lines
    s, c, pl = rep["summary"], rep["csv"], rep.get("placement", {})
    n_ops = pl.get("npu_ops", 0) + pl.get("cpu_ops", 0)
    macs = pl.get("npu_macs", 0) + pl.get("cpu_macs", 0)
    lines += [
        "| what | value |", "|---|---|",
        f"| system config / memory mode | {s.get('system_config', '-')} / {s.get('memory_mode', '-')}, {s.get('clock_mhz', 0):.0f} MHz |",
        f"| operators on the NPU (Vela's lowered operators) | {pl.get('npu_ops', 0)} of {n_ops} ({_pct(pl.get('npu_ops', 0), n_ops)}) |",
        f"| operators on the CPU | {pl.get('cpu_ops', 0)} ({_pct(pl.get('cpu_ops', 0), n_ops)}) |",
        f"| MACs on the NPU | {pl.get('npu_macs', 0):,} of {macs:,} counted by Vela ({_pct(pl.get('npu_macs', 0), macs)}; "
        "Vela counts no MACs for CPU operators) |",
        f"| SRAM used | {c['sram_kib']:.1f} KiB |",
        f"| DRAM used | {c['dram_kib']:.1f} KiB |",
        f"| estimated time per call (32 targets) | {c['inference_ms']:.3f} ms ({c['inference_ms'] / 32 * 1e3:.0f} µs per target; "
        f"{c['cycles_total']:,} cycles, NPU busy {c['cycles_npu']:,}) |",
        "",
    ]
    fb = rep["fallbacks"]
    if fb:
        lines += ["CPU fallbacks (Vela's reasons, verbatim):", "", "| operator | output tensor | reason |", "|---|---|---|"]
        lines += [f"| {f.op} | `{f.ofm}` | {f.reason.replace('|', '/')} |" for f in fb]
    else:
        lines.append("No operator falls back to the CPU: Vela printed no \"supported operators\" warning.")
    lines.append("")
    return lines


def write_report(work: Path, out_md: Path, venv: Path = Path(".venv-npu")) -> dict:
    """Write ``out_md`` and ``<out_md without .md>/`` (summary.json, Vela CSVs). Returns the summary."""
    info = json.loads((work / "compile.json").read_text())
    consts = NpuConstants.load(next(work.glob("hit-npu-b*.json")))
    art = out_md.with_suffix("")
    art.mkdir(parents=True, exist_ok=True)
    summary: dict = {"versions": info.get("versions", {}), "tflite": info.get("tflite", {}), "vela": {}, "accuracy": {}}
    sections: list[str] = []
    for acc, run in info.get("vela", {}).items():
        rep = vela_report(run["dir"])
        sections += accelerator_section(acc, rep, Path(run["dir"]))
        if not rep["ok"] and "legacy" in run:  # the default compiler failed: the legacy core's result too
            leg = vela_report(run["legacy"]["dir"])
            summary["vela"][acc + " (legacy core)"] = {**{k: v for k, v in leg.items() if k != "fallbacks"},
                                                       "fallbacks": [f.__dict__ for f in leg["fallbacks"]]}
            sections += accelerator_section(acc + " with --debug-force-legacy-core", leg, Path(run["legacy"]["dir"]))
        summary["vela"][acc] = {**{k: v for k, v in rep.items() if k != "fallbacks"},
                                "fallbacks": [f.__dict__ for f in rep["fallbacks"]], "command": run.get("command", "")}
        for f in Path(run["dir"]).glob("*.csv"):
            kind = "per-layer" if "per-layer" in f.name else "summary"
            shutil.copyfile(f, art / f"vela-{acc}-{kind}.csv")
    for name in SET_TITLES:
        if (work / f"out-{name}.npz").exists():
            summary["accuracy"][name] = accuracy(work, name, consts)
    lit = info.get("litert", {})
    pj = next(work.glob("hit-npu-b*.parity.json"), None)
    summary["parity"] = json.loads(pj.read_text()) if pj else None
    size = venv_size_mib(venv)
    summary["venv_mib"] = size
    (art / "summary.json").write_text(json.dumps(summary, indent=1))
    out_md.write_text("\n".join(_page(summary, info, lit, art, sections)) + "\n")
    return summary


def _page(summary: dict, info: dict, lit: dict, art: Path, sections: list[str]) -> list[str]:
    v = summary["versions"]
    t = summary["tflite"]
    parity = summary.get("parity")
    ops = next(iter(lit.values()), {}).get("tflite_ops", {})
    L = ["# The runtime model on an Ethos-U NPU", "",
         "Generated by `make npu` (`quant/npu_graph.py`, `quant/npu_data.py`, `quant/npu_compile.py`, "
         "`quant/npu_report.py`); every number below comes from that run (`docs/npu/summary.json`).", "",
         "The model: `hit/weights/hit-s-scene-strided-p25.pt` (the checkpoint of the runtime default "
         "`hit-s-scene-strided-int8.onnx`), one call = 32 targets, 96 agent rows, 25 nodes per target, "
         "the 3 most probable of the 9 modes returned (as the runtime graph).", "",
         "## Pipeline", "",
         "1. `quant.npu_graph`: a static ONNX (every dim fixed, float32 inputs only) of the NPU part; the CPU "
         "side (`quant.npu_feed`) does the gathers (agent rows of each node), masks, positional encoding "
         "(sin/cos), log1p of the behavior features, the hypergraph degrees before the call, and the "
         "log-softmax, top-3 mode choice, CV anchor, softplus and tanh after it. The NPU decodes all 9 "
         "modes (no TopK/Gather on the NPU). Its fp32 outputs equal the shipped model's (`forward_scene`, "
         "3 modes) within 1e-4 (tests/test_npu_graph.py; this run: "
         + (f"max |Δ| {parity['traj']:.1e} on μ, σ, ρ and {parity['mode_logp']:.1e} nats on log P, same modes)."
            if parity else "not recorded)."),
         "2. `quant.npu_data`: the representative dataset = 1,024 windows of the **train** split "
         "(512 SUMO training scenes + 512 US-101 train period, `REPRESENTATIVE_SPLIT`), packed into "
         f"{t.get('calls', '-')} calls; the validation feeds = every window of split 1 of "
         "`runs/train/w-us101.npz` and `runs/train/w-sim-val.npz`. No test window is read.",
         f"3. `quant.npu_compile` (in `.venv-npu`): onnxsim, onnx2tf `-kat` (all inputs), "
         f"`TFLiteConverter` with `TFLITE_BUILTINS_INT8` only and int8 inputs/outputs: "
         f"{t.get('bytes', 0) / 1024:.0f} KiB TFLite, {sum(ops.values()) if ops else '-'} TFLite operators "
         f"({', '.join(f'{k} {n}' for k, n in sorted(ops.items(), key=lambda kv: -kv[1])[:8])}{', ...' if len(ops) > 8 else ''}); "
         "Vela for each accelerator; LiteRT on the validation feeds.",
         "", "What the NPU graph changes against the shipped export (`quant.export`), each kept only because "
         "the fp32 outputs stay equal (the parity tests):", "",
         "- all dims fixed (32 targets, 96 agent rows, 25 nodes, no Shape op) and only float32 inputs: no int64 "
         "`node_agent` (Vela's U85 compiler crashes on int64 tensors) and no bool masks;",
         "- the token gather `tokens[node_agent]` is a MatMul by a one-hot selection matrix built on the CPU; the "
         "other gathers (step masks, states at t0) and the target-relative geometry are CPU-side inputs;",
         "- masks are multiplications by 0/1 inputs (no Where/NotEqual: the NotEqual stopped Vela's U65 compiler); "
         "the masked attention is softmax x key mask, renormalised by exp(-log S) (no DIV: TFLite has no int8 DIV, "
         "it stayed float on the CPU);",
         "- the GRU steps are cut by one Split, not per-step Gathers (Vela runs GATHER on the CPU);",
         "- the decoder's φ_beh ⊙ φ_int and GroupNorm run group by group, each group divided by its largest "
         "|x - mean| first (an int8 variance of one scale for all groups rounds the small groups to 0);",
         "- the decoder runs all 9 modes; the CPU picks the 3 most probable (no TopK/Gather on the NPU); the positions "
         "come out as one int8 tensor per decoder step (per second of horizon), each with its own scale.", "",
         "LiteRT's default XNNPACK delegate gives outputs unrelated to fp32 on this int8 graph (SQNR about 0 dB; "
         "its int8 BATCH_MATMUL of two activations goes wrong); the accuracy below uses LiteRT's own integer "
         "kernels (`OpResolverType.BUILTIN_WITHOUT_DEFAULT_DELEGATES`), which is also what a TFLite-Micro / "
         "Ethos-U CPU fallback would run.",
         "", f"Tools: onnx2tf {v.get('onnx2tf')}, tensorflow-cpu {v.get('tensorflow-cpu', v.get('tensorflow'))}, onnxsim {v.get('onnxsim')}, "
         f"ethos-u-vela {v.get('ethos-u-vela')}, ai-edge-litert {v.get('ai-edge-litert')} (`npu/requirements.txt`)"
         + (f"; `.venv-npu` takes {summary['venv_mib'] / 1024:.1f} GiB." if summary.get("venv_mib") else "."), "",
         "## Vela, per accelerator", "",
         "Memory: Vela's `Arm/vela.ini` configs with 384 KB of NPU SRAM (`Dedicated_Sram_384KB`: feature maps "
         "and weights in DRAM, SRAM as cache), `--optimise Performance`. The time is Vela's estimate for one "
         "call of the NPU graph (32 targets), not a measurement; the CPU side (`quant.npu_feed`, numpy) is not "
         "included. Before the graph changes above, Vela 5.2.0's default compiler stopped on the U65 (NotEqual) and "
         "crashed on the U85 (int64 tensors), and its legacy core put 64.8 % of the U65 operators on the NPU.", ""]
    L += sections
    L += ["## Accuracy of the integer TFLite (LiteRT) against fp32, validation windows", "",
          f"Most likely mode (each model's own), metres; Δ = int8 / fp32 - 1. Target: within +{TARGET_PCT:.0f} % "
          "at every horizon. fp32 = the same static graph in ONNX Runtime (equal to the shipped model's fp32 "
          "maths within 1e-4, see above).", ""]
    for name, a in summary["accuracy"].items():
        hs = list(a["fp32"])
        worst = max(a["delta_pct"].values())
        L += [f"### {SET_TITLES[name]}: {a['windows']:,} windows ({a['calls']} calls)", "",
              "| model | " + " | ".join(f"RMSE {h}" for h in hs) + " |", "|---" * (len(hs) + 1) + "|",
              "| fp32 (ONNX Runtime) | " + " | ".join(f"{a['fp32'][h]:.3f}" for h in hs) + " |",
              "| int8 TFLite (LiteRT) | " + " | ".join(f"{a['int8'][h]:.3f}" for h in hs) + " |",
              "| Δ | " + " | ".join(f"{a['delta_pct'][h]:+.2f} %" for h in hs) + " |", "",
              f"Worst horizon {worst:+.2f} % ({'within' if worst <= TARGET_PCT else 'outside'} the +{TARGET_PCT:.0f} % "
              f"target); the most likely mode agrees on {100 * a['mode_agreement']:.1f} % of the windows.", ""]
    if not summary["accuracy"]:
        L += ["Not measured in this run (`quant.npu_compile --skip-eval`).", ""]
    L += ["For comparison, the shipped runtime graph (`hit-s-scene-strided-int8.onnx`, ONNX Runtime int8 on the "
          "CPU) on the same validation windows: `docs/profile-scene-strided/quant-profile.md` (row "
          "`p25-int8-percentile`).", "",
          "## Reproduce", "", "`make npu` (creates `.venv-npu` from `npu/requirements.txt` on first use; needs "
          "`runs/train/w-sim-train.npz`, `w-sim-val.npz`, `w-us101.npz`: `PREP_ONLY=1 bash scripts/train_all.sh "
          "runs/train`). Artefacts: `build/npu/` (git-ignored: the ONNX, the TFLite, Vela's output); "
          f"`{art.as_posix()}/` (Vela's CSVs, summary.json).", ""]
    return L


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m quant.npu_report", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("work", help="the work folder of quant.npu_compile (default build/npu)", nargs="?", default="build/npu")
    p.add_argument("--out", default="docs/npu.md", help="the page to write (default %(default)s)")
    args = p.parse_args(argv)
    s = write_report(Path(args.work), Path(args.out))
    for name, a in s["accuracy"].items():
        print(name, {h: f"{a['fp32'][h]:.3f} -> {a['int8'][h]:.3f} ({a['delta_pct'][h]:+.2f} %)" for h in a["fp32"]})
    return 0


if __name__ == "__main__":
    sys.exit(main())
