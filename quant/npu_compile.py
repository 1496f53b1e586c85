"""Static NPU ONNX -> full-integer int8 TFLite -> Vela (Ethos-U65 / U85), and the LiteRT run on validation.

Runs in the NPU tool venv (``.venv-npu``, ``npu/requirements.txt``: onnxsim, onnx2tf, tensorflow-cpu,
ethos-u-vela, ai-edge-litert), with the checkout on ``PYTHONPATH``; imports no torch. ``make npu``
calls it after ``quant.npu_graph`` (the graph) and ``quant.npu_data`` (the feeds) and before
``quant.npu_report``. Steps, each writing into the work folder (default ``build/npu``):

1. ``simplify``: onnxsim (constant folding; every dim is already static) -> ``hit-npu-b32-sim.onnx``;
2. ``to_saved_model``: onnx2tf with ``-kat`` on every input (keep the ONNX layouts: onnx2tf would
   otherwise transpose 3-D inputs NCW -> NWC) -> ``tf/`` (SavedModel + float32 TFLite);
3. ``to_int8_tflite``: ``tf.lite.TFLiteConverter`` with ``TFLITE_BUILTINS_INT8`` only, int8 inputs
   and outputs, the representative dataset = every call of ``calib.npz`` (TRAIN-split windows,
   ``quant.npu_data``) -> ``hit-npu-b32-int8.tflite``;
4. ``run_vela`` for each of ``ACCELERATORS`` (system config / memory mode from Vela's own
   ``Arm/vela.ini``): stdout + the summary CSV + the per-layer table, in ``vela-<accelerator>/``;
   a failed compile keeps its output (``vela-<accelerator>/vela.log``) and the exit code;
5. ``run_litert``: the int8 TFLite on every call of ``val-us101.npz`` / ``val-sim.npz`` with the
   LiteRT interpreter (its integer kernels; inputs quantized and outputs dequantized here with
   the model's own scales), and the fp32 ONNX (onnxruntime) on the same calls ->
   ``out-<set>.npz`` (``int8_<output>``, ``fp32_<output>`` float32, (calls, ...)).

    .venv-npu/bin/python -m quant.npu_compile build/npu
"""
from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from quant.npu_feed import FEED_NAMES

#: accelerator -> (Vela system config, memory mode): a Cortex-A host with DRAM and 384 KB of NPU SRAM
ACCELERATORS = {
    "ethos-u65-256": ("Ethos_U65_High_End", "Dedicated_Sram_384KB"),
    "ethos-u85-256": ("Ethos_U85_SYS_DRAM_Mid", "Dedicated_Sram_384KB"),
}
VAL_SETS = ("us101", "sim")


def _bin(name: str) -> str:
    """The console script ``name`` of this interpreter's venv."""
    p = Path(sys.executable).parent / name
    return str(p) if p.exists() else name


def simplify(onnx_in: Path, onnx_out: Path) -> Path:
    """onnxsim of ``onnx_in`` -> ``onnx_out`` (checked by onnxsim against onnxruntime on random inputs)."""
    import onnx
    from onnxsim import simplify as onnxsim_simplify

    model, ok = onnxsim_simplify(onnx.load(str(onnx_in)))
    if not ok:
        raise RuntimeError(f"onnxsim could not validate the simplified {onnx_in}")
    onnx.save(model, str(onnx_out))
    return onnx_out


def to_saved_model(onnx_path: Path, tf_dir: Path) -> Path:
    """onnx2tf (CLI) -> SavedModel in ``tf_dir``, every input's shape kept as in ONNX (``-kat``)."""
    if tf_dir.exists():
        shutil.rmtree(tf_dir)
    cmd = [_bin("onnx2tf"), "-i", str(onnx_path), "-o", str(tf_dir), "-osd", "-coion", "-n",
           "-kat", *FEED_NAMES]
    done = subprocess.run(cmd, capture_output=True, text=True)
    (tf_dir.parent / "onnx2tf.log").write_text(done.stdout + done.stderr)
    if done.returncode or not (tf_dir / "saved_model.pb").exists():
        raise RuntimeError(f"onnx2tf failed ({done.returncode}); see {tf_dir.parent / 'onnx2tf.log'}")
    return tf_dir


def _feed_calls(npz) -> int:
    return int(npz[FEED_NAMES[0]].shape[0])


