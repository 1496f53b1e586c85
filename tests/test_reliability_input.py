"""Bad tracked objects. Each category is detected, counted by reason, logged
rate-limited, and the other objects of the frame keep their (model) predictions -- checked
against a twin runtime that never saw the bad input."""
import logging
import struct
import zlib
from collections import Counter

import numpy as np
import pytest

from edge.config import BudgetConfig, EdgeConfig, LoopConfig
from edge.predictor import Predictor
from edge.runtime import EdgeRuntime
from edge.sanitize import FrameSanitizer, RateLimitedLog, SanitizeConfig
from hit.errors import ConfigError, DecodeError
from hit.schema import Tracks
from transports import wire
from transports.frames import TrackFrame
from transports.inproc import InprocChannel, InprocSource

N_OBJ = 6
T0 = 100.0
WARM = 40          # 4 s at 10 Hz: every object has its 16 ticks of history


class MixingPredictor(Predictor):
    """A deterministic stand-in for the model whose output depends on every input of the
    window (the target's and its neighbours' history, the masks), so a bad object leaking
    into another's window changes that object's answer. Two modes."""

    n_nodes = None
    n_modes = 2

    def predict(self, inputs):
        hist, mask = inputs["hist"].astype(np.float64), inputs["hist_mask"]
        b = hist.shape[0]
        mix = (hist * mask[..., None]).sum(axis=(1, 2))                       # (B, 6)
        k = np.arange(1, 26)[None, None, :]
        traj = np.zeros((b, 2, 25, 5))
        traj[..., 0] = 1e-3 * mix[:, None, None, 0] + 0.01 * k * np.array([1.0, -1.0])[None, :, None]
        traj[..., 1] = hist[:, -1, 0, 3][:, None, None] * 0.2 * k + 1e-4 * mix[:, None, None, 1]
        traj[..., 2:4] = 1.0
        return traj.astype(np.float32), np.tile(np.array([0.7, 0.3], np.float32), (b, 1))


def _runtime(**budget) -> EdgeRuntime:
    cfg = EdgeConfig(budget=BudgetConfig(**budget) if budget else BudgetConfig(), loop=LoopConfig(warmup=False))
    return EdgeRuntime(cfg, predictor=MixingPredictor())


def _frame(k: int, t: float | None = None, n: int = N_OBJ, ids=None, **override) -> TrackFrame:
    """Frame k of a steady scene: object i in lane i (3.5 m apart), 20 m/s along y, 10 Hz."""
    t = T0 + 0.1 * k if t is None else t
    ids = np.arange(n) if ids is None else np.asarray(ids)
    cols = dict(x=3.5 * np.arange(n, dtype=float), y=10.0 + 2.0 * k + np.arange(n, dtype=float),
                vx=np.zeros(n), vy=np.full(n, 20.0), ax=np.zeros(n), ay=np.zeros(n))
    for name, (i, v) in override.items():
        cols[name] = cols[name].copy()
        cols[name][i] = v
    return TrackFrame.from_rows("synthetic", t, k, track_id=ids, **cols)


def _drop_rows(f: TrackFrame, rows) -> TrackFrame:
    keep = np.setdiff1d(np.arange(len(f)), rows)
    cols = {k: v[keep] for k, v in f.tracks.columns().items()}
    return TrackFrame(f.source, f.t, f.seq, Tracks(**cols, sources=f.tracks.sources))


def _warm(*rts, n_frames: int = WARM):
    for k in range(n_frames):
        for rt in rts:
            rt.process(_frame(k))


def _invariant(diag):
    return diag.received == (diag.predicted + diag.shed.get("object capacity", 0)
                             + diag.shed.get("target budget", 0) + diag.invalid_total)


def _same_answer(a, b):
    assert a.track_id.tolist() == b.track_id.tolist()
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_array_equal(a.probs, b.probs)
    np.testing.assert_array_equal(a.cv_fallback, b.cv_fallback)


