"""The static NPU graph of the runtime model (quant.npu_graph + quant.npu_feed) against the shipped graph's maths,
and the window pickers of quant.npu_data (never the test split). No tensorflow: ONNX Runtime only."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from hit.checkpoint import load_checkpoint
from hit.data.split import TEST, TRAIN, VAL
from hit.errors import ConfigError
from hit.inputs import scene_from_windows
from hit.paths import WEIGHTS_DIR
from quant.export import export_model, onnx_outputs, random_inputs, translate_windows
from quant.npu_data import ACCURACY_SPLIT, REPRESENTATIVE_SPLIT, pick_windows
from quant.npu_feed import FEED_NAMES, NpuConstants, decode_outputs, pack_windows, stack_feeds, target_anchor
from quant.npu_graph import NpuSceneHiT, NpuShape, export_npu_graph, npu_onnx_outputs, reference_outputs

CKPT = WEIGHTS_DIR / "hit-s-scene-strided-p25.pt"  # the runtime default's checkpoint
TOL = 1e-4  # metres (μ, σ), 1 (ρ), nats (log P): fp32 rounding order only


@pytest.fixture(scope="module")
def model():
    m, _ = load_checkpoint(CKPT)
    return m.eval()


@pytest.fixture(scope="module")
def small_graph(model, tmp_path_factory):
    """A static graph of 3 targets, 75 agent rows (3 windows x 25 nodes), 25 nodes."""
    shape = NpuShape(batch=3, agents=75, n_nodes=25)
    path = export_npu_graph(model, tmp_path_factory.mktemp("npu") / "g.onnx", shape)
    return path, shape


def _windows(model, n: int, seed: int, present: float = 0.6) -> dict:
    x = translate_windows(random_inputs(model.cfg, n, np.random.default_rng(seed)))
    rng = np.random.default_rng(seed + 100)
    gone = rng.random(x["hist_mask"].shape[:1] + x["hist_mask"].shape[2:]) > present  # whole nodes absent
    gone[:, 0] = False
    x["hist_mask"] = x["hist_mask"] & ~gone[:, None, :]
    x["node_mask"] = x["hist_mask"][:, -1].copy()
    return x


def test_static_graph_has_fixed_float_inputs_and_no_npu_hostile_ops(small_graph):
    import onnx

    path, shape = small_graph
    g = onnx.load(str(path)).graph
    ops = {n.op_type for n in g.node}
    assert not ops & {"Shape", "Gather", "Where", "TopK", "NotEqual", "Equal", "Greater", "Less", "Not", "Cast",
                      "Div", "Sin", "Cos", "LogSoftmax", "GRU", "Loop", "If", "Softplus"}, ops
    assert [i.name for i in g.input] == list(FEED_NAMES)
    for i in g.input:
        assert i.type.tensor_type.elem_type == onnx.TensorProto.FLOAT, i.name
        dims = [d.dim_value if d.HasField("dim_value") else None for d in i.type.tensor_type.shape.dim]
        assert None not in dims and all(d > 0 for d in dims), (i.name, dims)
    sel = next(i for i in g.input if i.name == "node_select")
    assert [d.dim_value for d in sel.type.tensor_type.shape.dim] == [shape.batch, shape.n_nodes, shape.agents]


def test_static_graph_equals_the_shipped_dynamic_graph(model, small_graph, tmp_path):
    """Same windows through (a) the shipped export (quant.export, 3 decoded modes, ONNX Runtime, one agent per
    window node) and (b) the NPU graph + its CPU side: same 3 modes, same trajectories and log P."""
    path, shape = small_graph
    x = _windows(model, shape.batch, seed=3)
    dyn = export_model(model, tmp_path / "dyn.onnx", batch=4, decode_modes=3)
    d_traj, d_logp, d_idx = onnx_outputs(dyn, x)
    call = pack_windows(x, shape.batch, shape.agents)
    assert len(call) == 1 and list(call[0].windows) == [0, 1, 2]
    consts = NpuConstants.load(path.with_suffix(".json"))
    feed = stack_feeds(call, consts)
    out = npu_onnx_outputs(path, {k: feed[k][0] for k in FEED_NAMES})
    traj, logp, idx = decode_outputs(out, feed["anchor"][0], consts, 3)
    np.testing.assert_array_equal(idx, d_idx)
    np.testing.assert_allclose(logp, d_logp, atol=TOL)
    np.testing.assert_allclose(traj, d_traj, atol=TOL)


def test_static_graph_equals_pytorch_forward_scene_on_a_packed_call(model, small_graph):
    """A call whose windows need fewer rows than there are (unused rows, absent nodes) matches forward_scene."""
    path, shape = small_graph
    x = _windows(model, 2, seed=5, present=0.3)
    call = pack_windows(x, shape.batch, shape.agents)[0]
    assert list(call.windows) == [0, 1]  # the third slot is empty
    consts = NpuConstants.load(path.with_suffix(".json"))
    out = npu_onnx_outputs(path, {k: v[0] for k, v in stack_feeds([call], consts).items() if k in FEED_NAMES})
    traj, logp, idx = decode_outputs(out, target_anchor(call.scene, consts), consts, 3)
    r_traj, r_logp, r_idx = reference_outputs(model, call.scene, 3)
    np.testing.assert_array_equal(idx[:2], r_idx[:2])
    np.testing.assert_allclose(traj[:2], r_traj[:2], atol=TOL)
    np.testing.assert_allclose(logp[:2], r_logp[:2], atol=TOL)


def test_packed_call_is_the_windows_scene(model):
    """pack_windows gives each present node its own agent row with that node's history."""
    x = _windows(model, 5, seed=7)
    calls = pack_windows(x, batch=4, agents=60)
    used = np.concatenate([c.windows for c in calls])
    np.testing.assert_array_equal(used, np.arange(5))
    for c in calls:
        sc = c.scene
        assert sc["agent_hist"].shape[0] == 60 and sc["node_agent"].shape[0] == 4
        for slot, w in enumerate(c.windows):
            for n in np.flatnonzero(sc["node_mask"][slot]):
                np.testing.assert_array_equal(sc["agent_hist"][sc["node_agent"][slot, n]], x["hist"][w, :, n])
            np.testing.assert_array_equal(sc["node_mask"][slot, 1:], x["node_mask"][w, 1:])
    scene = scene_from_windows(x)
    assert scene["agent_hist"].shape[0] == 5 * 25  # the shipped path's layout, one row per node
    with pytest.raises(ConfigError):
        pack_windows(x, batch=4, agents=1)  # a window with 2+ present nodes cannot fit