def to_int8_tflite(tf_dir: Path, calib_npz: Path, out: Path) -> dict:
    """Full-integer TFLite (int8 activations and weights, int8 I/O, ``TFLITE_BUILTINS_INT8`` only)."""
    import tensorflow as tf

    data = np.load(calib_npz)
    n = _feed_calls(data)

    def representative():
        for i in range(n):
            yield {k: data[k][i] for k in FEED_NAMES}

    conv = tf.lite.TFLiteConverter.from_saved_model(str(tf_dir))
    conv.optimizations = [tf.lite.Optimize.DEFAULT]
    conv.representative_dataset = representative
    conv.target_spec.supported_ops = [tf.lite.OpsSet.TFLITE_BUILTINS_INT8]
    conv.inference_input_type = tf.int8
    conv.inference_output_type = tf.int8
    t = time.perf_counter()
    blob = conv.convert()
    out.write_bytes(blob)
    return {"calls": n, "bytes": len(blob), "seconds": round(time.perf_counter() - t, 1)}


def run_vela(tflite: Path, accelerator: str, out_dir: Path, legacy: bool = False) -> dict:
    """Vela on ``tflite`` for ``accelerator`` (``ACCELERATORS``) -> {"returncode", "log", "dir"}; the
    log (stdout + stderr, with ``--verbose-performance`` and ``--show-cpu-operations``) in ``vela.log``."""
    system, memory = ACCELERATORS[accelerator]
    if out_dir.exists():
        shutil.rmtree(out_dir)
    out_dir.mkdir(parents=True)
    cmd = [_bin("vela"), str(tflite), "--accelerator-config", accelerator, "--config", "Arm/vela.ini",
           "--system-config", system, "--memory-mode", memory, "--output-dir", str(out_dir),
           "--verbose-performance", "--show-cpu-operations", "--optimise", "Performance"]
    if legacy:
        cmd.append("--debug-force-legacy-core")
    done = subprocess.run(cmd, capture_output=True, text=True)
    log = done.stdout + ("\n" + done.stderr if done.stderr else "")
    (out_dir / "vela.log").write_text(log)
    (out_dir / "command.txt").write_text(" ".join(cmd[1:]).replace(str(tflite), tflite.name) + "\n")
    return {"returncode": done.returncode, "dir": str(out_dir), "command": " ".join(["vela", *cmd[1:]])}


def _resolver(reference: bool):
    """LiteRT's op resolver: its reference kernels (``reference``), else its builtin kernels without the
    default XNNPACK delegate. Measured on this graph (ai-edge-litert 2.1.0): with XNNPACK the int8 model's
    outputs are unrelated to fp32 (SQNR about 0 dB: its int8 BATCH_MATMUL of two activations goes
    wrong), with LiteRT's own integer kernels they are 12-16 dB, like the reference kernels'."""
    from ai_edge_litert.interpreter import OpResolverType

    return OpResolverType.BUILTIN_REF if reference else OpResolverType.BUILTIN_WITHOUT_DEFAULT_DELEGATES


