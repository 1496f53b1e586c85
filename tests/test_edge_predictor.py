"""edge.predictor: constant velocity (and the runtime's CV fallback for short tracks), and the
ONNX fp32 predictor against PyTorch on the same runtime-assembled windows."""
import numpy as np
import pytest

from edge.config import CVConfig, EdgeConfig, LoopConfig, ModelConfig
from edge.cv import cv_points
from edge.predictor import CVPredictor, OnnxPredictor
from edge.runtime import EdgeRuntime
from hit import paths
from transports.frames import TrackFrame


def test_cv_points_against_slow_formula():
    cv = CVConfig(sigma0=(0.2, 0.4), sigma_vel=(0.1, 0.5), sigma_acc=(0.3, 0.9))
    p0 = np.array([[1.0, 2.0], [-5.0, 100.0]])
    v0 = np.array([[0.5, 20.0], [0.0, -3.0]])
    got = cv_points(p0, v0, cv)
    assert got.shape == (2, 25, 5) and got.dtype == np.float32
    for b in range(2):
        for k in range(25):
            t = 0.2 * (k + 1)
            for a in range(2):
                sig = (cv.sigma0[a] ** 2 + (cv.sigma_vel[a] * t) ** 2 + (0.5 * cv.sigma_acc[a] * t * t) ** 2) ** 0.5
                assert got[b, k, a] == pytest.approx(p0[b, a] + v0[b, a] * t, abs=1e-4)
                assert got[b, k, 2 + a] == pytest.approx(sig, rel=1e-6)
            assert got[b, k, 4] == 0.0
    assert np.all(np.diff(got[..., 2:4], axis=1) > 0)       # σ grows with the horizon


def _frame(t, seq, rows):
    ids = [r[0] for r in rows]
    a = np.array([r[1:] for r in rows], float)
    return TrackFrame.from_rows("synthetic", t, seq, track_id=np.array(ids), x=a[:, 0], y=a[:, 1],
                                vx=a[:, 2], vy=a[:, 3], ax=np.zeros(len(ids)), ay=np.zeros(len(ids)))


@pytest.fixture(scope="module")
def onnx_model(tmp_path_factory):
    """A random-init HiT (S) with non-trivial behaviour stats, exported to fp32 ONNX."""
    import torch

    from hit.model import HiT
    from hit.checkpoint import save_checkpoint
    from quant.export import export_checkpoint

    torch.manual_seed(0)
    model = HiT().eval()
    model.set_behavior_stats(np.full(6, 0.1), np.full(6, 0.7))
    d = tmp_path_factory.mktemp("edge_model")
    ckpt = save_checkpoint(d / "hit-s.pt", model)
    path = export_checkpoint(ckpt, d / "hit-s.onnx", unroll=False)   # raises if parity > 1e-5
    return model, path


def test_short_tracks_get_cv_fallback(onnx_model):
    _, path = onnx_model
    cfg = EdgeConfig(model=ModelConfig(kind="onnx", onnx_path=str(path)), loop=LoopConfig(warmup=False))
    rt = EdgeRuntime(cfg)
    # object 1 from the start at 10 Hz, object 2 joins after 2 s: at 3.4 s object 1 has > 16
    # grid steps, object 2 only ~7
    for j in range(35):
        t = 1000.0 + 0.1 * j
        rows = [(1, 0.0, 20.0 * 0.1 * j, 0.0, 20.0)]
        if j >= 20:
            rows.append((2, 3.5, 10.0 + 25.0 * 0.1 * j, 0.2, 25.0))
        pred, diag = rt.process(_frame(t, j, rows))
    by_id = {int(i): k for k, i in enumerate(pred.track_id)}
    o1, o2 = pred.object(by_id[1]), pred.object(by_id[2])
    assert not o1.cv_fallback and len(o1.probs) == 9
    assert np.all(np.diff(o1.probs) <= 0) and o1.probs.sum() == pytest.approx(1.0, abs=1e-5)
    assert o2.cv_fallback and len(o2.probs) == 1 and o2.probs[0] == 1.0
    t_last = 1000.0 + 0.1 * 34
    assert o2.t == t_last
    ref = cv_points(np.array([[3.5, 10.0 + 25.0 * 3.4]]), np.array([[0.2, 25.0]]), cfg.cv)[0]
    np.testing.assert_allclose(o2.points[0], ref, atol=1e-4)
    # the model prediction is anchored on the newest grid instant <= the frame time
    # (a frame within time_eps_s = 1e-6 s of a grid instant is on it)
    assert o1.t == pytest.approx(np.floor((t_last + 1e-6) / 0.2) * 0.2, abs=1e-9)
    assert t_last - 0.2 < o1.t <= t_last + 1e-6
    assert diag.predicted == 2 and rt.stats["model predictions"] > 0


