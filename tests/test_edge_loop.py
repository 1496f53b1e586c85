"""edge.loop over the in-process transport with a replay of the real US-101 extract; stale
frames, a slow sink, diagnostics; `hit-edge run` end to end."""
import threading
import time

import numpy as np
import pytest

from edge.config import EdgeConfig, LoopConfig, ModelConfig
from edge.loop import StreamingLoop
from edge.runtime import EdgeRuntime
from transports.base import Sink
from transports.frames import Diagnostics, PredictionFrame
from transports.inproc import InprocChannel, InprocSink, InprocSource
from transports.publish import publish
from transports.replay import open_replay

N_FRAMES = 100


@pytest.fixture(scope="module")
def onnx_path(tmp_path_factory):
    import torch

    from hit.model import HiT
    from hit.checkpoint import save_checkpoint
    from quant.export import export_checkpoint

    torch.manual_seed(1)
    d = tmp_path_factory.mktemp("edge_loop")
    return export_checkpoint(save_checkpoint(d / "hit-s.pt", HiT().eval()), d / "hit-s.onnx", unroll=False)


@pytest.fixture(scope="module")
def us101_frames(us101_path):
    with open_replay(us101_path, max_frames=N_FRAMES) as src:
        return list(src)


def _drain(channel):
    out = []
    while len(channel):
        out.append(channel.get(0))
    return out


def test_loop_answers_every_frame_of_us101_replay(onnx_path, us101_path, us101_frames):
    cfg = EdgeConfig(model=ModelConfig(kind="onnx", onnx_path=str(onnx_path)),
                     # a queue for every answer: this test is about answering each frame; a publisher
                     # thread starved on a loaded machine must not drop any (dropping under a slow
                     # sink is test_slow_sink_never_blocks_the_loop's subject)
                     # gc_freeze off: the loop's start-up full collection over this process (torch loaded) can
                     # take most of a second on a loaded host, while the replay thread already publishes; the
                     # frames then queue and the cyclic times below measure the backlog, not the pace
                     loop=LoopConfig(answer="every", deadline_ms=50.0, warmup=False, publish_queue=2 * N_FRAMES,
                                     gc_freeze=False))
    rt = EdgeRuntime(cfg)
    tracks_in, preds_out = InprocChannel(4 * N_FRAMES), InprocChannel(4 * N_FRAMES)
    rt.warmup()
    # a replay publisher thread at 10x the recorded pace -> in-process channel -> the loop
    with open_replay(us101_path, max_frames=N_FRAMES, realtime=True, speed=10.0) as rep, \
            InprocSink(tracks_in, wire_format="binary") as pub_sink, InprocSource(tracks_in) as src, \
            InprocSink(preds_out) as sink:
        pub = threading.Thread(target=publish, args=(rep, pub_sink), daemon=True)
        pub.start()
        loop = StreamingLoop(src, sink, rt, max_frames=N_FRAMES)
        stats = loop.run()
        pub.join(10)
    out = _drain(preds_out)
    preds = [x for x in out if isinstance(x, PredictionFrame)]
    diags = [x for x in out if isinstance(x, Diagnostics)]
    assert stats["frames answered"] == N_FRAMES == len(preds) == len(diags)
    assert stats["stale frames dropped"] == 0 and stats["answers dropped: sink slow"] == 0
    for frame, pred, diag in zip(us101_frames, preds, diags):
        assert (pred.source, pred.seq, pred.t) == (frame.source, frame.seq, frame.t)
        assert sorted(pred.track_id.tolist()) == sorted(frame.tracks.track_id.tolist())
        assert (diag.seq, diag.received, diag.predicted) == (frame.seq, len(frame), len(pred))
        assert diag.processing_time_ms > 0 and diag.cyclic_time_ms >= 0
        assert diag.is_processing_in_time == (diag.processing_time_ms <= 50.0)
        assert diag.received == diag.predicted + diag.shed.get("target budget", 0) + \
            diag.shed.get("object capacity", 0) + diag.invalid_total
        assert np.all(np.isfinite(pred.points)) and np.all(pred.points[..., 2:4][pred.probs > 0] > 0)
    # frames arrive every ~10 ms at 10x: cyclic time follows the pace, not the processing time.
    # Summed, not per frame: on a loaded machine the replay thread falls behind and bursts, but
    # its last frame still cannot leave before (N - 1) x 10 ms of schedule.
    cyc = np.array([d.cyclic_time_ms for d in diags[1:]])
    assert cyc.sum() > 0.5 * (N_FRAMES - 1) * 10.0
    # the extract's first tracks reach 16 grid steps (3 s) within these 10 s: both kinds appear
    assert rt.stats["model predictions"] > 0 and rt.stats["cv predictions"] > 0
    last = preds[-1]
    assert (~last.cv_fallback).any() and np.all(last.n_modes[~last.cv_fallback] == 9)


