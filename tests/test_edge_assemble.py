"""edge.assemble + the runtime's budget: nearest-first selection, shed counts, and the numpy
twin of hit.model.model_inputs on real US-101 windows."""
import numpy as np
import pytest

from edge.assemble import INPUT_NAMES, model_inputs_np, nearest_first, translate_to_target
from edge.config import BudgetConfig, EdgeConfig, LoopConfig
from edge.runtime import EdgeRuntime
from transports.frames import TrackFrame


def test_nearest_first_against_sorted_reference():
    rng = np.random.default_rng(0)
    xy = rng.normal(size=(40, 2)) * 30
    ref = (3.0, -2.0)
    kept, shed = nearest_first(xy, ref, 7)
    d = np.hypot(xy[:, 0] - ref[0], xy[:, 1] - ref[1])
    slow = sorted(range(40), key=lambda i: (d[i], i))
    assert kept.tolist() == slow[:7]
    assert shed.tolist() == sorted(slow[7:])
    kept, shed = nearest_first(xy[:3], ref, 7)
    assert len(kept) == 3 and len(shed) == 0


def _frame(t, seq, xs, ys, ids=None, vy=20.0):
    n = len(xs)
    ids = np.arange(n) if ids is None else np.asarray(ids)
    return TrackFrame.from_rows("synthetic", t, seq, track_id=ids, x=np.asarray(xs, float),
                                y=np.asarray(ys, float), vx=np.zeros(n), vy=np.full(n, vy),
                                ax=np.zeros(n), ay=np.zeros(n))


def test_budget_shedding_counts_and_invariant():
    cfg = EdgeConfig(budget=BudgetConfig(max_targets=5, max_neighbors=2, max_objects=8),
                     loop=LoopConfig(warmup=False))
    rt = EdgeRuntime(cfg)
    n = 12
    xs = np.tile([0.0, 3.7, -3.7], 4)[:n]
    y0 = 8.0 * np.arange(n)                      # object i is 8 i m down the road
    for j in range(5):
        t = 50.0 + 0.2 * j
        pred, diag = rt.process(_frame(t, j, xs, y0 + 4.0 * j))
        assert diag.received == n
        assert diag.shed["object capacity"] == 4          # 12 objects, 8 tracked
        assert diag.shed["target budget"] == 3            # 8 tracked, 5 predicted
        assert diag.predicted == 5 == len(pred)
        assert diag.received == diag.predicted + diag.shed["object capacity"] + diag.shed["target budget"] + \
            diag.invalid_total
        # the five nearest to the reference point (origin) are answered
        d = np.hypot(xs, y0 + 4.0 * j)
        assert sorted(pred.track_id.tolist()) == sorted(np.argsort(d, kind="stable")[:5].tolist())
    # K = 2: inside the region (|dx| <= 6, |dy| <= 27.4) some targets have more than 2
    # neighbours among the 8 tracked objects; the featurizer's shed count is reported
    assert diag.shed["neighbour budget"] > 0


def test_invalid_objects_are_counted_not_answered():
    rt = EdgeRuntime(EdgeConfig(loop=LoopConfig(warmup=False)))
    f = _frame(10.0, 0, [0.0, 1.0, 2.0], [0.0, 10.0, 20.0])
    cols = f.tracks.columns()
    cols["vy"] = np.array([1.0, np.nan, 1.0])
    cols["ax"] = np.array([np.nan, 0.0, 0.0])
    from hit.schema import Tracks
    f = TrackFrame("synthetic", 10.0, 0, Tracks(**cols, sources=("synthetic",)))
    pred, diag = rt.process(f)
    assert diag.invalid == {"non-finite state": 1}
    assert pred.track_id.tolist() == [0, 2]
    assert rt.stats["acceleration missing"] == 1
    pred, diag = rt.process(_frame(9.0, 1, [0.0], [0.0]))      # time going back
    assert diag.invalid == {"time not increasing": 1} and len(pred) == 0


