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