def test_newest_frame_answered_stale_ones_ingested_and_counted(us101_frames):
    cfg = EdgeConfig(loop=LoopConfig(answer="newest", warmup=False, idle_timeout_s=0.3))
    rt = EdgeRuntime(cfg)
    ch, out = InprocChannel(1000), InprocChannel(1000)
    for f in us101_frames[:40]:
        ch.put(f)
    with InprocSource(ch) as src, InprocSink(out) as sink:
        loop = StreamingLoop(src, sink, rt, send_diagnostics=False)
        stats = loop.run()
    preds = _drain(out)
    assert stats["frames received"] == 40
    assert stats["frames answered"] + stats["stale frames dropped"] == 40
    assert stats["stale frames dropped"] >= 39 - 1 and preds[-1].seq == us101_frames[39].seq
    # stale frames still fed the history: 40 frames at 10 Hz = 20 grid ticks of each phase
    assert rt.buffers.phases == 2 and rt.stats["ticks"] == 20 * 2


class _HeldSink(Sink):
    """A real sink whose first message does not return until the loop has answered
    ``release_after`` frames (the slowest consumer there is); the frames answered by then are
    kept in ``answered_at_first_send``. A loop that waited for its sink would never get there:
    the wait ends after ``timeout_s`` (a failing test, not a hang)."""

    def __init__(self, release_after: int, timeout_s: float = 60.0):
        super().__init__("held")
        self.release_after, self.timeout_s = release_after, timeout_s
        self.loop = None
        self.got = []
        self.answered_at_first_send = None

    def _send(self, frame):
        if self.answered_at_first_send is None:
            end = time.monotonic() + self.timeout_s
            while self.loop.stats["frames answered"] < self.release_after and time.monotonic() < end:
                time.sleep(0.005)
            self.answered_at_first_send = self.loop.stats["frames answered"]
        self.got.append(frame)


def test_slow_sink_never_blocks_the_loop(us101_frames):
    cfg = EdgeConfig(loop=LoopConfig(answer="every", warmup=False, publish_queue=2))
    ch = InprocChannel(1000)
    for f in us101_frames[:30]:
        ch.put(f)
    sink = _HeldSink(release_after=30)
    with InprocSource(ch) as src, sink:
        loop = StreamingLoop(src, sink, EdgeRuntime(cfg), max_frames=30, send_diagnostics=False,
                             keep_diagnostics=10)
        sink.loop = loop
        stats = loop.run()
    assert stats["frames answered"] == 30
    assert sink.answered_at_first_send == 30         # every frame answered while the sink sat on one
    assert len(loop.diagnostics) == 10                  # bounded memory: only the newest kept ...
    assert len(loop.processing_ms) == 30                # ... but every frame's time for percentiles
    assert loop.processing_ms[-1] == np.float32(loop.diagnostics[-1].processing_time_ms)
    assert stats["answers dropped: sink slow"] >= 30 - 3  # one held in the sink, publish_queue=2 kept
    assert stats["answers published"] + stats["answers dropped: sink slow"] == 30
    assert len(sink.got) == stats["answers published"]
    assert sink.got[-1].seq == us101_frames[29].seq  # the newest answer got through


