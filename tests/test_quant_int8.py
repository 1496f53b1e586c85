"""quant.calib_data + quant.int8: train-split-only calibration, static QDQ int8 with every
MatMul/Gemm in int8 (counted on the graph; the count fails when one is left fp32), dynamic
quantization, and the qdq_loss_debug per-tensor report."""
import json
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import numpy_helper

from hit.errors import ConfigError, ModelLoadError
from hit.model import HiTConfig
from quant.calib_data import CalibConfig, WindowCalibrationReader, calibration_inputs
from quant.export import check_ops, onnx_outputs, random_inputs
from quant.int8 import (
    Int8Config,
    export_fp32_npu,
    int8_matmul_report,
    qdq_error_report,
    quantize_dynamic_model,
    quantize_static_model,
    require_int8_matmuls,
)

WEIGHTS = Path(__file__).resolve().parent.parent / "hit" / "weights"


def _windows_file(path, W, file_mark, seed):
    """Random windows whose target ax (all steps) = 100·split and ay = file_mark, splits 0/1/2 in turn."""
    from hit.data.windows import Windows, save_windows

    x = random_inputs(HiTConfig(), W, np.random.default_rng(seed))
    split = np.arange(W) % 3
    hist = x["hist"]
    hist[:, :, 0, 4] = 100.0 * split[:, None]
    hist[:, :, 0, 5] = file_mark
    node_ids = np.where(x["hist_mask"].any(1), np.arange(25)[None], -1)
    w = Windows(hist=hist, hist_mask=x["hist_mask"], fut=np.zeros((W, 25, 2), np.float32),
                lat=np.zeros(W, np.int64), lon=np.zeros(W, np.int64), node_ids=node_ids, t0=np.arange(W) * 0.2,
                source=np.zeros(W), split=split, n_shed=np.zeros(W), sources=(f"syn{file_mark}",))
    return save_windows(path, w)


@pytest.fixture(scope="module")
def calib(tmp_path_factory):
    d = tmp_path_factory.mktemp("calib")
    files = (_windows_file(d / "a.npz", 600, 1.0, 0), _windows_file(d / "b.npz", 600, 2.0, 1))
    cfg = CalibConfig(paths=tuple(map(str, files)), samples=320, batch=32)
    return cfg, calibration_inputs(cfg)


def test_calibration_reads_the_train_split_only_evenly_over_files(calib):
    cfg, inp = calib
    assert inp["hist"].shape[0] == 320
    assert np.all(inp["hist"][:, :, 0, 4] == 0.0)  # every window from split 0 (train)
    marks = inp["hist"][:, 0, 0, 5]
    assert (marks == 1.0).sum() == 160 and (marks == 2.0).sum() == 160
    assert inp["polar"].shape == (320, 16, 25, 4) and np.isfinite(inp["bie"]).all()


def test_calibration_config_errors(tmp_path, calib):
    with pytest.raises(ConfigError, match="300"):
        CalibConfig(samples=299)
    with pytest.raises(ConfigError, match="train_all.sh"):
        calibration_inputs(CalibConfig(paths=(str(tmp_path / "missing.npz"),)))
    few = _windows_file(tmp_path / "few.npz", 30, 3.0, 2)  # 10 train windows
    with pytest.raises(ConfigError, match="only 10 windows"):
        calibration_inputs(CalibConfig(paths=(str(few),), samples=300))


def test_reader_trims_nodes_and_rewinds(calib):
    _, inp = calib
    r = WindowCalibrationReader(inp, batch=50, names=("hist", "hist_mask", "H"))
    first = []
    while (b := r.get_next()) is not None:
        assert set(b) == {"hist", "hist_mask", "H"}
        n = b["hist"].shape[2]
        assert b["hist_mask"][:, :, n - 1].any() and b["H"].shape[1] == n  # trimmed to the last present slot
        first.append(b["hist"].shape[0])
    assert sum(first) == 320 and len(first) == len(r) == 7
    r.rewind()
    assert r.get_next()["hist"].shape[0] == 50


@pytest.fixture(scope="module")
def models(tmp_path_factory, calib):
    cfg, inp = calib
    d = tmp_path_factory.mktemp("int8")
    fp32 = export_fp32_npu(WEIGHTS / "hit-s.pt", d / "fp32.onnx")
    q = quantize_static_model(fp32, d / "int8.onnx", inp, Int8Config(calib=cfg))
    return fp32, q, inp, d


def _mm_nodes(path):
    g = onnx.load(str(path)).graph
    return g, [n for n in g.node if n.op_type in ("MatMul", "Gemm")]


