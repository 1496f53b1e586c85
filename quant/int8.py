"""int8 quantization of the NPU-friendly HiT export (onnxruntime.quantization).

Pipeline (``quantize_checkpoint``): ``quant.export`` (every GRU unrolled, fp32, parity-checked)
-> ``quant_pre_process`` (onnxruntime's shape inference + graph optimisation) ->
``quantize_static`` in **QDQ** format, **per-channel symmetric int8 weights** (QInt8, one
scale per output channel), **int8 activations** (QInt8, asymmetric: a zero point per tensor;
onnxruntime's CPU kernels and TIDL/Neutron take S8S8 QDQ), calibrated by
``quant.calib_data.WindowCalibrationReader`` over featurized windows of the TRAIN split only
(default 512 windows: 256 SUMO training scenes + 256 US-101 split 0, batches of 32 windows with
all 25 node slots: onnxruntime's histogram calibrators stack the batches, so their shapes must
agree; absent slots are zero-input nodes, masked out downstream) with one of
``CALIB_METHODS`` (MinMax, Entropy, Percentile).

Mixed precision (``Int8Config.op_types``, default ``("MatMul", "Gemm")``): every MatMul and
Gemm runs int8 (weights *and* activation inputs; ``int8_matmul_report`` checks all of them,
the attention products q·kᵀ, att·v and the hypergraph H·X included); the element-wise
arithmetic between them stays fp32:

* the unrolled GRU gate arithmetic (h' = n + z ⊙ (h - n), r ⊙ h_n, the gate adds): its
  quantization error compounds over 16 encoder / 25 decoder steps; ``qdq_loss_debug`` on the
  all-ops graph measures 15-20 dB SQNR on the encoder's state updates (against >= 28 dB at the
  MatMul/Gemm outputs) and the all-ops variant (row ``int8-static-allops`` of the profile) misses
  the +2 % RMSE bar at 1 s;
* the output head μ = CV anchor + deviation, σ, ρ and the anchor itself: positions in metres
  up to ~150 m, where an int8 step would be ~1 m;
* masks/normalisations (LayerNorm, GroupNorm, the -1e9 masked-attention logit, log1p
  standardisation, Where): not MatMul-bound and range-hostile (the -1e9 constant).

``quantize_dynamic_model`` is dynamic quantization (weights int8, activations quantized per
call by ``DynamicQuantizeLinear`` (uint8), MatMul with constant weights only): a row of the
profile, and the method of the scene-level runtime graphs, the runtime default among them
(``--method dynamic``; on this CPU ONNX Runtime runs it faster than fp32, the static QDQ graph slower). ``qdq_error_report`` lists per-tensor SQNR via ``qdq_loss_debug``
(``create_weight_matching``/``compute_weight_error``, ``create_activation_matching``/
``compute_activation_error``).

    python -m quant.int8 hit/weights/hit-s.pt hit/weights/hit-s-int8.onnx --method minmax
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from hit.config_checks import check_fields, checked
from hit.errors import ConfigError, ModelLoadError
from hit.paths import file_sha256 as sha256
from hit.protocol import PAPER
from quant.calib_data import (
    CalibConfig,
    WindowCalibrationReader,
    calibration_inputs,
    graph_inputs,
)

CALIB_METHODS = ("minmax", "entropy", "percentile")
#: what ``quantize_checkpoint`` / ``python -m quant.int8 --method`` take: a static calibration, or
#: "dynamic" (``quantize_dynamic_model``: no calibration; the CPU runtime's graph, see
#: ``calibration.profile`` ``--cpu-default``)
QUANT_METHODS = CALIB_METHODS + ("dynamic",)
ENTROPY_BINS = 2048  # histogram bins of the Entropy calibrator (128 quantized bins)


@dataclass(frozen=True)
class Int8Config:
    """Static int8 quantization settings (see the module docstring).

    method: calibration (``CALIB_METHODS``), or "dynamic" (``QUANT_METHODS``: dynamic int8, no
    calibration; only ``decode_modes`` applies then); percentile: the Percentile calibrator's
    percentile (of |x|); op_types: operator types quantized (None = every type onnxruntime's
    QDQ quantizer supports, the "all ops" comparison); nodes_to_exclude: node names kept fp32;
    decode_modes: modes the exported decoder runs (``quant.export``; 9 = all).
    """

    method: str = checked("minmax", choices=QUANT_METHODS)
    per_channel: bool = True
    op_types: tuple[str, ...] | None = ("MatMul", "Gemm")
    nodes_to_exclude: tuple[str, ...] = ()
    percentile: float = checked(99.999, gt=90.0, le=100.0)
    calib: CalibConfig = field(default_factory=CalibConfig)
    decode_modes: int = PAPER.n_modes

    def __post_init__(self):
        check_fields(self)


def preprocess(fp32_onnx, out) -> Path:
    """onnxruntime's ``quant_pre_process`` (symbolic shape inference + optimisation) -> ``out``."""
    from onnxruntime.quantization import quant_pre_process

    out = Path(out)
    try:
        quant_pre_process(str(fp32_onnx), str(out))
    except Exception as exc:  # onnxruntime raises several types
        raise ModelLoadError(f"{fp32_onnx}: quant_pre_process failed ({exc})") from exc
    return out