@pytest.fixture(scope="module")
def us101_windows(us101_path):
    from hit.data.loaders import load
    from hit.data.windows import make_windows

    tracks, _ = load(us101_path)
    w = make_windows(tracks, progress=False)
    nodes = w.hist_mask[:, -1].sum(axis=1)
    idx = np.argsort(-nodes, kind="stable")[:24]      # the most crowded windows, + a few sparse ones
    idx = np.concatenate([idx, np.arange(8)])
    return w.take(idx)


def test_model_inputs_twin_equals_torch_model_inputs(us101_windows):
    import torch  # tests may import torch; edge may not

    from featurizer.api import featurize_windows
    from hit.model import INPUT_NAMES as TORCH_NAMES
    from hit.model import model_inputs

    assert INPUT_NAMES == TORCH_NAMES
    w = us101_windows
    assert w.hist_mask[:, -1].sum(axis=1).max() >= 4          # real neighbours present
    feats = featurize_windows(w.hist, w.hist_mask, n_threads=1)
    ref = model_inputs(w, feats)
    got = model_inputs_np(w, feats)
    assert list(got) == list(INPUT_NAMES)
    for name in INPUT_NAMES:
        r = ref[name].numpy()
        assert got[name].dtype == r.dtype, name
        assert got[name].shape == r.shape, name
        np.testing.assert_array_equal(got[name], r, err_msg=name)
        assert got[name].flags.c_contiguous
    # features=None: zeros like model_inputs
    ref0, got0 = model_inputs(w, None), model_inputs_np(w, None)
    for name in INPUT_NAMES:
        np.testing.assert_array_equal(got0[name], ref0[name].numpy())
    assert isinstance(ref["hist"], torch.Tensor)


def test_translate_to_target_matches_windows_convention(us101_windows):
    w = us101_windows
    shift = np.array([1.0e5, -2.5e3])                       # a large source frame offset
    hist = w.hist.astype(np.float64)
    hist[..., 0:2] += shift
    out, origin = translate_to_target(np.where(w.hist_mask[..., None], hist, 0.0), w.hist_mask)
    np.testing.assert_allclose(origin, w.hist[:, -1, 0, 0:2] + shift, atol=1e-9)
    np.testing.assert_allclose(out, w.hist, atol=1e-5)


def test_runtime_windows_equal_training_windows_on_us101(us101_path):
    """The runtime's resampled, translated history of a target and its neighbours equals the
    offline training window (hit.data.windows) of the same vehicle at the same t0, for every
    vehicle both contain (the neighbour *sets* may differ: windows use lanes when known)."""
    from hit.data.loaders import load
    from hit.data.windows import make_windows
    from transports.replay import open_replay

    tracks, _ = load(us101_path)
    w = make_windows(tracks, progress=False)
    rt = EdgeRuntime(EdgeConfig(loop=LoopConfig(warmup=False)))
    with open_replay(us101_path, max_frames=161) as src:
        for frame in src:
            rt.process(frame)
    t_end = frame.t
    ph = rt.newest_phase
    k = ph.tick
    assert abs(rt.buffers.tick_time(k) - t_end) < 1e-6      # the last frame is on a grid instant
    sel = np.nonzero(np.abs(w.t0 - t_end) < 1e-3)[0]
    assert len(sel) >= 5
    keys, rows = [], []
    for i in sel.tolist():
        s = rt.buffers._slot_of_id.get(int(w.node_ids[i, 0]))
        if (s is not None and rt.phase_of_keys([rt.buffers.key[s]]) is ph  # predicted on this tick
                and rt.buffers.present(np.array([s]), k).all()):
            keys.append(int(rt.buffers.key[s]))
            rows.append(i)
    assert len(rows) >= 5
    inputs, _ = rt.window_inputs(np.array(keys))
    node_keys = ph.feat.node_ids[[ph.row[kk] for kk in keys]]
    compared = 0
    for b, i in enumerate(rows):
        ids_rt = [int(rt.buffers.track_id[rt.buffers.slot_of_key(kk)]) if kk >= 0 else -1 for kk in node_keys[b]]
        for n_w, tid in enumerate(w.node_ids[i].tolist()):
            if tid < 0 or tid not in ids_rt:
                continue
            n_r = ids_rt.index(tid)
            np.testing.assert_array_equal(inputs["hist_mask"][b, :, n_r], w.hist_mask[i, :, n_w])
            m = w.hist_mask[i, :, n_w]
            np.testing.assert_allclose(inputs["hist"][b, m, n_r], w.hist[i, m, n_w], atol=2e-4)
            compared += 1
        assert ids_rt[0] == w.node_ids[i, 0]
    assert compared > len(rows)                             # neighbours compared too


