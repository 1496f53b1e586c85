"""The transport interface: registry with lazy imports, in-process back-end, file sinks."""
from __future__ import annotations

import io
import json
import sys

import numpy as np
import pytest

from hit.errors import ConfigError, HitEdgeError, TransportUnavailable
from transports import base, make_sink, make_source, wire
from transports.file_io import FileSink, StdoutSink, read_frames
from transports.frames import Diagnostics, FrameError, PredictionFrame, TrackFrame
from transports.inproc import InprocChannel, InprocSink, InprocSource


def _frame(seq: int) -> TrackFrame:
    return TrackFrame.from_rows("cam", 10.0 + seq, seq, track_id=[1, 2], x=[0.1 * seq, 1.0], y=[5.0, 6.0])


def test_unknown_backend_and_missing_driver(monkeypatch):
    with pytest.raises(ConfigError, match="unknown source 'serialport'"):
        make_source("serialport")
    monkeypatch.setitem(base.SOURCES, "fancy", ("transports._driver_that_is_not_installed", "X"))
    with pytest.raises(TransportUnavailable, match="source 'fancy' is unavailable"):
        make_source("fancy")
    # the other back-ends still work
    assert isinstance(make_source("inproc", channel=InprocChannel()), InprocSource)


def test_importing_transports_loads_no_driver():
    import subprocess

    code = ("import transports, transports.base, transports.wire, sys; "
            "print(sorted(m for m in ('zenoh', 'can', 'cantools') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


@pytest.mark.parametrize("wire_format", [None, "binary", "json"])
def test_inproc_round_trip_and_drop_oldest(wire_format):
    ch = InprocChannel(maxsize=3)
    with InprocSink(ch, wire_format=wire_format) as sink, InprocSource(ch) as src:
        for k in range(5):
            sink.send(_frame(k))
        got = [src.recv(timeout=0.1) for _ in range(4)]
    assert got[:3] == [_frame(2), _frame(3), _frame(4)] and got[3] is None
    assert sink.dropped == {"channel full: oldest dropped": 2}
    assert src.counts["frames"] == 3 and src.counts["objects"] == 6


def test_inproc_source_counts_what_it_drops():
    ch = InprocChannel()
    ch.put(b"HITW garbage")
    ch.put(wire.encode(PredictionFrame.empty("cam", 1.0, 0)))
    ch.put(_frame(1))
    with InprocSource(ch) as src:
        assert src.recv(timeout=0.1) == _frame(1)
    assert src.dropped == {"undecodable payload": 1, "not a track frame": 1}
    assert "wire" in src.drop_examples["undecodable payload"]


def test_lifecycle_errors():
    src = InprocSource(InprocChannel())
    with pytest.raises(HitEdgeError, match="not opened"):
        src.recv(0)
    with src, pytest.raises(ConfigError, match="timeout"):
        src.recv(-1)
    with pytest.raises(HitEdgeError, match="closed"):
        src.recv(0)
    with pytest.raises(HitEdgeError, match="closed"):
        src.open()


def test_frame_invariants():
    with pytest.raises(FrameError, match="share one timestamp"):
        TrackFrame("cam", 1.0, 0, _frame(0).tracks)
    with pytest.raises(FrameError, match="duplicate track_id"):
        TrackFrame.from_rows("cam", 1.0, 0, track_id=[1, 1], x=[0, 0], y=[0, 0])
    with pytest.raises(FrameError, match="n_modes"):
        PredictionFrame("cam", 1.0, 0, track_id=[1], t_obj=[1.0], cv_fallback=[False], n_modes=[10],
                        probs=np.zeros((1, 9)), points=np.zeros((1, 9, 25, 5)))
    with pytest.raises(FrameError, match="shape"):
        PredictionFrame("cam", 1.0, 0, track_id=[1], t_obj=[1.0], cv_fallback=[False], n_modes=[1],
                        probs=np.zeros((1, 9)), points=np.zeros((1, 9, 12, 5)))
    obj = PredictionFrame("cam", 1.0, 0, track_id=[4], t_obj=[1.0], cv_fallback=[True], n_modes=[1],
                          probs=np.ones((1, 9)), points=np.ones((1, 9, 25, 5))).object(0)
    assert obj.probs.shape == (1,) and obj.points.shape == (1, 25, 5) and obj.cv_fallback


@pytest.mark.parametrize("name", ["out.bin", "out.jsonl"])
def test_file_sink_round_trip(tmp_path, name):
    frames = [_frame(0), PredictionFrame.empty("cam", 10.0, 0),
              Diagnostics("edge", "cam", 0, 10.0, 1.0, 100.0, True, 2, 0, {"budget": 2}, {})]
    with make_sink("file", path=tmp_path / name) as sink:
        for f in frames:
            sink.send(f)
    assert list(read_frames(tmp_path / name)) == frames


def test_stdout_sink_writes_json_lines():
    buf = io.StringIO()
    with StdoutSink(stream=buf) as sink:
        sink.send(_frame(3))
    doc = json.loads(buf.getvalue())
    assert doc["kind"] == "track_frame" and doc["seq"] == 3 and len(doc["objects"]) == 2
    with pytest.raises(HitEdgeError, match="cannot send"):
        with FileSink("/dev/null") as s:
            s.send("not a frame")


def test_drop_oldest_queue_bounds_and_deadline():
    import threading
    import time

    q = base.DropOldestQueue(maxsize=2)
    assert [q.put(k) for k in range(4)] == [True, True, False, False]
    assert len(q) == 2 and q.get(0) == 2 and q.get(0) == 3
    t0 = time.monotonic()
    assert q.get(0.05) is None and time.monotonic() - t0 >= 0.045   # waited to the deadline
    threading.Timer(0.05, q.put, args=("late",)).start()
    assert q.get(5.0) == "late"                                      # woken by put, not the timeout
    with pytest.raises(ConfigError, match="InprocChannel maxsize must be >= 1"):
        InprocChannel(0)


def test_checked_replace_names_the_unknown_key():
    from transports.zenoh_io import ZenohConfig, ZenohSource

    cfg = ZenohConfig()
    assert base.checked_replace(cfg, {}, "x") is cfg
    assert base.checked_replace(cfg, {"node": "n2"}, "x").node == "n2"
    with pytest.raises(ConfigError, match=r"ZenohSource: unknown option \['qeue_size'\].*'queue_size'"):
        ZenohSource(qeue_size=3)


def test_publish_sends_an_already_received_first_frame():
    from transports.publish import publish

    src_ch, out_ch = InprocChannel(16), InprocChannel(16)
    for k in range(5):
        src_ch.put(_frame(k))
    with InprocSource(src_ch) as src, InprocSink(out_ch) as sink:
        first = src.recv(timeout=0.1)
        counts = publish(src, sink, first=first, max_frames=3, idle_timeout_s=0.0)
    assert counts == {"frames": 3, "objects": 6}
    assert [out_ch.get(0) for _ in range(4)] == [_frame(0), _frame(1), _frame(2), None]
    assert len(src_ch) == 2                     # frames 3 and 4 were not taken


def _prediction_arrays(n: int = 3, seed: int = 0):
    from transports.frames import HORIZON, MAX_MODES, N_FIELDS

    rng = np.random.default_rng(seed)
    n_modes = np.array([2, 0, MAX_MODES][:n], np.int64)
    probs = rng.random((n, MAX_MODES)).astype(np.float32)
    points = rng.standard_normal((n, MAX_MODES, HORIZON, N_FIELDS)).astype(np.float32)
    return dict(track_id=np.arange(n, dtype=np.int64) + 7, t_obj=np.full(n, 1.5), cv_fallback=np.zeros(n, bool),
                n_modes=n_modes, probs=probs, points=points)


def _reference_pad(arrays):
    """Slow reference: padding past n_modes zeroed, object by object."""
    probs, points = arrays["probs"].copy(), arrays["points"].copy()
    for i, m in enumerate(arrays["n_modes"]):
        probs[i, m:] = 0.0
        points[i, m:] = 0.0
    return probs, points


def test_prediction_frame_never_changes_or_freezes_a_callers_writeable_arrays():
    a = _prediction_arrays()
    before = {k: v.copy() for k, v in a.items()}
    f = PredictionFrame("cam", 2.0, 5, **a)
    probs, points = _reference_pad(before)
    np.testing.assert_array_equal(f.probs, probs)
    np.testing.assert_array_equal(f.points, points)
    for k, v in a.items():
        assert v.flags.writeable, k                          # the caller's array is not frozen
        np.testing.assert_array_equal(v, before[k])          # nor changed (its padding is not zeroed)
        assert not np.shares_memory(getattr(f, k), v), k     # the frame holds a copy
        assert not getattr(f, k).flags.writeable, k
    a["points"][0, 0] += 1.0
    a["track_id"][0] = 99
    np.testing.assert_array_equal(f.points, points)          # later changes do not reach the frame
    assert f.track_id[0] == 7


def test_prediction_frame_keeps_handed_over_arrays_without_a_copy():
    from transports.frames import hand_over

    a = _prediction_arrays()
    a["probs"], a["points"] = _reference_pad(a)
    f = PredictionFrame("cam", 2.0, 5, **hand_over(**a))
    for k in ("track_id", "t_obj", "cv_fallback", "probs", "points"):
        assert np.shares_memory(getattr(f, k), a[k]), k
    # same content whichever way the arrays came in (handed over dirty, or writeable)
    assert (PredictionFrame("cam", 2.0, 5, **hand_over(**_prediction_arrays()))
            == PredictionFrame("cam", 2.0, 5, **_prediction_arrays()) == f)


def test_prediction_frame_copies_handed_over_arrays_with_dirty_padding_or_a_writeable_base():
    from transports.frames import hand_over

    a = _prediction_arrays()
    clean_probs, clean_points = _reference_pad(a)
    a["points"][1, 0, 0, 0] = -0.0                           # object 1 has no modes: all padding
    a["points"][1, 1:] = 0.0
    a["probs"][1] = 0.0
    a["probs"][1, 3] = np.nan
    raw = {k: v.copy() for k, v in a.items()}
    f = PredictionFrame("cam", 2.0, 5, **hand_over(**a))
    np.testing.assert_array_equal(f.probs, clean_probs)
    assert not np.signbit(f.points[1]).any()                 # -0.0 padding became +0.0
    assert not np.shares_memory(f.points, a["points"]) and not np.shares_memory(f.probs, a["probs"])
    assert np.array_equal(a["probs"], raw["probs"], equal_nan=True)   # the handed-over input is untouched
    assert np.signbit(a["points"][1, 0, 0, 0])
    # a read-only view of a writeable array is not given up: copied
    b = _prediction_arrays()
    b["probs"], b["points"] = _reference_pad(b)
    view = b["points"].view()
    view.setflags(write=False)
    g = PredictionFrame("cam", 2.0, 5, **{**b, "points": view})
    assert not np.shares_memory(g.points, b["points"])
    b["points"][0, 0, 0, 0] += 1.0
    np.testing.assert_array_equal(g.points, clean_points)
    # a dtype conversion is the frame's own array already
    h = PredictionFrame("cam", 2.0, 5, **{**b, "probs": b["probs"].astype(np.float64)})
    np.testing.assert_array_equal(h.probs, b["probs"])