def quantize_static_model(fp32_onnx, out, inputs: dict[str, np.ndarray], cfg: Int8Config = Int8Config()) -> Path:
    """Static QDQ int8 quantization of a (pre-processed) fp32 export, calibrated on ``inputs``
    (``calib_data.calibration_inputs``: TRAIN-split model inputs)."""
    from onnxruntime.quantization import (
        CalibrationMethod,
        QuantFormat,
        QuantType,
        quantize_static,
    )
    from onnxruntime.quantization.calibrate import create_calibrator, save_tensors_data

    method = {"minmax": CalibrationMethod.MinMax, "entropy": CalibrationMethod.Entropy,
              "percentile": CalibrationMethod.Percentile}[cfg.method]
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    op_types = list(cfg.op_types) if cfg.op_types is not None else None
    # all 25 node slots: the histogram calibrators (Entropy, Percentile) stack batches, so shapes must agree;
    # MinMax gets the same batches so the methods see the same data
    reader = WindowCalibrationReader(inputs, cfg.calib.batch, trim=False, names=graph_inputs(fp32_onnx))
    # Calibrate here rather than inside quantize_static: its extra_options cannot set the histogram size,
    # and Entropy's default (128 bins = 128 quantized bins) leaves one candidate threshold, i.e. MinMax.
    # ENTROPY_BINS histogram bins / 128 quantized bins is the TensorRT-style KL search.
    calib_opts = {"percentile": cfg.percentile} if cfg.method == "percentile" else \
        {"num_bins": ENTROPY_BINS, "num_quantized_bins": 128} if cfg.method == "entropy" else {}
    with tempfile.TemporaryDirectory() as d:
        cal = create_calibrator(Path(fp32_onnx), op_types, augmented_model_path=str(Path(d) / "aug.onnx"),
                                calibrate_method=method, extra_options=calib_opts)
        cal.collect_data(reader)
        cache = Path(d) / "ranges.json"
        save_tensors_data(cal.compute_data(), cache)
        del cal
        quantize_static(str(fp32_onnx), str(out), None,
                        quant_format=QuantFormat.QDQ, per_channel=cfg.per_channel,
                        op_types_to_quantize=op_types, nodes_to_exclude=list(cfg.nodes_to_exclude) or None,
                        activation_type=QuantType.QInt8, weight_type=QuantType.QInt8,
                        calibrate_method=method, calibration_cache_path=str(cache))
    return out


def quantize_dynamic_model(fp32_onnx, out) -> Path:
    """Dynamic int8 quantization (weights QInt8 per-channel, activations per call) of an fp32 export."""
    from onnxruntime.quantization import QuantType, quantize_dynamic

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    quantize_dynamic(str(fp32_onnx), str(out), weight_type=QuantType.QInt8, per_channel=True,
                     op_types_to_quantize=["MatMul", "Gemm"])
    return out


# ------------------------------------------------------------------------------ graph checks

def _int8_dtypes():
    import onnx

    return {onnx.TensorProto.INT8}