# -- objects -------------------------------------------------------------------------------
@pytest.mark.parametrize("override, reason", [
    ({"x": (2, np.nan), "vy": (4, np.inf)}, {"non-finite state": 2}),
    ({"x": (1, 3e5)}, {"extreme position": 1}),
    ({"y": (3, -1e9)}, {"extreme position": 1}),
    ({"vy": (2, 250.0)}, {"extreme speed": 1}),
    ({"vx": (0, -1e6), "vy": (0, np.nan)}, {"non-finite state": 1}),   # first reason wins, counted once
    ({"ax": (5, 900.0)}, {"extreme acceleration": 1}),
    ({"x": (1, -np.inf), "ay": (3, -1e4), "vy": (4, 101.0)},
     {"non-finite state": 1, "extreme acceleration": 1, "extreme speed": 1}),
])
def test_bad_objects_cost_only_themselves(override, reason):
    """A frame with bad rows answers exactly as the same frame without them, by the model."""
    a, b = _runtime(), _runtime()
    _warm(a, b)
    bad_rows = sorted({i for i, _ in override.values()})
    pa, da = a.process(_frame(WARM, **override))
    pb, db = b.process(_drop_rows(_frame(WARM), bad_rows))
    assert da.invalid == reason
    assert db.invalid == {}
    assert _invariant(da)
    _same_answer(pa, pb)
    assert not pa.cv_fallback.any() and len(pa) == N_OBJ - len(bad_rows)
    # and the next, clean frame too: nothing of the bad rows entered the buffers
    _same_answer(a.process(_frame(WARM + 1))[0], b.process(_frame(WARM + 1))[0])


def test_missing_acceleration_is_zero_not_rejected():
    rt = _runtime()
    _warm(rt)
    pred, diag = rt.process(_frame(WARM, ax=(2, np.nan)))
    assert diag.invalid == {} and len(pred) == N_OBJ
    assert rt.stats["acceleration missing"] == 1


def test_a_frame_of_only_bad_objects_does_not_punch_a_hole_into_history():
    a, b = _runtime(), _runtime()
    _warm(a, b)
    pa, da = a.process(_frame(WARM, x=(slice(None), np.nan)))
    assert da.invalid == {"non-finite state": N_OBJ} and len(pa) == 0
    assert a.stats["frames with no valid object (not ingested)"] == 1
    # the next frame is answered by the model, as if the bad frame had never come
    pa, _ = a.process(_frame(WARM + 1))
    pb, _ = b.process(_frame(WARM + 1))
    assert not pa.cv_fallback.any()
    _same_answer(pa, pb)


def test_empty_frame_is_answered_and_costs_no_history():
    a, b = _runtime(), _runtime()
    _warm(a, b)
    pe, de = a.process(TrackFrame("synthetic", T0 + 0.1 * WARM, WARM, Tracks.empty(("synthetic",))))
    assert len(pe) == 0 and de.received == 0 and de.invalid == {} and de.shed == {}
    assert a.stats["empty frames (not ingested)"] == 1
    for k in (WARM + 1, WARM + 2, WARM + 3):
        pa, _ = a.process(_frame(k))
        pb, _ = b.process(_frame(k))
        assert not pa.cv_fallback.any()
        _same_answer(pa, pb)


def test_more_objects_than_the_budget_are_shed_farthest_first():
    rt = _runtime(max_objects=8, max_targets=8, max_neighbors=4)
    n = 12
    for k in range(3):
        pred, diag = rt.process(_frame(k, n=n, x=(0, np.nan)))
    assert diag.invalid == {"non-finite state": 1}
    assert diag.shed["object capacity"] == 3          # 11 valid, 8 tracked
    assert _invariant(diag)
    assert pred.track_id.tolist() == list(range(1, 9))  # the nearest (lanes 1..8) of the valid ones


# -- identity: id reuse after a gap, impossible jumps --------------------------------------
def test_id_reused_after_a_gap_starts_fresh_and_others_keep_the_model():
    rt = _runtime()
    _warm(rt)
    others = [i for i in range(N_OBJ) if i != 3]
    for k in range(WARM, WARM + 10):                  # object 3 gone for 1 s
        pred, _ = rt.process(_drop_rows(_frame(k), [3]))
    assert not pred.cv_fallback.any()
    # a different object takes id 3, 100 m further on, 1 s later
    pred, diag = rt.process(_frame(WARM + 10, y=(3, 500.0)))
    assert diag.invalid == {} and len(pred) == N_OBJ
    fb = dict(zip(pred.track_id.tolist(), pred.cv_fallback.tolist()))
    assert fb[3] is True                              # no history inherited
    assert not any(fb[i] for i in others)
    # (unseen for more than max_gap_s, id 3 had been forgotten: the reuse is a new object)
    # its prediction starts from its own position (constant velocity from the new sample)
    i3 = pred.track_id.tolist().index(3)
    assert pred.points[i3, 0, 0, 1] == pytest.approx(500.0 + 20.0 * 0.2)


def test_ids_back_after_a_source_pause_are_restarted_and_counted():
    rt = _runtime()
    _warm(rt)
    pred, diag = rt.process(_frame(WARM + 10))        # no frame for 1 s (> max_gap_s = 0.5 s)
    assert diag.invalid == {} and len(pred) == N_OBJ and pred.cv_fallback.all()
    assert rt.buffers.restarts["gap"] == N_OBJ        # every id: a new instance, no interpolation