def test_group_norm_rewrite_equals_group_norm_on_tiny_groups(model):
    """The NPU form of GroupNorm(φ_beh ⊙ φ_int) equals the model's on activations from 1e-4 to 10."""
    net = NpuSceneHiT(model).eval()
    dec = net.net.decoder.dec
    g = torch.Generator().manual_seed(0)
    for scale in (1e-4, 1e-2, 1.0, 10.0):
        O_beh = torch.randn(16, 64, generator=g) * scale
        O_int = torch.randn(16, 64, generator=g)
        with torch.no_grad():
            ref = dec.gn(dec.phi_beh(O_beh) * dec.phi_int(O_int))
            got = net._fused_group_norm(O_beh, O_int)
        np.testing.assert_allclose(got.numpy(), ref.numpy(), atol=2e-4, rtol=1e-4)


def test_pick_windows_never_draws_the_test_split():
    split = np.array([TRAIN, VAL, TEST, TRAIN, TEST, VAL, TRAIN, -1], np.int8)
    assert REPRESENTATIVE_SPLIT == TRAIN and ACCURACY_SPLIT == VAL
    np.testing.assert_array_equal(pick_windows(split, (TRAIN,)), [0, 3, 6])
    np.testing.assert_array_equal(pick_windows(split, (VAL,)), [1, 5])
    sub = pick_windows(split, (TRAIN, VAL), k=3, seed=1)
    assert len(sub) == 3 and set(split[sub]) <= {TRAIN, VAL}
    for bad in ((TEST,), (TRAIN, TEST), (), (-1,)):
        with pytest.raises(ConfigError):
            pick_windows(split, bad)
    with pytest.raises(ConfigError):
        pick_windows(np.full(4, TEST), (TRAIN,))  # nothing of the asked split


def test_npu_shape_rejects_empty_dims():
    with pytest.raises(ConfigError):
        NpuShape(batch=0)
    assert replace(NpuShape(), batch=8).batch == 8