class IntegerModel:
    """The int8 TFLite in LiteRT's interpreter (its serving signature): ``run(feed) -> {tflite output: float32}``.

    Inputs are quantized (round, clip to the input's integer type) and outputs dequantized with each
    tensor's own scale and zero point."""

    def __init__(self, path: Path, threads: int = 1, reference: bool = False):
        from ai_edge_litert.interpreter import Interpreter
        self.it = Interpreter(model_path=str(path), num_threads=threads, experimental_op_resolver_type=_resolver(reference))
        self.runner = self.it.get_signature_runner()
        self.ins = self.runner.get_input_details()
        self.outs = self.runner.get_output_details()

    def run(self, feed: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        args = {}
        for name, d in self.ins.items():
            scale, zp = d["quantization"]
            x = np.asarray(feed[name], np.float32).reshape(d["shape"])
            if np.issubdtype(d["dtype"], np.integer) and scale:
                info = np.iinfo(d["dtype"])
                x = np.clip(np.round(x / scale) + zp, info.min, info.max).astype(d["dtype"])
            args[name] = x
        res = self.runner(**args)
        out = {}
        for name, d in self.outs.items():
            scale, zp = d["quantization"]
            v = res[name].astype(np.float32)
            out[name] = (v - zp) * np.float32(scale) if np.issubdtype(d["dtype"], np.integer) and scale else v
        return out

    def quantization(self) -> dict[str, dict]:
        """Input/output name -> {"scale", "zero_point", "shape"}."""
        return {n: {"scale": float(d["quantization"][0]), "zero_point": int(d["quantization"][1]),
                    "shape": [int(x) for x in d["shape"]]} for n, d in {**self.ins, **self.outs}.items()}

    def op_counts(self) -> dict[str, int]:
        """TFLite operator type -> count over the model."""
        counts: dict[str, int] = {}
        for op in self.it._get_ops_details():
            counts[op["op_name"]] = counts.get(op["op_name"], 0) + 1
        return counts


def match_outputs(tfl: dict[str, np.ndarray], ref: dict[str, np.ndarray]) -> dict[str, str]:
    """ONNX output name -> TFLite output name (onnx2tf renames them ``output_i``): equal shapes, and
    among those the one closest to the fp32 ONNX output on the same call (greedy, closest pair first)."""
    pairs = sorted((float(np.abs(t.reshape(-1) - r.reshape(-1)).mean()), rn, tn)
                   for rn, r in ref.items() for tn, t in tfl.items() if t.size == r.size)
    out: dict[str, str] = {}
    for _, rn, tn in pairs:
        if rn not in out and tn not in out.values():
            out[rn] = tn
    missing = sorted(set(ref) - set(out))
    if missing:
        raise RuntimeError(f"TFLite outputs {sorted(tfl)} do not match the ONNX outputs {missing}")
    return out


def run_litert(tflite: Path, onnx_fp32: Path, val_npz: Path, out_npz: Path, threads: int = 2) -> dict:
    """int8 TFLite (LiteRT) and fp32 ONNX (onnxruntime) outputs on every call of ``val_npz`` -> ``out_npz``
    (``int8_<name>``, ``fp32_<name>`` (calls, ...) float32, ONNX output names)."""
    from edge.ort_session import SessionConfig, make_session

    data = np.load(val_npz)
    n = _feed_calls(data)
    model = IntegerModel(tflite, threads)
    sess = make_session(onnx_fp32, SessionConfig(intra_op_threads=threads))
    names = [o.name for o in sess.get_outputs()]
    res = {f"{p}_{k}": [] for p in ("int8", "fp32") for k in names}
    t_int8, mapping = 0.0, None
    for i in range(n):
        feed = {k: data[k][i] for k in FEED_NAMES}
        t = time.perf_counter()
        q = model.run(feed)
        t_int8 += time.perf_counter() - t
        f = dict(zip(names, sess.run(names, feed)))
        mapping = mapping or match_outputs(q, f)
        for k in names:
            res[f"int8_{k}"].append(q[mapping[k]].reshape(f[k].shape))
            res[f"fp32_{k}"].append(f[k])
    np.savez(out_npz, **{k: np.stack(v) for k, v in res.items()})
    return {"calls": n, "litert_seconds": round(t_int8, 1), "output_map": mapping,
            "quantization": model.quantization(), "tflite_ops": model.op_counts()}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m quant.npu_compile", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("work", help="folder with hit-npu-b32.onnx, calib.npz, val-*.npz (quant.npu_graph, quant.npu_data)")
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--threads", type=int, default=2, help="LiteRT / onnxruntime threads (default %(default)s)")
    p.add_argument("--skip-eval", action="store_true", help="compile only (no LiteRT run on validation)")
    p.add_argument("--sets", nargs="+", default=list(VAL_SETS), choices=VAL_SETS,
                   help="validation sets LiteRT runs on (default: all)")
    args = p.parse_args(argv)
    work = Path(args.work)
    stem = f"hit-npu-b{args.batch}"
    info: dict = {"versions": _versions()}
    sim = simplify(work / f"{stem}.onnx", work / f"{stem}-sim.onnx")
    print(f"onnxsim -> {sim}", flush=True)
    tf_dir = to_saved_model(sim, work / "tf")
    print(f"onnx2tf -> {tf_dir}", flush=True)
    tfl = work / f"{stem}-int8.tflite"
    info["tflite"] = to_int8_tflite(tf_dir, work / "calib.npz", tfl)
    print(f"int8 TFLite -> {tfl} {info['tflite']}", flush=True)
    info["vela"] = {}
    for acc in ACCELERATORS:
        r = run_vela(tfl, acc, work / f"vela-{acc}")
        if r["returncode"]:  # the default compiler failed: keep its log, try the legacy core too
            r["legacy"] = run_vela(tfl, acc, work / f"vela-{acc}-legacy", legacy=True)
        info["vela"][acc] = r
        print(f"vela {acc}: exit {r['returncode']}" + (f", legacy core exit {r['legacy']['returncode']}" if "legacy" in r else ""),
              flush=True)
    if not args.skip_eval:
        info["litert"] = {}
        for s in args.sets:
            info["litert"][s] = run_litert(tfl, sim, work / f"val-{s}.npz", work / f"out-{s}.npz", args.threads)
            print(f"LiteRT on val-{s}: {info['litert'][s]['calls']} calls", flush=True)
    (work / "compile.json").write_text(json.dumps(info, indent=1))
    return 0


def _versions() -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for name in ("onnx2tf", "tensorflow-cpu", "tensorflow", "onnxsim", "ethos-u-vela", "ai-edge-litert", "onnxruntime", "onnx"):
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = "-"
    return out


if __name__ == "__main__":
    sys.exit(main())