def test_every_matmul_and_gemm_is_int8(models):
    fp32, q, _, _ = models
    _, mm_fp32 = _mm_nodes(fp32)
    rep = require_int8_matmuls(q)
    assert rep["total"] == len(mm_fp32) >= 40 and not rep["fp32"]
    assert int8_matmul_report(fp32)["int8"] == []  # the counter does not count fp32 graphs as int8
    check_ops(q)  # QDQ graph: still only allow-listed ops, no GRU


def test_weights_are_per_channel_symmetric_int8(models):
    _, q, _, _ = models
    g, mm = _mm_nodes(q)
    inits = {i.name: i for i in g.initializer}
    prod = {o: n for n in g.node for o in n.output}
    n_weights = 0
    for node in mm:
        dq = prod[node.input[1]]
        if dq.input[0] not in inits:  # activation x activation product (attention, hypergraph)
            continue
        n_weights += 1
        w = inits[dq.input[0]]
        assert w.data_type == onnx.TensorProto.INT8
        scale = numpy_helper.to_array(inits[dq.input[1]])
        zp = numpy_helper.to_array(inits[dq.input[2]])
        shape = numpy_helper.to_array(w).shape
        axis = next((a.i for a in dq.attribute if a.name == "axis"), 1)
        out_ch = shape[0] if (node.op_type == "Gemm" and any(a.name == "transB" and a.i for a in node.attribute)) \
            else shape[axis]
        assert scale.shape == (out_ch,) and np.all(zp == 0), node.name
    assert n_weights >= 30