def test_empty_frames_and_silence_keep_the_grid_going():
    rt = EdgeRuntime(EdgeConfig(loop=LoopConfig(warmup=False)))
    for j in range(20):
        rt.process(_frame(20.0 + 0.1 * j, j, [0.0, 3.0], [1.0 * j, 5.0 + j]))
    pred, diag = rt.process(_frame(22.0, 20, [], []))
    assert len(pred) == 0 and diag.received == 0 and diag.predicted == 0
    pred, diag = rt.process(_frame(22.1, 21, [0.0], [21.0]))      # back after 0.2 s: continues
    assert len(pred) == 1 and rt.buffers.restarts == {}
    pred, diag = rt.process(_frame(30.0, 22, [0.0], [21.0]))      # 8 s of silence: restart
    assert rt.buffers.restarts["gap"] == 1 and bool(pred.cv_fallback[0])


def test_a_clock_reset_keeps_the_whole_run_restart_count():
    """A confirmed clock jump replaces the track buffers; the restarts counted before it stay counted."""
    rt = EdgeRuntime(EdgeConfig(loop=LoopConfig(warmup=False)))
    for j in range(10):
        rt.process(_frame(20.0 + 0.1 * j, j, [0.0], [1.0 * j]))
    rt.process(_frame(30.0, 10, [0.0], [10.0]))                   # 9 s of silence: one gap restart
    assert rt.buffers.restarts["gap"] == 1
    before = rt.buffers
    for j in range(11, 16):                                       # the clock steps back by 20 s and stays there
        rt.process(_frame(10.0 + 0.1 * j, j, [0.0], [1.0 * j]))
    assert rt.stats["clock reset"] == 1 and rt.buffers is not before
    assert rt.buffers.restarts["gap"] >= 1


def test_config_file_overrides_and_rejects_unknown_keys(tmp_path):
    import json

    from edge.config import load_config
    from hit.errors import ConfigError

    p = tmp_path / "edge.json"
    p.write_text(json.dumps({"budget": {"max_targets": 7}, "loop": {"deadline_ms": 25.0}}))
    cfg = load_config(p)
    assert cfg.budget.max_targets == 7 and cfg.loop.deadline_ms == 25.0 and cfg.grid == EdgeConfig().grid
    p.write_text(json.dumps({"budget": {"max_target": 7}}))
    with pytest.raises(ConfigError, match="max_target"):
        load_config(p)
    p.write_text(json.dumps({"model": {"kind": "onnx"}}))
    with pytest.raises(ConfigError, match="onnx_path"):
        load_config(p)


def test_id_churn_past_featurizer_capacity_restarts_it_counted():
    cfg = EdgeConfig(budget=BudgetConfig(max_targets=4, max_objects=4), loop=LoopConfig(warmup=False))
    rt = EdgeRuntime(cfg)
    for j in range(12):                           # 4 brand-new ids every 0.2 s
        pred, diag = rt.process(_frame(40.0 + 0.2 * j, j, [0.0, 3.0, -3.0, 0.0], [0.0, 10.0, 20.0, 30.0],
                                       ids=np.arange(4) + 4 * j))
        assert diag.predicted == 4 and bool(pred.cv_fallback.all())
    assert rt.stats["featurizer reset: capacity"] > 0