def int8_matmul_report(onnx_path) -> dict:
    """Which MatMul/Gemm nodes compute in int8.

    A MatMul/Gemm counts as int8 if both of its matrix inputs come from a ``DequantizeLinear``
    whose quantized input is int8 (an int8 initializer: a weight; or a ``QuantizeLinear`` with
    an int8 zero point: an activation); ``MatMulInteger``/``QLinearMatMul``/``QGemm`` count as
    int8. Returns {"int8": [names], "fp32": [names], "total": n}.
    """
    import onnx

    g = onnx.load(str(onnx_path)).graph
    inits = {i.name: i for i in g.initializer}
    prod = {o: n for n in g.node for o in n.output}
    int8 = _int8_dtypes()

    def zp_dtype(node) -> int | None:
        if len(node.input) > 2 and node.input[2] in inits:
            return inits[node.input[2]].data_type
        return None

    def is_int8(tensor: str) -> bool:
        dq = prod.get(tensor)
        if dq is None or dq.op_type != "DequantizeLinear":
            return False
        src = dq.input[0]
        if src in inits:
            return inits[src].data_type in int8
        q = prod.get(src)
        return q is not None and q.op_type == "QuantizeLinear" and zp_dtype(q) in int8

    ok, bad = [], []
    for n in g.node:
        if n.op_type in ("MatMulInteger", "QLinearMatMul", "QGemm"):
            ok.append(n.name)
        elif n.op_type in ("MatMul", "Gemm"):
            (ok if all(is_int8(t) for t in n.input[:2]) else bad).append(n.name)
    return {"int8": ok, "fp32": bad, "total": len(ok) + len(bad)}


def require_int8_matmuls(onnx_path, weights_only: bool = False) -> dict:
    """``ModelLoadError`` unless every MatMul/Gemm of ``onnx_path`` is int8 (``int8_matmul_report``);
    ``weights_only`` (a dynamic-int8 graph): every one with a constant weight (an initializer
    input) -- the products of two activations may stay fp32."""
    import onnx

    rep = int8_matmul_report(onnx_path)
    bad = rep["fp32"]
    if weights_only:
        g = onnx.load(str(onnx_path)).graph
        inits = {i.name for i in g.initializer}
        weighted = {n.name for n in g.node if n.op_type in ("MatMul", "Gemm") and set(n.input[:2]) & inits}
        bad = [b for b in bad if b in weighted]
    if bad or not rep["total"]:
        raise ModelLoadError(f"{onnx_path}: {len(bad)} of {rep['total']} MatMul/Gemm nodes"
                             + (" with a constant weight" if weights_only else "") + f" are not int8: {bad[:5]}")
    return rep


def qdq_error_report(fp32_onnx, qdq_onnx, inputs: dict[str, np.ndarray], n_windows: int = 128,
                     batch: int = 32) -> dict:
    """Per-tensor SQNR [dB] of a QDQ model against its fp32 source (``qdq_loss_debug``).

    weights: {initializer: SQNR of dequantized vs float}; activations: {tensor: {"qdq_err":
    SQNR of the tensor's own quantization, "xmodel_err": SQNR against the fp32 model's tensor
    (accumulated error)}} on the first ``n_windows`` calibration windows (untrimmed node axis,
    as ``collect_activations`` concatenates batches). Higher is better; ~6 dB per bit.
    """
    from onnxruntime.quantization import qdq_loss_debug as dbg

    wm = dbg.create_weight_matching(str(fp32_onnx), str(qdq_onnx))
    wm = {k: v for k, v in wm.items() if v.get("float") is not None and np.ndim(v["float"]) > 0}
    weights = dbg.compute_weight_error(wm)
    sub = {k: v[:n_windows] for k, v in inputs.items()}
    with tempfile.TemporaryDirectory() as d:
        aug_q, aug_f = Path(d) / "q.onnx", Path(d) / "f.onnx"
        dbg.modify_model_output_intermediate_tensors(str(qdq_onnx), str(aug_q))
        dbg.modify_model_output_intermediate_tensors(str(fp32_onnx), str(aug_f))
        names = graph_inputs(fp32_onnx)
        qa = dbg.collect_activations(str(aug_q), WindowCalibrationReader(sub, batch, trim=False, names=names))
        fa = dbg.collect_activations(str(aug_f), WindowCalibrationReader(sub, batch, trim=False, names=names))
    acts = dbg.compute_activation_error(dbg.create_activation_matching(qa, fa))
    return {"weights": {k: float(v) for k, v in weights.items()},
            "activations": {k: {kk: float(vv) for kk, vv in v.items()} for k, v in acts.items()}}