def test_impossible_jump_restarts_that_track_only():
    rt = _runtime()
    _warm(rt)
    pred, diag = rt.process(_frame(WARM, x=(2, 3.5 * 2 + 400.0)))   # 400 m in 0.1 s
    assert diag.invalid == {} and len(pred) == N_OBJ
    assert rt.buffers.restarts["jump"] == 1
    fb = dict(zip(pred.track_id.tolist(), pred.cv_fallback.tolist()))
    assert fb[2] is True and not any(v for i, v in fb.items() if i != 2)


# -- frame time ----------------------------------------------------------------------------
def _run(rt, frames):
    return [rt.process(f) for f in frames]


@pytest.mark.parametrize("t_bad, reason", [
    (T0 + 0.1 * (WARM - 1), "time duplicated"),
    (T0 + 0.1 * (WARM - 1) - 0.05, "time not increasing"),
    (T0 + 0.1 * WARM - 1.0, "time not increasing"),
    (1e20, "time extreme"),
    (-1e20, "time extreme"),
])
def test_one_bad_timestamp_costs_one_frame(t_bad, reason):
    """Duplicated, late, far-future, far-past or absurd: that frame is wholly invalid, and
    the stream goes on exactly as if it had never come (history kept, model answers)."""
    a, b = _runtime(), _runtime()
    _warm(a, b)
    pa, da = a.process(_frame(WARM, t=t_bad))
    assert da.invalid == {reason: N_OBJ} and len(pa) == 0 and _invariant(da)
    for k in (WARM, WARM + 1, WARM + 2):
        pa, da = a.process(_frame(k))
        pb, _ = b.process(_frame(k))
        assert da.invalid == {}
        assert not pa.cv_fallback.any()
        _same_answer(pa, pb)
    assert a.stats["clock reset"] == 0


@pytest.mark.parametrize("shift, reason", [(+300.0, "time jump forward"), (-300.0, "time jump backward")])
def test_a_one_frame_clock_glitch_is_answered_by_cv_and_costs_no_history(shift, reason):
    a, b = _runtime(), _runtime()
    _warm(a, b)
    pa, da = a.process(_frame(WARM, t=T0 + 0.1 * WARM + shift))
    assert da.invalid == {} and _invariant(da)
    assert len(pa) == N_OBJ and pa.cv_fallback.all()              # every object answered
    assert pa.points[0, 0, 0, 1] == pytest.approx(10.0 + 2.0 * WARM + 20.0 * 0.2)
    assert a.stats[f"{reason} (answered by CV, not ingested)"] == 1
    for k in (WARM, WARM + 1, WARM + 2):                          # the glitch left no trace
        pa, _ = a.process(_frame(k))
        pb, _ = b.process(_frame(k))
        assert not pa.cv_fallback.any()
        _same_answer(pa, pb)
    assert a.stats["clock reset"] == 0


@pytest.mark.parametrize("shift", [+600.0, -600.0])
def test_a_real_clock_jump_restarts_tracks_and_answers_every_frame(shift):
    rt = _runtime()
    _warm(rt)
    out = _run(rt, [_frame(k, t=T0 + shift + 0.1 * k) for k in range(WARM, WARM + 40)])
    assert rt.stats["clock reset"] == 1
    assert out[0][0].cv_fallback.all() and out[0][1].invalid == {}
    assert all(d.invalid == {} and len(p) == N_OBJ for p, d in out)       # every frame answered
    assert out[1][0].cv_fallback.all()               # history restarted on the new clock ...
    assert not out[-1][0].cv_fallback.any()           # ... and rebuilt: the model answers again


def test_sanitize_config_is_checked():
    with pytest.raises(ConfigError, match="max_speed_mps"):
        SanitizeConfig(max_speed_mps=0.0)
    with pytest.raises(ConfigError, match="forward_jump_s"):
        SanitizeConfig(forward_jump_s=float("nan"))


# -- logging ------------------------------------------------------------------------------
class FakeClock:
    def __init__(self):
        self.now = 0.0

    def __call__(self):
        return self.now