class _FailingSink(Sink):
    def __init__(self):
        super().__init__("failing")

    def _send(self, frame):
        raise RuntimeError("sink exploded")


def test_publisher_failure_is_reraised(us101_frames):
    ch = InprocChannel(100)
    for f in us101_frames[:5]:
        ch.put(f)
    from hit.errors import HitEdgeError
    with InprocSource(ch) as src, _FailingSink() as sink:
        loop = StreamingLoop(src, sink, EdgeRuntime(EdgeConfig(loop=LoopConfig(warmup=False, idle_timeout_s=0.5))))
        with pytest.raises(HitEdgeError, match="sink exploded"):
            loop.run()


def test_cli_run_replay_to_file(onnx_path, us101_path, tmp_path):
    from hit.cli import main
    from transports.file_io import read_frames

    out = tmp_path / "pred.bin"
    rc = main(["run", "--source", f"replay:{us101_path}", "--sink", f"file:{out}", "--model", str(onnx_path),
               "--max-frames", "40"])
    assert rc == 0
    frames = list(read_frames(out))
    preds = [f for f in frames if isinstance(f, PredictionFrame)]
    diags = [f for f in frames if isinstance(f, Diagnostics)]
    assert len(preds) == len(diags) == 40
    assert [p.seq for p in preds] == list(range(40))
    assert all(d.predicted == len(p) for p, d in zip(preds, diags))


def test_run_summary_reports_source_outages_by_the_sources_own_counter_names():
    from collections import Counter
    from pathlib import Path

    from edge.cli import OUTAGE_COUNTS, source_outages

    counts = Counter({"frames": 120, "objects": 900, "link lost": 1, "link restored": 1, "frames missed": 18,
                      "bus lost": 0})
    assert source_outages(counts) == {"link lost": 1, "link restored": 1, "frames missed": 18}
    assert source_outages(Counter(frames=3)) == {}
    # every name is one a transport really counts (a renamed counter would silently vanish here)
    code = "".join(p.read_text() for p in (Path(__file__).parent.parent / "transports").glob("*.py"))
    missing = [k for k in OUTAGE_COUNTS if f'"{k}"' not in code]
    assert not missing, missing


def test_run_warms_up_once_and_before_subscribing(monkeypatch):
    """``hit-edge run`` (edge.cli.main) warms the runtime up before it opens the source, so a live
    source's first frames never queue behind the JIT (the demo's publisher starts once the
    runtime has subscribed), and the loop does not warm up a second time."""
    from edge import cli
    from transports.base import Source

    events = []

    class _Src(Source):
        def _open(self):
            events.append("open source")

        def _recv(self, timeout):
            return None

        @property
        def exhausted(self):
            return True

    class _Sink(Sink):
        def _send(self, frame):
            pass

    real = EdgeRuntime.warmup

    def warmup(self):
        events.append("warmup")
        real(self)

    monkeypatch.setattr(EdgeRuntime, "warmup", warmup)
    cli.main(EdgeConfig(model=ModelConfig(kind="cv")), _Src("s"), _Sink("k"))
    assert events == ["warmup", "open source"]


def _seen_while_running(frames, loop_cfg: LoopConfig, probe) -> list:
    """Replay ``frames`` through a CV runtime with ``loop_cfg`` (answer every frame, no warm-up);
    ``probe()`` after each answer, in the loop thread."""
    from dataclasses import replace

    seen = []
    cfg = EdgeConfig(loop=replace(loop_cfg, answer="every", warmup=False, idle_timeout_s=0.3))
    ch, out = InprocChannel(1000), InprocChannel(1000)
    for f in frames:
        ch.put(f)
    with InprocSource(ch) as src, InprocSink(out) as sink:
        StreamingLoop(src, sink, EdgeRuntime(cfg), send_diagnostics=False,
                      on_answer=lambda p, d: seen.append(probe())).run()
    return seen