# ------------------------------------------------------------------------------ one command

def stamp(onnx_path, meta: dict[str, str]) -> None:
    """Write ``meta`` into the ONNX file's ``metadata_props`` (provenance of a shipped artifact)."""
    import onnx

    m = onnx.load(str(onnx_path))
    onnx.helper.set_model_props(m, {**{p.key: p.value for p in m.metadata_props}, **meta})
    onnx.save(m, str(onnx_path))


def metadata(onnx_path) -> dict[str, str]:
    """The ONNX file's ``metadata_props`` as a dict."""
    import onnx

    return {p.key: p.value for p in onnx.load(str(onnx_path)).metadata_props}


def export_fp32_npu(checkpoint, out, decode_modes: int = PAPER.n_modes) -> Path:
    """Unrolled fp32 export (``quant.export.export_checkpoint``) then ``preprocess`` -> ``out``."""
    from quant.export import export_checkpoint

    out = Path(out)
    raw = out.with_name(out.stem + ".raw.onnx")
    export_checkpoint(checkpoint, raw, decode_modes=decode_modes)
    try:
        return preprocess(raw, out)
    finally:
        raw.unlink(missing_ok=True)


def quantize_checkpoint(checkpoint, out, cfg: Int8Config = Int8Config(), inputs: dict | None = None,
                        progress: bool = False) -> dict:
    """Checkpoint -> int8 static QDQ ONNX at ``out``; checks every MatMul/Gemm is int8.
    ``cfg.method == "dynamic"``: dynamic int8 instead (``quantize_dynamic_model``; no calibration;
    the MatMuls of two activations -- attention, hypergraph -- stay fp32, reported in "matmul").

    Returns {"path", "sha256", "size_bytes", "matmul": int8_matmul_report, "config"}.
    """
    from featurizer.config import CRITERIA_METADATA_KEY
    from hit.checkpoint import load_checkpoint
    from hit.train import checkpoint_criteria
    from quant.export import export_metadata

    out = Path(out)
    model, payload = load_checkpoint(checkpoint)
    criteria = checkpoint_criteria(payload)   # calibrate on the model's own features
    dynamic = cfg.method == "dynamic"
    if inputs is None and not dynamic:
        inputs = calibration_inputs(replace(cfg.calib, criteria=criteria), progress=progress)
    with tempfile.TemporaryDirectory() as d:
        fp32 = export_fp32_npu(checkpoint, Path(d) / "fp32.onnx", cfg.decode_modes)
        if dynamic:
            quantize_dynamic_model(fp32, out)
        else:
            quantize_static_model(fp32, out, inputs, cfg)
    if dynamic:
        how = {"hit_edge.quantization": "int8 dynamic, per-channel symmetric int8 weights, activations "
                                        "quantized per call (uint8), MatMul/Gemm with a constant weight",
               "hit_edge.calibration": "none (dynamic: activation ranges measured per call)"}
    else:
        how = {"hit_edge.quantization": f"int8 static QDQ, {cfg.method}, per-channel symmetric int8 weights, "
                                        f"int8 activations, op types {list(cfg.op_types or ['all'])}",
               "hit_edge.calibration": f"{len(inputs['hist'])} train-split windows of "
                                       + ", ".join(Path(p).name for p in cfg.calib.paths)
                                       + f" (seed {cfg.calib.seed})"}
    stamp(out, {**export_metadata(model.cfg),          # the protocol, as every export (quant.export)
                CRITERIA_METADATA_KEY: criteria,
                "hit_edge.source_checkpoint": Path(checkpoint).name,
                "hit_edge.source_sha256": sha256(checkpoint),
                **how,
                "hit_edge.decode_modes": str(cfg.decode_modes)})
    if dynamic:
        rep = require_int8_matmuls(out, weights_only=True)
    elif cfg.op_types is None or {"MatMul", "Gemm"} <= set(cfg.op_types):
        rep = require_int8_matmuls(out)
    else:
        rep = int8_matmul_report(out)
    return {"path": str(out), "sha256": sha256(out), "size_bytes": out.stat().st_size, "matmul": rep,
            "config": asdict(cfg)}