def test_rejections_are_logged_rate_limited(caplog):
    clock = FakeClock()
    rt = _runtime()
    rt.sanitizer = FrameSanitizer(log_=RateLimitedLog(logging.getLogger("hit_edge.sanitize"), 10.0, clock))
    caplog.set_level(logging.WARNING, logger="hit_edge.sanitize")
    for k in range(50):                               # a sensor sending one NaN object per frame
        clock.now = k / 8                             # (exact binary fractions of a second)
        rt.process(_frame(k, x=(1, np.nan)))
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 1 and "object rejected: non-finite state: 1 (total 1)" in lines[0]
    for k in range(50, 110):                          # past 10 s: one more line, with the count since
        clock.now = k / 8
        rt.process(_frame(k, x=(1, np.nan)))
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 2
    assert "non-finite state: 80 in the last 10 s (total 81)" in lines[1]
    assert rt.sanitizer.log.totals["object rejected: non-finite state"] == 110


# -- every source: the wire and its duplicate ids -------------------------------------------
def _dup_binary(f: TrackFrame, row_from: int, row_to: int) -> bytes:
    """Binary wire bytes of ``f`` with row ``row_to``'s track_id overwritten by ``row_from``'s
    (the track_id column comes first after the row count), CRC re-sealed."""
    data = bytearray(wire.encode_binary(f))
    src = f.source.encode()
    off = 16 + 1 + len(src) + 16 + 4
    data[off + 8 * row_to: off + 8 * row_to + 8] = struct.pack("<q", int(f.tracks.track_id[row_from]))
    body = bytes(data[16:])
    data[12:16] = struct.pack("<I", zlib.crc32(body))
    return bytes(data)


@pytest.mark.parametrize("fmt", ["binary", "json"])
def test_duplicate_ids_on_the_wire_drop_only_the_later_rows(fmt):
    f = _frame(WARM)
    if fmt == "binary":
        data = _dup_binary(f, 1, 4)
    else:
        import json
        doc = json.loads(wire.encode_json(f))
        doc["objects"][4]["track_id"] = doc["objects"][1]["track_id"]
        data = json.dumps(doc).encode()
    with pytest.raises(DecodeError, match="duplicate track_id"):
        wire.decode(data)                            # strict by default
    repairs = Counter()
    g = wire.decode(data, repairs=repairs)
    assert repairs == {wire.DUPLICATE_ROWS: 1}
    assert g == _drop_rows(f, [4])
    # through a source: the frame is kept, the row counted, the runtime answers the rest
    ch = InprocChannel(4)
    ch.put(data)
    with InprocSource(ch) as src:
        got = src.recv(timeout=1.0)
    assert src.dropped == {wire.DUPLICATE_ROWS: 1}
    a, b = _runtime(), _runtime()
    _warm(a, b)
    _same_answer(a.process(got)[0], b.process(_drop_rows(f, [4]))[0])


@pytest.mark.parametrize("fmt", ["binary", "json"])
def test_bad_objects_survive_the_wire_and_are_caught_by_the_runtime(fmt):
    f = _frame(WARM, x=(0, np.nan), vy=(3, np.inf), y=(5, 1e12))
    g = wire.decode(wire.encode(f, fmt))
    a, b = _runtime(), _runtime()
    _warm(a, b)
    pa, da = a.process(g)
    assert da.invalid == {"non-finite state": 2, "extreme position": 1}
    _same_answer(pa, b.process(_drop_rows(_frame(WARM), [0, 3, 5]))[0])


# -- the per-category figures of the docs table (reliability.bad_objects) ------------------
@pytest.mark.parametrize("model", ["runtime default", "mixing stand-in"])
def test_bad_object_categories_detected_and_nothing_lost(model):
    """With the shipped runtime default (the scene-level int8 model: every target's answer sees
    its neighbours) and with the stand-in whose answers mix every input of the window: each
    defect detected, no frame lost, every good object's model answer bit-identical to the
    defect-free twin's (the defect object is rejected before the buffers in both)."""
    from reliability import bad_objects

    factory = None if model == "runtime default" else MixingPredictor     # None: bad_objects' default
    if factory is None:
        assert bad_objects.shipped_onnx_predictor().is_scene
    cats = bad_objects.run_categories(n_inject=2, predictor_factory=factory, progress=False)
    assert len(cats) == 13
    for c in cats:
        assert c.inputs == 2
        assert c.detected == 2, c.to_dict()
        assert c.frames_lost == 0, c.to_dict()
        no_twin = c.category.startswith(("impossible jump", "id reused"))
        if "crowd" not in c.category and not no_twin:
            assert c.changed == 0, c.to_dict()     # bit-identical to the defect-free twin
            assert c.compared >= 2 * (N_OBJ_SCENE - 1), c.to_dict()    # ... over model answers


N_OBJ_SCENE = 8     # bad_objects.Scene's default