def test_check_fails_when_a_matmul_stays_fp32(models, calib):
    fp32, _, inp, d = models
    cfg, _ = calib
    _, mm = _mm_nodes(fp32)
    victim = mm[len(mm) // 2].name
    q2 = quantize_static_model(fp32, d / "int8-excl.onnx", inp, Int8Config(calib=cfg, nodes_to_exclude=(victim,)))
    rep = int8_matmul_report(q2)
    assert rep["fp32"] == [victim]
    with pytest.raises(ModelLoadError, match="not int8"):
        require_int8_matmuls(q2)


def test_int8_predictions_stay_close_to_fp32(models):
    fp32, q, inp, _ = models
    sub = {k: v[:64] for k, v in inp.items()}
    t32, l32 = onnx_outputs(fp32, sub)
    t8, l8 = onnx_outputs(q, sub)
    best = l32.argmax(1)
    mu32, mu8 = t32[np.arange(64), best, :, :2], t8[np.arange(64), best, :, :2]
    dev = np.linalg.norm(mu8 - mu32, axis=-1)  # (64, 25) metres
    cv = np.linalg.norm(mu32 - t32[:, :, :, :2].mean(1), axis=-1)  # spread between modes, for scale
    assert np.median(dev) < 0.25 * np.median(cv) + 0.05, (np.median(dev), np.median(cv))
    assert (l8.argmax(1) == best).mean() >= 0.8


def test_dynamic_quantization_uses_integer_matmuls(models):
    fp32, _, _, d = models
    dq = quantize_dynamic_model(fp32, d / "dyn.onnx")
    counts = check_ops(dq)
    rep = int8_matmul_report(dq)
    assert counts.get("MatMulInteger", 0) == len(rep["int8"]) >= 30
    assert len(rep["fp32"]) >= 1  # activation x activation products are not dynamically quantized
    # ... which the weights-only check allows, and the full check does not
    assert require_int8_matmuls(dq, weights_only=True)["total"] == rep["total"]
    with pytest.raises(ModelLoadError, match="not int8"):
        require_int8_matmuls(dq)
    # a MatMul with a constant weight left fp32 fails the weights-only check too
    with pytest.raises(ModelLoadError, match="with a constant weight are not int8"):
        require_int8_matmuls(fp32, weights_only=True)
    # the model card names a dynamic artifact as such and rebuilds it with --method dynamic
    from quant.int8 import card_section, stamp

    stamp(dq, {"hit_edge.source_checkpoint": "x.pt", "hit_edge.source_sha256": "0",
               "hit_edge.quantization": "int8 dynamic, per-channel symmetric int8 weights",
               "hit_edge.calibration": "none (dynamic)"})
    sec = card_section(dq, d)
    assert "(int8 dynamic, " in sec and "--method dynamic " in sec and "train split only" not in sec


def test_qdq_error_report_covers_weights_and_activations(models):
    fp32, q, inp, _ = models
    rep = qdq_error_report(fp32, q, inp, n_windows=32)
    w = rep["weights"]
    assert any("weight_hh" in k for k in w) and len(w) >= 30
    gru_w = [v for k, v in w.items() if "gru" in k and "weight" in k]
    assert gru_w and min(gru_w) > 30.0  # per-channel int8 weights: ~6 dB per bit
    acts = rep["activations"]
    assert len(acts) >= 50 and all(np.isfinite(v["qdq_err"]) for v in acts.values())


def test_card_section_records_provenance_and_replaces_itself(models, tmp_path):
    import hashlib
    import shutil

    from quant.int8 import CARD_HEADING, card_section, metadata, stamp, update_card

    _, q, _, _ = models
    wdir = tmp_path / "w"
    wdir.mkdir()
    shutil.copy(WEIGHTS / "hit-s.pt", wdir / "hit-s.pt")
    art = wdir / "hit-s-int8.onnx"
    shutil.copy(q, art)
    src_sha = hashlib.sha256((wdir / "hit-s.pt").read_bytes()).hexdigest()
    stamp(art, {"hit_edge.source_checkpoint": "hit-s.pt", "hit_edge.source_sha256": src_sha,
                "hit_edge.quantization": "int8 static QDQ, minmax, x", "hit_edge.calibration": "320 windows"})
    assert metadata(art)["hit_edge.source_sha256"] == src_sha
    card = wdir / "MODEL_CARD.md"
    card.write_text("# card\n\n## Artifacts\n\nrows\n\n## Limits\n\n- short\n")
    update_card(card, card_section(art, wdir))
    update_card(card, card_section(art, wdir))  # idempotent: one section, Limits kept
    text = card.read_text()
    assert text.count(CARD_HEADING) == 1 and "## Limits" in text and "stale" not in text
    digest = hashlib.sha256(art.read_bytes()).hexdigest()
    assert "| `hit-s-int8.onnx` |" in text and f"`{digest}` |" in text and "--method minmax" in text
    (wdir / "hit-s.pt").write_bytes(b"changed")
    assert "stale" in card_section(art, wdir)


ROOT = Path(__file__).resolve().parent.parent
#: the profile whose ``default`` chose each shipped int8 file (scripts/derive_weights.sh)
PROFILES = {"hit-s-int8.onnx": "docs/profile/profile.json",
            "hit-s-scene-int8.onnx": "docs/profile-scene/profile/profile.json",
            "hit-s-scene-strided-int8.onnx": "docs/profile-scene-strided/profile/profile.json"}


@pytest.mark.parametrize("name", sorted(PROFILES))
def test_shipped_int8_artifact_if_present(name):
    """hit/weights/hit-s-int8.onnx, hit-s-scene-int8.onnx and hit-s-scene-strided-int8.onnx (the
    runtime default): made with the method and from the checkpoint their profile chose on
    validation (``default`` of its profile.json), all MatMul/Gemm int8 (a dynamic graph: all with a
    constant weight), allow-listed ops, provenance matching a shipped checkpoint, predictions close
    to that checkpoint in PyTorch (on the modes the graph decoded)."""
    from hit.checkpoint import load_checkpoint
    from quant.export import torch_outputs, translate_windows
    from quant.int8 import metadata, sha256

    art = WEIGHTS / name
    if not art.exists():
        pytest.skip("no int8 artifact shipped yet")
    meta = metadata(art)
    chosen = json.loads((ROOT / PROFILES[name]).read_text())["default"]
    dynamic = meta["hit_edge.quantization"].startswith("int8 dynamic")
    assert dynamic == (chosen["method"] == "dynamic")
    assert dynamic or f", {chosen['method']}," in meta["hit_edge.quantization"]
    assert Path(chosen["checkpoint_path"]).name == meta["hit_edge.source_checkpoint"]
    require_int8_matmuls(art, weights_only=dynamic)
    check_ops(art)
    src = WEIGHTS / meta["hit_edge.source_checkpoint"]
    assert sha256(src) == meta["hit_edge.source_sha256"], "int8 artifact is stale: re-run python -m quant.int8"
    model, _ = load_checkpoint(src)
    x = translate_windows(random_inputs(model.cfg, 16, np.random.default_rng(3)))
    res = onnx_outputs(art, x)
    t8, l8 = res[0], res[1]
    t32, l32 = torch_outputs(model, x)
    if len(res) > 2:  # the graph decoded only its most probable modes: compare those
        assert int(meta["hit_edge.decode_modes"]) == t8.shape[1] < 9
        t32 = np.take_along_axis(t32, res[2][:, :, None, None], axis=1)
    assert (l8.argmax(1) == l32.argmax(1)).mean() >= 0.75
    assert np.median(np.abs(t8[..., :2] - t32[..., :2])) < 0.5  # metres, on random (off-distribution) inputs