CARD_HEADING = "## int8 runtime model, per target (static QDQ)"
#: why the shipped int8 file is the one it is (its card section says so)
PROFILE_NOTE = ("Chosen by `hit-edge profile` (docs/quant-profile.md): the most pruned int8 static variant within "
                "+2 % of fp32 RMSE at every horizon 1-5 s on the US-101 validation period.")
#: the same for the scene-level variant's int8 runtime graph
SCENE_CARD_HEADING = "## int8 runtime model, scene-level"
_CPU_DEFAULT_WHY = (
    "among the most pruned int8 variants, static or dynamic, within +2 % of fp32 RMSE at every horizon 1-5 s on the "
    "US-101 validation period, the fastest at B = 24, 1 thread (ONNX Runtime on the CPU, the runtime's session). "
    "Dynamic int8 computes activation scales per call and runs integer MatMuls on int8 weights; a static QDQ "
    "graph runs on this CPU as DequantizeLinear -> fp32 op -> QuantizeLinear, which is not faster than fp32, "
    "but has fixed scales, the form NPU toolchains take. The profile's tables (validation) say which one "
    "qualified and by how much.")
SCENE_PROFILE_NOTE = "Chosen by `hit-edge profile --cpu-default` (docs/profile-scene/quant-profile.md): " + _CPU_DEFAULT_WHY
#: the strided scene-level variant's (hit.model "Strided recurrences"): the runtime's default model
STRIDED_CARD_HEADING = "## int8 runtime model, strided scene-level (the runtime's default)"
STRIDED_PROFILE_NOTE = ("Chosen by `hit-edge profile --cpu-default` (docs/profile-scene-strided/quant-profile.md): "
                        + _CPU_DEFAULT_WHY)


def card_heading(cfg) -> tuple[str, str]:
    """(card heading, profile note) of the int8 file made from a checkpoint of ``HiTConfig`` ``cfg``."""
    if not cfg.scene_level:
        return CARD_HEADING, PROFILE_NOTE
    if cfg.enc_stride > 1 or cfg.dec_stride > 1:
        return STRIDED_CARD_HEADING, STRIDED_PROFILE_NOTE
    return SCENE_CARD_HEADING, SCENE_PROFILE_NOTE


def card_section(int8_path, weights_dir, profile_note: str = "", heading: str = CARD_HEADING) -> str:
    """The MODEL_CARD section of a shipped int8 artifact, from its ``metadata_props`` and sha256.

    Flags the artifact as stale when its source checkpoint's sha256 no longer matches the file
    of that name in ``weights_dir`` (re-run ``python -m quant.int8`` then).
    """
    int8_path, weights_dir = Path(int8_path), Path(weights_dir)
    meta = metadata(int8_path)
    src = weights_dir / meta.get("hit_edge.source_checkpoint", "?")
    fresh = src.is_file() and sha256(src) == meta.get("hit_edge.source_sha256")
    rep = int8_matmul_report(int8_path)
    quant = meta.get("hit_edge.quantization", "?, ?")
    dynamic = quant.startswith("int8 dynamic")
    method = "dynamic" if dynamic else quant.split(", ")[1]
    lines = [
        heading, "",
        "| file | model | size | epochs run | sha256 |", "|---|---|---|---|---|",
        f"| `{int8_path.name}` | {meta.get('hit_edge.source_checkpoint', '?')} ({quant.split(', ')[0]}, "
        f"{len(rep['int8'])}/{rep['total']} MatMul/Gemm int8) | {int8_path.stat().st_size / 1024:.0f} KiB | - | "
        f"`{sha256(int8_path)}` |", "",
        f"- Source: `{meta.get('hit_edge.source_checkpoint', '?')}` (sha256 `{meta.get('hit_edge.source_sha256', '?')}`"
        + ("" if fresh else "; **stale: that checkpoint has changed, re-run the command below**") + ").",
        "- Export: `quant.export` (every GRU unrolled into MatMul/Gemm + Sigmoid/Tanh/Mul/Add, no GRU/LSTM/RNN/"
        "Loop/Scan/If; fixed feature sizes, dynamic batch and node axes; parity with PyTorch <= 1e-5)"
        + (f"; the decoder runs only the {meta['hit_edge.decode_modes']} most probable modes (TopK, output "
           "`mode_index`)" if meta.get("hit_edge.decode_modes", "9") != "9" else "")
        + ", then onnxruntime `quant_pre_process`.",
        f"- Quantization: {meta.get('hit_edge.quantization', '?')}; element-wise ops (GRU gate arithmetic, "
        "output head, masks, norms) stay fp32 (see `docs/quant-profile.md`).",
        (f"- Calibration data: {meta.get('hit_edge.calibration', '?')}." if dynamic else
         f"- Calibration data: {meta.get('hit_edge.calibration', '?')}; train split only (never val/test), "
         "featurized by `featurizer.api`."),
        f"- Rebuild: `.venv/bin/python -m quant.int8 hit/weights/{meta.get('hit_edge.source_checkpoint', '?')} "
        f"hit/weights/{int8_path.name} --method {method} "
        + (f"--decode-modes {meta['hit_edge.decode_modes']} " if meta.get("hit_edge.decode_modes", "9") != "9" else "")
        + "--card hit/weights/MODEL_CARD.md` (windows files from `scripts/train_all.sh`).",
    ]
    if profile_note:
        lines.append(f"- {profile_note}")
    return "\n".join(lines) + "\n"