def test_bad_objects_report_names_the_model_file_and_its_sha256():
    from hit.paths import RUNTIME_ONNX, file_sha256
    from reliability import bad_objects

    cat = bad_objects.Category("x", inputs=1, detected=1)
    doc = bad_objects.report([cat], 0, "p", model_path=RUNTIME_ONNX)
    assert doc["model_file"] == "hit-s-scene-strided-int8.onnx" == RUNTIME_ONNX.name
    assert doc["model_sha256"] == file_sha256(RUNTIME_ONNX) and len(doc["model_sha256"]) == 64
    assert doc["categories"] == [cat.to_dict()] and "scene-level" in doc["note"]
    assert f"`{RUNTIME_ONNX.name}` (sha256 {doc['model_sha256']})" in doc["note"]     # rendered by the table


def test_sanitizer_bounds_come_from_the_edge_config(tmp_path):
    """A config file's ``sanitize`` part reaches the runtime's sanitizer: a speed the default
    accepts (60 m/s) is rejected under a 50 m/s bound, counted by reason."""
    import json

    from edge.config import ModelConfig, load_config

    path = tmp_path / "edge.json"
    path.write_text(json.dumps({"sanitize": {"max_speed_mps": 50.0}, "model": {"kind": "cv"}}))
    strict, default = EdgeRuntime(load_config(path)), EdgeRuntime(EdgeConfig(model=ModelConfig(kind="cv")))
    assert strict.sanitizer.cfg.max_speed_mps == 50.0
    frame = TrackFrame.from_rows("s", 10.0, 0, track_id=[1, 2], x=[0.0, 5.0], y=[0.0, 30.0], vx=[0.0, 0.0],
                                 vy=[60.0, 20.0])
    _, d_strict = strict.process(frame)
    _, d_default = default.process(frame)
    assert d_default.predicted == 2 and sum(d_default.invalid.values()) == 0
    assert d_strict.predicted == 1 and sum(d_strict.invalid.values()) == 1


def test_stack_within_limits_agrees_with_check_states():
    """The one-call fast path (``edge.sanitize.stack_within_limits``) against the numpy checks
    (``FrameSanitizer.check_states``, the reference): the same states, and "every row passes as
    it is" exactly when the checks keep every row and change nothing (no missing acceleration)."""
    from edge.sanitize import stack_within_limits

    c = SanitizeConfig()
    san = FrameSanitizer(c)
    rng = np.random.default_rng(8)
    seen = Counter()
    for _ in range(400):
        n = int(rng.integers(0, 12))
        st = np.column_stack([rng.uniform(-1, 1, (n, 2)) * c.max_abs_position_m * 1.02,
                              rng.uniform(-1, 1, (n, 2)) * c.max_speed_mps * 0.75,
                              rng.uniform(-1, 1, (n, 2)) * c.max_abs_accel_mps2 * 1.02])
        if n and rng.random() < 0.3:
            st[rng.integers(n), rng.integers(6)] = rng.choice([np.nan, np.inf, -np.inf])
        got, ok = stack_within_limits(*st.T.copy(), float(c.max_abs_position_m), float(c.max_abs_accel_mps2),
                                      float(c.max_speed_mps))
        np.testing.assert_array_equal(got, st)
        ref = st.copy()
        stats = Counter()
        kept = san.check_states(ref, Counter(), stats)
        expect = len(kept) == n and not stats["acceleration missing"]
        assert ok == expect
        seen[ok] += 1
    assert seen[True] > 40 and seen[False] > 40


def test_read_only_columns_take_the_numpy_checks_with_the_same_result():
    """A frame whose columns are read-only views (any source may hand such arrays over) is
    checked by the numpy path, not by a second compiled type of the numba kernel, with the same
    rows and states."""
    from edge.sanitize import stack_within_limits

    rng = np.random.default_rng(2)
    cols = {k: rng.normal(0, 5, 6) for k in ("x", "y", "vx", "vy", "ax", "ay")}
    cols["vx"][2] = 500.0                                       # one extreme speed
    ro = {k: np.frombuffer(v.tobytes(), np.float64) for k, v in cols.items()}
    assert not ro["x"].flags.writeable
    frames = [TrackFrame("s", 1.0, 0, Tracks.from_columns(track_id=np.arange(6), t=np.ones(6), **c))
              for c in (cols, ro)]
    assert not frames[1].tracks.x.flags.writeable                # kept as given
    n_sig = len(stack_within_limits.signatures)
    got = [FrameSanitizer().objects(f, Counter(), Counter()) for f in frames]
    for a, b in zip(got[0], got[1]):
        np.testing.assert_array_equal(a, b)
    assert list(got[0][0]) == [0, 1, 3, 4, 5]
    assert len(stack_within_limits.signatures) <= max(n_sig, 1)