def test_cv_predictor_interface():
    hist = np.zeros((2, 16, 25, 6), np.float32)
    hist[:, -1, 0, 2:4] = [[1.0, 10.0], [0.0, -2.0]]
    traj, probs = CVPredictor().predict({"hist": hist})
    assert traj.shape == (2, 1, 25, 5) and probs.tolist() == [[1.0], [1.0]]
    np.testing.assert_allclose(traj[0, 0, -1, :2], [5.0, 50.0], atol=1e-5)


def test_onnx_predictor_equals_pytorch_on_runtime_windows(onnx_model, us101_path):
    import torch

    from hit.model import model_inputs
    from transports.replay import open_replay

    model, path = onnx_model
    pred_onnx = OnnxPredictor(path, intra_op_threads=1)
    cfg = EdgeConfig(model=ModelConfig(kind="onnx", onnx_path=str(path)), loop=LoopConfig(warmup=False))
    rt = EdgeRuntime(cfg, predictor=pred_onnx)
    with open_replay(us101_path, max_frames=400) as src:
        last = None
        for frame in src:
            last = rt.process(frame)
    pred, _ = last
    cache = rt.newest_phase.cache
    keys = [k for k in cache]
    assert len(keys) >= 5
    inputs, origin = rt.window_inputs(np.array(keys))
    assert inputs["node_mask"].sum() > len(keys)            # real neighbours in the windows
    traj, probs = pred_onnx.predict(inputs)
    # PyTorch on the very same windows, through hit.model.model_inputs (the training path)
    t_in = model_inputs({"hist": inputs["hist"], "hist_mask": inputs["hist_mask"]},
                        {k: inputs[k] for k in ("polar", "bie", "bfe", "H")})
    with torch.no_grad():
        out = model(**t_in)
    np.testing.assert_allclose(traj, out.traj.numpy(), rtol=0, atol=1e-5)
    np.testing.assert_allclose(probs, np.exp(out.mode_logp.numpy()), rtol=0, atol=1e-5)
    # what the runtime published = the model's modes sorted by probability, back in the source frame
    key0 = keys[0]
    p_pub, q_pub = cache[key0]
    order = np.argsort(-probs[0], kind="stable")
    np.testing.assert_allclose(p_pub, probs[0, order], atol=1e-6)
    ref = out.traj.numpy()[0, order].astype(np.float64)
    ref[..., 0:2] += origin[0]
    np.testing.assert_allclose(q_pub, ref, atol=2e-3)      # float32 at ~1e2-m source coordinates
    assert pred.cv_fallback.sum() < len(pred)
    # trimming the node axis to the nodes present changes nothing
    assert inputs["hist"].shape[2] < 25
    full, _ = rt.window_inputs(np.array(keys), trim=False)
    assert full["hist"].shape[2] == 25
    traj_f, probs_f = pred_onnx.predict(full)
    np.testing.assert_allclose(traj_f, traj, atol=1e-5)
    np.testing.assert_allclose(probs_f, probs, atol=1e-6)