def update_card(card_path, section: str) -> Path:
    """Replace (or append) the section of the model card headed by ``section``'s first line
    (``CARD_HEADING`` or the heading given to ``card_section``) with ``section``."""
    card_path = Path(card_path)
    text = card_path.read_text()
    heading = section.split("\n", 1)[0]
    if heading in text:
        start = text.index(heading)
        nxt = text.find("\n## ", start + len(heading))
        text = text[:start] + section + ("\n" + text[nxt + 1:] if nxt >= 0 else "")
    else:
        text = text.rstrip("\n") + "\n\n" + section
    card_path.write_text(text)
    return card_path


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m quant.int8", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoint", help="a hit.model HiT checkpoint (.pt)")
    p.add_argument("out", help="the int8 .onnx file to write")
    p.add_argument("--method", default="minmax", choices=QUANT_METHODS,
                   help="static calibration, or dynamic (no calibration; the CPU runtime's graph) "
                        "(default %(default)s)")
    p.add_argument("--calib-windows", nargs="+", default=list(CalibConfig().paths), metavar="W.npz",
                   help="windows files; only their train split is used (default: runs/train/w-sim-train.npz "
                        "runs/train/w-us101.npz)")
    p.add_argument("--samples", type=int, default=CalibConfig().samples, help="calibration windows (>= 300)")
    p.add_argument("--all-ops", action="store_true", help="quantize every supported op, not only MatMul/Gemm")
    from quant.export import add_decode_modes_argument

    add_decode_modes_argument(p)
    p.add_argument("--json", type=Path, default=None, help="also write the summary (sha256, config) here")
    p.add_argument("--card", type=Path, default=None, metavar="MODEL_CARD.md",
                   help="write/replace the int8 section of this model card (e.g. hit/weights/MODEL_CARD.md)")
    args = p.parse_args(argv)
    cfg = Int8Config(method=args.method, op_types=None if args.all_ops else ("MatMul", "Gemm"),
                     calib=CalibConfig(paths=tuple(args.calib_windows), samples=args.samples),
                     decode_modes=args.decode_modes)
    try:
        info = quantize_checkpoint(args.checkpoint, args.out, cfg, progress=True)
    except ConfigError as exc:
        print(f"python -m quant.int8: error: {exc}", file=sys.stderr)
        return 1
    m = info["matmul"]
    print(f"wrote {info['path']} ({info['size_bytes'] / 1024:.0f} KiB), {len(m['int8'])}/{m['total']} "
          f"MatMul/Gemm int8, sha256 {info['sha256']}")
    if args.json is not None:
        args.json.write_text(json.dumps(info, indent=1) + "\n")
    if args.card is not None:
        from hit.checkpoint import load_checkpoint

        heading, note = card_heading(load_checkpoint(args.checkpoint)[0].cfg)
        update_card(args.card, card_section(args.out, Path(args.out).parent, note, heading))
        print(f"updated {args.card}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