def test_gil_switch_interval_is_set_while_the_loop_runs_and_restored(us101_frames):
    import sys

    from hit.errors import ConfigError

    before = sys.getswitchinterval()
    seen = _seen_while_running(us101_frames[:5], LoopConfig(gil_switch_interval_ms=100), sys.getswitchinterval)
    assert len(seen) == 5 and all(s == pytest.approx(0.1) for s in seen)
    assert sys.getswitchinterval() == before
    with pytest.raises(ConfigError, match="gil_switch_interval_ms"):
        LoopConfig(gil_switch_interval_ms=0)


@pytest.mark.parametrize("freeze", [True, False])
def test_gc_heap_is_frozen_while_the_loop_runs_and_unfrozen_after(us101_frames, freeze):
    import gc

    assert gc.get_freeze_count() == 0          # nothing else in the test process freezes
    seen = _seen_while_running(us101_frames[:3], LoopConfig(gc_freeze=freeze), gc.get_freeze_count)
    assert len(seen) == 3
    if freeze:   # the warm heap (imports, the runtime, the transports) is in the permanent generation
        assert all(n > 10_000 for n in seen)
    else:
        assert seen == [0, 0, 0]
    assert gc.get_freeze_count() == 0


def test_warmup_compiles_every_numba_kernel_of_a_frame():
    """After ``EdgeRuntime.warmup`` in a fresh process, every numba kernel a frame calls has a
    compiled signature, so no frame pays for loading or compiling one (a kernel first called by
    frame 0 cost that frame 16 ms in the budget harness)."""
    import subprocess
    import sys
    from pathlib import Path

    code = """
from edge.config import EdgeConfig
from edge.runtime import EdgeRuntime
import edge.buffers, edge.sanitize, featurizer.kernels_window as kw
rt = EdgeRuntime(EdgeConfig())
kernels = {"write_ticks": edge.buffers.write_ticks, "gather_agents": edge.buffers.gather_agents,
           "stack_within_limits": edge.sanitize.stack_within_limits, "stream_frame_serial": kw.stream_frame_serial}
before = {k: len(f.signatures) for k, f in kernels.items()}
rt.warmup()
print({k: (before[k], len(f.signatures)) for k, f in kernels.items()})
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                         cwd=Path(__file__).resolve().parent.parent)
    assert out.returncode == 0, out.stderr
    counts = eval(out.stdout.strip().splitlines()[-1])  # noqa: S307 - our own subprocess's dict
    assert all(b == 0 and a >= 1 for b, a in counts.values()), counts


def test_sigterm_ends_hit_edge_run_cleanly_with_its_summary(tmp_path, ars408_log):
    """`hit-edge run` SIGTERMed mid-replay (as systemd or `hit-edge supervise` stop it) finishes
    the frame in hand, closes its sink and prints the summary: exit 0, not death by signal."""
    import json
    import signal
    import subprocess
    import sys

    cfg = tmp_path / "cv.json"
    cfg.write_text(json.dumps({"model": {"kind": "cv"}}))
    out = tmp_path / "pred.jsonl"
    child = subprocess.Popen([sys.executable, "-m", "hit.cli", "run", "--source", f"replay:{ars408_log}", "--realtime",
                              "--sink", f"file:{out}", "--config", str(cfg)],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline and (not out.is_file() or out.stat().st_size == 0):
            time.sleep(0.1)
        assert out.is_file() and out.stat().st_size > 0, "no answer written within 60 s"
        child.send_signal(signal.SIGTERM)
        _, err = child.communicate(timeout=30)
    finally:
        if child.poll() is None:
            child.kill()
    assert child.returncode == 0, err
    assert "hit-edge run: " in err and "frames" in err
    lines = out.read_text().splitlines()
    assert lines and all(json.loads(line) for line in lines)          # every written answer whole