def test_int8_graph_runs_unfused_with_weight_dqs_folded_and_the_same_numbers(us101_path, tmp_path):
    """edge.ort_session.SessionConfig.qdq_fusion: without QDQ fusion ONNX Runtime folds the constant weight
    DequantizeLinear nodes (fewer DQ nodes left in the optimized graph) and the outputs equal the
    fused session's within quantization noise: the fused session runs integer kernels that
    requantize between ops, the unfused one computes each op in fp32 between its Q/DQ pairs.
    On the shipped per-target static QDQ graph, hit-s-int8.onnx, measured over 193 targets: the
    largest deviation of any mode's point, median 0.58 m, max 2.84 m (the runtime runs unfused)."""
    import onnx

    from edge.ort_session import SessionConfig, make_session

    static_int8 = paths.WEIGHTS_DIR / "hit-s-int8.onnx"

    def dq_nodes(qdq_fusion):
        opt = tmp_path / f"opt-{qdq_fusion}.onnx"
        make_session(static_int8, SessionConfig(qdq_fusion=qdq_fusion), optimized_model_path=opt)
        return sum(n.op_type == "DequantizeLinear" for n in onnx.load(str(opt)).graph.node)

    raw = sum(n.op_type == "DequantizeLinear" for n in onnx.load(str(static_int8)).graph.node)
    assert dq_nodes(False) < 0.6 * dq_nodes(True) and dq_nodes(True) >= raw * 0.9

    unfused = OnnxPredictor(static_int8, intra_op_threads=1)
    fused = OnnxPredictor(static_int8, intra_op_threads=1, qdq_fusion=True)
    diffs, n_targets = [], 0
    for inputs in _scene_inputs_of_replay(us101_path, unfused, min_targets=1):
        a, b = unfused.predict(inputs)[0], fused.predict(inputs)[0]
        diffs.append(np.abs(a - b).reshape(a.shape[0], -1).max(axis=1))      # per target, m
        n_targets += a.shape[0]
    d = np.concatenate(diffs)
    assert n_targets >= 100
    assert np.median(d) < 1.0 and d.max() < 5.0, (np.median(d), d.max())


@pytest.mark.parametrize("model", ["hit-s-scene.onnx", "hit-s-scene-strided-int8.onnx"])
def test_batch_parts_give_the_whole_calls_numbers(us101_path, model):
    """OnnxPredictor(batch_parts=2) runs a batch as two concurrent calls on halves of it; each
    half keeps only the agents its windows name. fp32: the same numbers up to summation order.
    The int8 files (static QDQ: fixed scales) give each half the whole call's numbers up to
    summation order and rounding at the quantization steps: mode probabilities within 0.08 and,
    where the same modes are decoded, μ within centimetres for most targets."""
    path = paths.WEIGHTS_DIR / model
    whole = OnnxPredictor(path, intra_op_threads=1)
    split = OnnxPredictor(path, intra_op_threads=1, batch_parts=2)
    diffs, n_calls = [], 0
    for inputs in _scene_inputs_of_replay(us101_path, whole, min_targets=8):
        b = inputs["node_mask"].shape[0]
        half = split._part_feed(inputs, b // 2, b)
        named = np.unique(inputs["node_agent"][b // 2:])
        np.testing.assert_array_equal(half["agent_hist"], inputs["agent_hist"][named])
        np.testing.assert_array_equal(named[half["node_agent"]], inputs["node_agent"][b // 2:])
        (ta, pa), (tb, pb) = whole.predict(inputs), split.predict(inputs)
        assert ta.shape == tb.shape and pa.shape == pb.shape
        np.testing.assert_allclose(pb, pa, atol=1e-5 if model == "hit-s-scene.onnx" else 0.08)
        same = (np.argsort(-pa, axis=1, kind="stable") == np.argsort(-pb, axis=1, kind="stable")).all(axis=1)
        diffs.append(np.abs(ta - tb)[same, ..., :2].reshape(int(same.sum()), -1).max(axis=1))
        n_calls += 1
    assert n_calls >= 10 and split._pool is not None          # the split path ran
    d = np.concatenate(diffs)
    if model.endswith("int8.onnx"):
        assert len(d) >= 100 and np.median(d) < 0.2 and (d < 1.0).mean() > 0.9, (np.median(d), d.max())
    else:
        assert d.max() < 1e-3


def _scene_inputs_of_replay(us101_path, predictor, min_targets: int, max_frames: int = 600):
    """Model inputs (scene-level, or windows for a per-target graph) of every target the runtime
    (with ``predictor``) answers on the newest tick, every 20th frame of the US-101 replay that
    has at least ``min_targets`` of them."""
    from transports.replay import open_replay

    rt = EdgeRuntime(EdgeConfig(model=ModelConfig(kind="onnx", onnx_path=str(predictor.path)),
                                loop=LoopConfig(warmup=False)), predictor=predictor)
    with open_replay(us101_path, max_frames=max_frames) as src:
        for k, frame in enumerate(src):
            rt.process(frame)
            cache = rt.newest_phase.cache if rt.newest_phase is not None else {}
            if k % 20 == 19 and len(cache) >= min_targets:
                yield (rt.scene_inputs if predictor.is_scene else rt.window_inputs)(np.array(list(cache)))[0]
