"""Fault injection: the faults an onboard runtime meets, each run for real and measured.

Each scenario returns a JSON-able dict (``fault``, ``survived``, ``frames_lost`` -- frames the
runtime received but did not answer, which must be 0 -- ``model_file`` and ``model_sha256``,
and its own figures); ``hit-edge faults`` runs them all and writes
``docs/reliability/faults.json`` for ``hit-edge reliability-table``;
tests/test_reliability_faults.py runs each and asserts on it. Every scenario runs the model the
runtime ships as its default, ``hit.paths.RUNTIME_ONNX`` (the scene-level static-int8 file),
so what is tested is what ``hit-edge run`` loads.

- ``zenoh_router_restart``: a Zenoh router *process* (``tcp/127.0.0.1:PORT``, multicast
  scouting off) is killed (SIGKILL) while a publisher process streams track frames to the
  runtime (both Zenoh clients), and restarted on the same port ``down_s`` later. Zenoh
  reconnects the clients by itself (``transports.zenoh_io``); the runtime must keep
  running, resume, and report the gap: ``ZenohSource.gaps`` (frames missed by ``seq``,
  frame-time gap) and the link outage. Every published frame is either received (and then
  answered) or counted missed in a gap.
- ``can_pty_loss``: ARS408 cycles over slcan on a ``socat`` pty pair; socat is stopped
  (the pty closes) and started again with the same link names ``down_s`` later. The
  ``CanSource`` must reconnect with backoff (counted, logged) and frames resume.
- ``model_file_faults``: the model file missing, corrupted (one byte flipped), truncated,
  or not a model at all -> ``EdgeRuntime`` start-up and ``hit-edge run`` fail with a
  ``ModelLoadError`` naming the file (and the expected / actual sha256 from the model card).
- ``inference_exceptions``: the model call raises (``FlakyPredictor``) or returns
  non-finite values (NaN inputs to the real ONNX session) on some calls -> those frames are
  still answered, their targets by constant velocity, counted in the frame's
  ``shed["inference failed: cv fallback"]``. For the scene-level model the NaN goes into
  ``agent_hist`` (the per-agent histories the session encodes; NaN in the window features
  alone is absorbed by the int8 quantizers and the session answers finite values), and each
  such call must come back from the real session as non-finite (``nan_refused_by_session``).
- ``runtime_crash_restart``: a router process, a publisher process (10 Hz, 16 vehicles of
  ``SyntheticTraffic``), ``hit-edge supervise -- run --source zenoh --sink zenoh`` (the
  supervisor and its runtime child, ``edge.supervise``) and a subscriber here; the *child*
  is SIGKILLed mid-stream. Measured: the kill -> the first answer of the restarted child, the
  kill -> its first model answer (objects not ``cv_fallback``; a restarted runtime has empty
  track buffers and needs 3 s of history), the frames nobody answered while no child ran,
  (source, seq) answered twice (must be 0), the supervisor's restart count. Here
  ``frames_lost`` counts the frames unanswered *outside* the outage (what the killed child had
  received dies with it, so only the subscriber's view is measurable): it must be 0.
- ``clock_jumps``: the input clock steps back 10 s, later ahead 10 s, each step sustained
  (every following frame keeps the new clock). Back: the first frame is answered by CV and
  not ingested (a suspect), the next confirms the step -> ``stats["clock reset"]``, every
  track restarts. Ahead (within ``SanitizeConfig.forward_jump_s``): accepted, the buffers see
  a pause longer than ``GridConfig.max_gap_s`` -> every track restarts (``restarts["gap"]``).
  Every frame is answered throughout; measured: frames until the model answers again.
- ``subscriber_stall``: a subscriber *process* whose callback blocks for 5 s while the
  runtime publishes through the router. The runtime's loop must not stall: deadline misses,
  processing times and publish times in the stall window against the rest, answers
  dropped by the loop's publish queue, and what a second, healthy subscriber received. With
  these live settings a frame that was ingested but not answered because a newer one was
  already waiting is counted as stale, apart from ``frames_lost`` (received - answered - stale).
- ``file_sink_full``: ``--sink file:/dev/full`` (every write fails with ENOSPC). The file sink
  counts the failed write and raises ``SinkWriteError`` naming the file and the errno; the
  loop stops on it and ``hit-edge run`` exits 1 with that message (no silent loss; under
  ``hit-edge supervise`` a restart follows). A second run writes to a real file as control.
"""
from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from hit.errors import HitEdgeError, ModelLoadError
from hit.paths import RUNTIME_ONNX, file_sha256
from hit.protocol import PAPER

DEFAULT_OUT = Path("docs") / "reliability" / "faults.json"   # relative to the working directory
_PY = sys.executable


def _model_fields(path: Path = RUNTIME_ONNX) -> dict:
    """``model_file`` (name) and ``model_sha256`` of the model a scenario ran."""
    return {"model_file": Path(path).name, "model_sha256": file_sha256(path)}


def _runtime_config(**parts):
    """``EdgeConfig`` with the runtime default model (``RUNTIME_ONNX``) and ``parts``."""
    from edge.config import EdgeConfig, ModelConfig

    return EdgeConfig(model=ModelConfig(kind="onnx", onnx_path=str(RUNTIME_ONNX)), **parts)


def _wait(cond, timeout_s: float, step: float = 0.02) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(step)
    return bool(cond())


# =========================================================================================
# Zenoh: a router process killed and restarted
# =========================================================================================
def serve_router(port: int) -> None:
    """Child process body: a Zenoh router on ``tcp/127.0.0.1:port``; prints "ready", then
    runs until stdin closes (so it never outlives its parent) or it is killed."""
    from transports.zenoh_io import EmbeddedRouter

    with EmbeddedRouter(port):
        print("ready", flush=True)
        sys.stdin.read()


def serve_publisher(endpoint: str, frames: int, rate_hz: float, objects: int, wait_s: float = 15.0) -> None:
    """Child process body: a Zenoh client publishing ``frames`` synthetic track frames
    (``reliability.soak.SyntheticTraffic``, seq 0..frames-1) at ``rate_hz`` once a subscriber
    matches (waiting up to ``wait_s`` s); prints a JSON line of what it sent and what its sink
    counted lost."""
    from reliability.soak import SyntheticTraffic
    from transports.zenoh_io import ZenohConfig, ZenohSink

    traffic = SyntheticTraffic(objects, seed=1, source="fault")
    with ZenohSink(ZenohConfig(mode="client", connect=(endpoint,))) as sink:
        first = traffic.frame()
        if not sink.wait_for_subscribers(sink.key_for(first), wait_s):
            print(json.dumps({"error": f"no subscriber within {wait_s} s"}), flush=True)
            return
        t0 = time.monotonic()
        sink.send(first)
        for i in range(1, frames):
            time.sleep(max(0.0, t0 + i / rate_hz - time.monotonic()))
            sink.send(traffic.frame())
        time.sleep(0.2)
        print(json.dumps({"sent": frames, "dropped": dict(sink.dropped), "counts": dict(sink.counts)}), flush=True)


class _Child:
    """A python child process running ``code`` (stdin kept open; closing it ends routers)."""

    def __init__(self, code: str, *args: str):
        self.proc = subprocess.Popen([_PY, "-c", code, *args], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True)

    def readline(self, timeout_s: float) -> str:
        out: list[str] = []
        t = threading.Thread(target=lambda: out.append(self.proc.stdout.readline()), daemon=True)
        t.start()
        t.join(timeout_s)
        if not out:
            raise HitEdgeError(f"child {self.proc.args[2][:60]!r} said nothing within {timeout_s} s")
        return out[0].strip()

    def end(self, timeout_s: float = 5.0) -> None:
        if self.proc.poll() is None:
            with contextlib.suppress(OSError):
                self.proc.stdin.close()
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout_s)

    def kill(self) -> None:
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(5.0)


def _publisher(endpoint: str, frames: int, rate_hz: float, objects: int, wait_s: float = 15.0) -> _Child:
    """A ``serve_publisher`` child process."""
    return _Child("import sys; from reliability.faults import serve_publisher; "
                  "serve_publisher(sys.argv[1], int(sys.argv[2]), float(sys.argv[3]), int(sys.argv[4]), "
                  "float(sys.argv[5]))", endpoint, str(frames), str(rate_hz), str(objects), str(wait_s))


def _router(port: int) -> _Child:
    child = _Child("import sys; from reliability.faults import serve_router; serve_router(int(sys.argv[1]))",
                   str(port))
    line = child.readline(20.0)
    if line != "ready":
        child.end()
        raise HitEdgeError(f"zenoh router on port {port} did not start: {line!r} {child.proc.stderr.read()[-500:]}")
    return child


def zenoh_router_restart(down_s: float = 1.0, frames: int = 120, rate_hz: float = 10.0, objects: int = 8,
                         kill_after: int = 25, timeout_s: float = 60.0) -> dict:
    """The router-restart scenario (module docstring). ``kill_after``: frames received
    before the router is killed. Bounded by ``timeout_s`` per wait."""
    from edge.config import LoopConfig
    from edge.loop import StreamingLoop
    from edge.runtime import EdgeRuntime
    from transports import wire
    from transports.frames import PredictionFrame
    from transports.zenoh_io import ZenohConfig, ZenohSink, ZenohSource, open_session, pick_free_port

    port = pick_free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    cfg = ZenohConfig(mode="client", connect=(endpoint,), node="fault-edge", gap_report_s=0.5)
    router = _router(port)
    pub = None
    answered_seq: list[int] = []
    try:
        session = open_session(cfg)
        checker = open_session(cfg)

        def on_prediction(sample) -> None:
            frame = wire.decode(sample.payload.to_bytes())
            if isinstance(frame, PredictionFrame):
                answered_seq.append(frame.seq)

        sub = checker.declare_subscriber("hit/predictions/**", on_prediction)
        runtime = EdgeRuntime(_runtime_config(loop=LoopConfig(node="fault-edge", answer="every", warmup=True)))
        with ZenohSource(cfg, session=session) as source, ZenohSink(cfg, session=session) as sink:
            loop = StreamingLoop(source, sink, runtime).start()
            pub = _publisher(endpoint, frames, rate_hz, objects)
            if not _wait(lambda: source.counts["frames"] >= kill_after, timeout_s):
                raise HitEdgeError(f"only {source.counts['frames']} frames arrived before the fault")
            before = source.counts["frames"]
            t_kill = time.monotonic()
            router.kill()
            time.sleep(down_s)
            router = _router(port)
            t_up = time.monotonic()
            pub_line = pub.readline(timeout_s + frames / rate_hz)
            pub.end()
            _wait(lambda: runtime.stats["frames"] >= source.counts["frames"], 5.0)
            time.sleep(0.3)
            stats = loop.stop()
            received = int(source.counts["frames"])
            gaps = [dict(source=g.source, last_seq=g.last_seq, seq=g.seq, missed=g.missed,
                         frame_time_gap_s=round(g.frame_time_gap_s, 3), arrival_gap_s=round(g.arrival_gap_s, 3),
                         seq_restarted=g.seq_restarted) for g in source.gaps]
            outages = [round(o.duration_s, 3) for o in source.link.outages]
            link_counts = {k: int(source.counts[k]) for k in ("link lost", "link restored")}
            gap_ms = int(source.counts["input gap ms"])
            sink_dropped = dict(sink.dropped)
        sub.undeclare()
        checker.close()
        session.close()
    finally:
        if pub is not None:
            pub.end()
        router.end()
    published = json.loads(pub_line)
    missed = sum(g["missed"] for g in gaps)
    kill_seq = before - 1
    after_gap = [s for s in answered_seq if s > kill_seq + missed]
    answered = int(stats["frames answered"])
    return {
        "fault": "zenoh router killed (SIGKILL) and restarted mid-stream",
        "router_down_s": round(t_up - t_kill, 3),
        "frames_published": int(published.get("sent", 0)),
        "publisher_lost_while_unlinked": int(sum(published.get("dropped", {}).values())),
        "frames_received": received,
        "frames_answered": answered,
        "frames_lost": received - answered,
        "frames_missed_in_gaps": missed,
        "accounted": received + missed == int(published.get("sent", -1)),
        "gaps": gaps,
        "input_gap_ms_stat": gap_ms,
        "link_outages_s": outages,
        "link_counts": link_counts,
        "runtime_sink_dropped": sink_dropped,
        "predictions_seen_by_subscriber": len(answered_seq),
        "predictions_after_gap": len(after_gap),
        "survived": bool(received - answered == 0 and after_gap and gaps
                         and received + missed == int(published.get("sent", -1))),
        **_model_fields(),
    }


# =========================================================================================
# CAN: the slcan pty closed and reopened
# =========================================================================================
class _Socat:
    """A socat pty pair with symlinks ``a`` and ``b``; ``stop()`` closes it (SIGTERM: socat
    removes the links, as a device node disappears)."""

    def __init__(self, a: Path, b: Path):
        if shutil.which("socat") is None:
            raise HitEdgeError("socat is not installed (apt-get install socat); the CAN fault needs a pty pair")
        self.a, self.b = a, b
        self.proc = subprocess.Popen(["socat", f"pty,raw,echo=0,link={a}", f"pty,raw,echo=0,link={b}"],
                                     stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        if not _wait(lambda: a.exists() and b.exists() or self.proc.poll() is not None, 10.0) or \
                self.proc.poll() is not None:
            self.stop()
            raise HitEdgeError("socat did not create the pty pair")

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(5.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5.0)


class _SlcanRadar(threading.Thread):
    """Writes ARS408 cycles (0x60A + one 0x60B per object, ``objects`` objects moving away
    at 1 m/s) on slcan ``channel`` at ``rate_hz``; reopens the port when writing fails."""

    def __init__(self, channel: Path, objects: int = 4, rate_hz: float = 20.0):
        super().__init__(name="slcan-radar", daemon=True)
        from transports.can_ars408 import load_dbc

        self.channel, self.objects, self.rate_hz = channel, objects, rate_hz
        db = load_dbc()
        self.status, self.general = db.get_message_by_frame_id(0x60A), db.get_message_by_frame_id(0x60B)
        self.stop_event = threading.Event()
        self.cycles_sent = 0
        self.send_failures = 0

    def _cycle(self, k: int) -> list:
        import can

        msgs = [can.Message(arbitration_id=0x60A, is_extended_id=False, data=self.status.encode(
            {"Obj_NofObjects": self.objects, "Obj_MeasCounter": k % 65536, "Obj_InterfaceVersion": 0}))]
        for oid in range(self.objects):
            msgs.append(can.Message(arbitration_id=0x60B, is_extended_id=False, data=self.general.encode(
                {"Obj_ID": oid, "Obj_DistLong": 10.0 + 5 * oid + 0.05 * (k % 1000), "Obj_DistLat": -1.0 + oid,
                 "Obj_VrelLong": 1.0, "Obj_VrelLat": 0.0, "Obj_DynProp": 0, "Obj_RCS": 0.0})))
        return msgs

    def run(self) -> None:
        import can

        from transports.can_ars408 import _shutdown_quietly

        bus, k, t0 = None, 0, time.monotonic()
        while not self.stop_event.is_set():
            if bus is None:
                try:
                    bus = can.Bus(interface="slcan", channel=str(self.channel), sleep_after_open=0)
                except Exception:  # the pty is not there (yet)
                    self.stop_event.wait(0.05)
                    continue
            try:
                for m in self._cycle(k):
                    bus.send(m)
                self.cycles_sent += 1
            except (can.CanError, OSError):
                self.send_failures += 1
                _shutdown_quietly(bus)
                bus = None
            k += 1
            self.stop_event.wait(max(0.0, t0 + k / self.rate_hz - time.monotonic()))
        _shutdown_quietly(bus)


def can_pty_loss(down_s: float = 1.0, objects: int = 4, rate_hz: float = 20.0, before: int = 20,
                 after: int = 20, timeout_s: float = 30.0) -> dict:
    """The CAN-loss scenario (module docstring): ``before`` frames, socat stopped for
    ``down_s``, restarted; waits for ``after`` more frames."""
    from edge.config import LoopConfig
    from edge.loop import StreamingLoop
    from edge.runtime import EdgeRuntime
    from transports.can_ars408 import Ars408Config, CanConfig, CanSource
    from transports.inproc import InprocChannel, InprocSink

    tmp = Path(tempfile.mkdtemp(prefix="hit-can-fault-"))
    a, b = tmp / "radar", tmp / "edge"
    socat = _Socat(a, b)
    radar = _SlcanRadar(a, objects, rate_hz)
    cfg = CanConfig(interface="slcan", channel=str(b), bus_kwargs=(("sleep_after_open", 0),),
                    radar=Ars408Config(require_quality=False, require_extended=False, cycle_timeout_s=0.2),
                    reconnect_initial_s=0.1, reconnect_max_s=0.5)
    out = InprocChannel(100_000)
    try:
        runtime = EdgeRuntime(_runtime_config(loop=LoopConfig(node="fault-can", answer="every", warmup=True)))
        with CanSource(cfg) as source, InprocSink(out) as sink:
            loop = StreamingLoop(source, sink, runtime, send_diagnostics=False).start()
            radar.start()
            if not _wait(lambda: source.counts["frames"] >= before, timeout_s):
                raise HitEdgeError(f"only {source.counts['frames']} CAN frames before the fault")
            t_stop = time.monotonic()
            socat.stop()
            time.sleep(down_s)
            n_down = int(source.counts["frames"])
            socat = _Socat(a, b)
            t_up = time.monotonic()
            resumed = _wait(lambda: source.counts["frames"] >= n_down + after, timeout_s)
            radar.stop_event.set()
            radar.join(5.0)
            time.sleep(0.5)
            stats = loop.stop()
            outages = [dict(duration_s=round(o.duration_s, 3), failed_attempts=o.failed_attempts, error=o.error)
                       for o in source.outages]
            counts = {k: int(source.counts[k]) for k in ("frames", "bus lost", "bus reconnected",
                                                         "reconnect attempts failed")}
            dropped = dict(source.dropped)
            counter = {k: int(v) for k, v in source.decoder.stats.items() if "counter" in k}
    finally:
        radar.stop_event.set()
        socat.stop()
        shutil.rmtree(tmp, ignore_errors=True)
    received = counts["frames"]
    answered = int(stats["frames answered"])
    return {
        "fault": "CAN source disappears (slcan pty closed) and comes back",
        "pty_down_s": round(t_up - t_stop, 3),
        "frames_received": received,
        "frames_answered": answered,
        "frames_lost": received - answered,
        "frames_after_reconnect": received - n_down,
        "bus_lost": counts["bus lost"],
        "bus_reconnected": counts["bus reconnected"],
        "reconnect_attempts_failed": counts["reconnect attempts failed"],
        "outages": outages,
        "source_dropped": dropped,
        "measurement_counter": counter,
        "radar_cycles_sent": radar.cycles_sent,
        "radar_send_failures": radar.send_failures,
        "survived": bool(resumed and received == answered and counts["bus reconnected"] >= 1),
        **_model_fields(),
    }


# =========================================================================================
# model file missing / corrupted
# =========================================================================================
def _startup_error(onnx_path: Path) -> tuple[str | None, str | None]:
    """(error class name, message) of ``EdgeRuntime`` start-up on ``onnx_path``, or (None, None)."""
    from edge.config import EdgeConfig, ModelConfig
    from edge.runtime import EdgeRuntime

    try:
        EdgeRuntime(EdgeConfig(model=ModelConfig(kind="onnx", onnx_path=str(onnx_path))))
    except ModelLoadError as exc:
        return type(exc).__name__, str(exc)
    return None, None


def _cli_error(onnx_path: Path) -> tuple[int, str]:
    """(exit code, stderr) of ``hit-edge run --model onnx_path`` on a short replay."""
    from hit import paths
    from hit.cli import main

    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        code = main(["run", "--source", f"replay:{paths.us101_extract()}", "--sink", "stdout",
                     "--model", str(onnx_path), "--max-frames", "3"])
    return code, err.getvalue()


def model_file_faults(workdir: Path | None = None) -> dict:
    """Each broken copy of the runtime default model -> (error class, message, CLI exit code);
    see the module docstring. The copies sit beside a copy of the shipped model card, so
    ``verify_model_file`` finds the runtime default's card entry for them (``card_sha256``:
    the row of the file's name in the ``MODEL_CARD.md`` of its directory)."""
    from edge.predictor import MODEL_CARD, card_sha256

    tmp = Path(workdir) if workdir is not None else Path(tempfile.mkdtemp(prefix="hit-model-fault-"))
    tmp.mkdir(parents=True, exist_ok=True)
    good = RUNTIME_ONNX.read_bytes()
    card = RUNTIME_ONNX.parent / MODEL_CARD
    expected, _ = card_sha256(RUNTIME_ONNX)
    if expected is None:
        raise HitEdgeError(f"{card} lists no sha256 for {RUNTIME_ONNX.name}: the card check cannot be faulted")
    cases = {}

    def case(name: str, make) -> None:
        d = tmp / name
        d.mkdir(exist_ok=True)
        shutil.copy(card, d / MODEL_CARD)
        path = d / RUNTIME_ONNX.name
        make(path)
        cls, msg = _startup_error(path)
        code, err = _cli_error(path)
        cases[name] = {"error": cls, "message": msg, "names_file": bool(msg and str(path) in msg),
                       "cli_exit": code, "cli_names_file": str(path) in err,
                       "actual_sha256": file_sha256(path) if path.exists() else None}

    def flip(p: Path) -> None:
        b = bytearray(good)
        b[len(b) // 2] ^= 0xFF
        p.write_bytes(bytes(b))

    case("missing", lambda p: None)
    case("corrupted (1 byte flipped)", flip)
    case("truncated (half)", lambda p: p.write_bytes(good[: len(good) // 2]))
    case("empty", lambda p: p.write_bytes(b""))
    # a file no card lists: not hash-checked, but ONNX Runtime must refuse it, naming it
    other = tmp / "not-in-card"
    other.mkdir(exist_ok=True)
    junk = other / "random.onnx"
    junk.write_bytes(np.random.default_rng(0).bytes(4096))
    cls, msg = _startup_error(junk)
    code, err = _cli_error(junk)
    cases["random bytes, no card entry"] = {"error": cls, "message": msg, "names_file": bool(msg and str(junk) in msg),
                                            "cli_exit": code, "cli_names_file": str(junk) in err,
                                            "actual_sha256": file_sha256(junk)}
    ok = all(c["error"] == "ModelLoadError" and c["names_file"] and c["cli_exit"] == 1 and c["cli_names_file"]
             for c in cases.values())
    if workdir is None:
        shutil.rmtree(tmp, ignore_errors=True)
    return {"fault": "model file missing or corrupted (sha256 from the model card)", "cases": cases,
            "expected_sha256": expected, "card_matches_shipped_file": expected == file_sha256(RUNTIME_ONNX),
            "frames_lost": 0, "survived": bool(ok and expected == file_sha256(RUNTIME_ONNX)), **_model_fields()}


# =========================================================================================
# inference exceptions
# =========================================================================================
class FlakyPredictor:
    """Wraps a predictor; call numbers in ``raise_on`` raise ``RuntimeError`` and those in
    ``nan_on`` get NaN inputs (the real model then returns non-finite values, which
    ``OnnxPredictor`` refuses with ``InferenceError``). ``calls``: model calls so far;
    ``nan_refused``: NaN calls the inner predictor refused as non-finite (the session ran and
    its outputs were checked), ``nan_answered``: NaN calls it answered anyway (finite)."""

    def __init__(self, inner, raise_on=(), nan_on=()):
        self.inner, self.raise_on, self.nan_on = inner, set(raise_on), set(nan_on)
        self.n_modes, self.n_nodes = inner.n_modes, inner.n_nodes
        self.is_scene = getattr(inner, "is_scene", False)
        self.calls = 0
        self.failed_batches: list[int] = []      # batch sizes of the failed calls
        self.nan_refused = 0
        self.nan_answered = 0

    def warmup(self, n_nodes: int, hist_steps: int = PAPER.history_steps) -> None:
        self.inner.warmup(n_nodes, hist_steps)

    def predict(self, inputs):
        k = self.calls
        self.calls += 1
        b = int(np.asarray(inputs["node_mask"]).shape[0])
        if k in self.raise_on:
            self.failed_batches.append(b)
            raise RuntimeError(f"injected inference failure (call {k})")
        if k in self.nan_on:
            from edge.predictor import InferenceError

            self.failed_batches.append(b)
            hist = "agent_hist" if "agent_hist" in inputs else "hist"     # scene-level or window inputs
            inputs = {**inputs, hist: np.full_like(np.asarray(inputs[hist], np.float32), np.nan),
                      "polar": np.full_like(np.asarray(inputs["polar"], np.float32), np.nan)}
            try:
                out = self.inner.predict(inputs)
            except InferenceError as exc:
                self.nan_refused += int("non-finite" in str(exc))
                raise
            self.nan_answered += 1
            return out
        return self.inner.predict(inputs)


def inference_exceptions(frames: int = 200, objects: int = 16, raise_on=(3, 10, 11, 40),
                         nan_on=(20, 55)) -> dict:
    """Frames through ``EdgeRuntime`` with a ``FlakyPredictor`` around the runtime default model."""
    from edge.config import BudgetConfig
    from edge.predictor import INFERENCE_FALLBACK, OnnxPredictor
    from edge.runtime import EdgeRuntime
    from reliability.soak import SyntheticTraffic

    inner = OnnxPredictor(RUNTIME_ONNX, 1, 1)
    flaky = FlakyPredictor(inner, raise_on=raise_on, nan_on=nan_on)
    runtime = EdgeRuntime(_runtime_config(budget=BudgetConfig(max_targets=objects)), predictor=flaky)
    traffic = SyntheticTraffic(objects, seed=2, source="flaky")
    answered = fallback_frames = fallback_targets = 0
    cv_flag_ok = True
    for _ in range(frames):
        frame = traffic.frame()
        pred, diag = runtime.process(frame)
        answered += int(pred.seq == frame.seq and len(pred) == len(frame))
        n = diag.shed.get(INFERENCE_FALLBACK, 0)
        if n:
            fallback_frames += 1
            fallback_targets += n
            cv_flag_ok &= int(pred.cv_fallback.sum()) >= n
    injected = len(flaky.failed_batches)
    nan_called = len([k for k in nan_on if k < flaky.calls])
    return {"fault": "inference exception (model call raises / returns non-finite)",
            "frames": frames, "objects": objects, "model_calls": flaky.calls,
            "scene_level_model": bool(inner.is_scene), "nan_calls": nan_called,
            "nan_refused_by_session": flaky.nan_refused, "nan_answered_by_session": flaky.nan_answered,
            "failures_injected": injected, "failures_counted": int(runtime.stats["inference failures"]),
            "targets_failed": int(sum(flaky.failed_batches)), "targets_answered_by_cv": fallback_targets,
            "frames_with_fallback": fallback_frames, "frames_answered": answered,
            "frames_lost": frames - answered,
            "survived": bool(answered == frames and injected == runtime.stats["inference failures"]
                             and fallback_targets == sum(flaky.failed_batches) and cv_flag_ok and injected > 0
                             and flaky.nan_refused == nan_called),
            **_model_fields(inner.path)}


# =========================================================================================
# the runtime process killed under its supervisor
# =========================================================================================
class _PredictionLog:
    """A Zenoh subscriber on ``hit/predictions/**`` recording each answer: (arrival s on the
    monotonic clock, source, seq, objects, objects answered by the model)."""

    def __init__(self, session, key: str = "hit/predictions/**"):
        from transports import wire
        from transports.frames import PredictionFrame

        self.rows: list[tuple[float, str, int, int, int]] = []

        def on_sample(sample) -> None:
            frame = wire.decode(sample.payload.to_bytes())
            if isinstance(frame, PredictionFrame):
                self.rows.append((time.monotonic(), frame.source, int(frame.seq), len(frame),
                                  int(len(frame) - int(np.count_nonzero(frame.cv_fallback)))))

        self.sub = session.declare_subscriber(key, on_sample)

    def model_answers(self) -> int:
        return sum(1 for r in list(self.rows) if r[4] > 0)

    def close(self) -> None:
        self.sub.undeclare()


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return {}


def runtime_crash_restart(frames: int = 400, rate_hz: float = 10.0, objects: int = 16, kill_after_model: int = 20,
                          backoff_s: float = 0.5, timeout_s: float = 120.0) -> dict:
    """The crash-and-restart scenario (module docstring). The supervised command is
    ``hit-edge run --source zenoh --sink zenoh --model RUNTIME_ONNX --idle-timeout 3`` with
    ``loop.answer = "every"`` (so every frame a child received is answered, and a frame with
    no answer is one no child received); the child is SIGKILLed once the subscriber has seen
    ``kill_after_model`` answers with model predictions. ``backoff_s``: the supervisor's
    first backoff. Waits are bounded by ``timeout_s``."""
    from collections import Counter

    from transports.zenoh_io import ZenohConfig, open_session, pick_free_port

    port = pick_free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    tmp = Path(tempfile.mkdtemp(prefix="hit-crash-fault-"))
    status_path, log_path, cfg_path = tmp / "supervise.json", tmp / "supervise.log", tmp / "edge.json"
    cfg_path.write_text(json.dumps({"loop": {"answer": "every", "node": "fault-supervised"}}))
    router = _router(port)
    sup = pub = session = plog = None
    t_kill = None
    killed_pid = None
    try:
        session = open_session(ZenohConfig(mode="client", connect=(endpoint,)))
        plog = _PredictionLog(session)
        with open(log_path, "w") as log_fh:
            sup = subprocess.Popen([_PY, "-m", "hit.cli", "supervise", "--backoff-s", str(backoff_s),
                                    "--status", str(status_path), "--", "run", "--source", "zenoh", "--sink", "zenoh",
                                    "--connect", endpoint, "--model", str(RUNTIME_ONNX), "--config", str(cfg_path),
                                    "--idle-timeout", "3"], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                   stderr=log_fh)
        pub = _publisher(endpoint, frames, rate_hz, objects, wait_s=timeout_s)
        if not _wait(lambda: plog.model_answers() >= kill_after_model or sup.poll() is not None, timeout_s):
            raise HitEdgeError(f"the supervised runtime gave {plog.model_answers()} model answers within "
                               f"{timeout_s} s; log: {log_path.read_text()[-800:]}")
        killed_pid = _read_json(status_path).get("child_pid")
        if sup.poll() is not None or not killed_pid:
            raise HitEdgeError(f"supervisor ended early or wrote no child pid: {log_path.read_text()[-800:]}")
        n_before = len(plog.rows)
        t_kill = time.monotonic()
        os.kill(int(killed_pid), signal.SIGKILL)
        restarted = _wait(lambda: _read_json(status_path).get("starts", 0) >= 2, timeout_s)
        pub_line = pub.readline(timeout_s + frames / rate_hz)
        pub.end()
        try:
            sup_code = sup.wait(timeout_s)       # the child ends by --idle-timeout: a clean end, no restart
        except subprocess.TimeoutExpired:
            sup.send_signal(signal.SIGTERM)
            sup_code = sup.wait(30.0)
        time.sleep(0.3)
        rows = sorted(plog.rows)
    finally:
        if plog is not None:
            plog.close()
        if session is not None:
            session.close()
        if pub is not None:
            pub.end()
        if sup is not None and sup.poll() is None:
            sup.send_signal(signal.SIGTERM)
            try:
                sup.wait(30.0)
            except subprocess.TimeoutExpired:
                sup.kill()
        router.end()
    status = _read_json(status_path)
    log_text = log_path.read_text()
    shutil.rmtree(tmp, ignore_errors=True)
    published = json.loads(pub_line)
    sent = int(published.get("sent", 0))
    keys = Counter((r[1], r[2]) for r in rows)
    twice = sum(c - 1 for c in keys.values() if c > 1)
    seqs = sorted({r[2] for r in rows})
    # the outage: the longest run of seqs with no answer between two answered ones
    gaps = [(b - a - 1, a, b) for a, b in zip(seqs, seqs[1:]) if b - a > 1]
    outage = max(gaps) if gaps else (0, None, None)
    missed_outage, last_before, first_after_seq = outage
    after = [r for r in rows if first_after_seq is not None and r[2] >= first_after_seq]
    first_after = after[0] if after else None
    first_model = next((r for r in after if r[4] > 0), None)
    tail = after[-20:]
    unanswered = sent - len(seqs)
    history = status.get("history", [])
    return {
        "fault": "runtime process killed (SIGKILL) under hit-edge supervise, restarted",
        "frames_published": sent, "objects": objects, "rate_hz": rate_hz,
        "supervisor_backoff_s": backoff_s,
        "killed_child_pid": killed_pid,
        "answers_before_kill": n_before,
        "restarts_counted": int(status.get("restarts", -1)),
        "child_starts": int(status.get("starts", -1)),
        "child_exits": [h.get("exit") for h in history],
        "supervisor_exit": sup_code,
        "supervisor_state": status.get("state"),
        "kill_to_first_answer_s": round(first_after[0] - t_kill, 3) if first_after else None,
        "kill_to_model_answer_s": round(first_model[0] - t_kill, 3) if first_model else None,
        "restart_to_model_answer_s": (round(first_model[0] - first_after[0], 3)
                                      if first_model and first_after else None),
        "frames_cv_only_after_restart": sum(1 for r in after if first_model is None or r[0] < first_model[0]),
        "model_share_last_20": (round(sum(r[4] for r in tail) / max(1, sum(r[3] for r in tail)), 3)
                                if tail else None),
        "last_seq_answered_before_outage": last_before, "first_seq_answered_after_outage": first_after_seq,
        "frames_unanswered_in_outage": int(missed_outage),
        "frames_unanswered": int(unanswered),
        "frames_answered": len(seqs),                        # distinct seqs answered (what a killed child received is gone with it)
        "frames_lost": int(unanswered - missed_outage),      # unanswered while a child was answering
        "answered_twice": int(twice),
        "supervisor_log_restart_lines": sum("crash (killed by SIGKILL): restart" in ln for ln in log_text.splitlines()),
        "supervisor_log": [ln for ln in log_text.splitlines() if ln.startswith("hit-edge supervise:")][:20],
        "runtime_summary": [ln for ln in log_text.splitlines() if ln.startswith("hit-edge run: answered")][:4],
        "survived": bool(restarted and twice == 0 and first_model is not None and unanswered == missed_outage
                         and int(status.get("restarts", -1)) == 1 and sup_code == 0
                         and history and history[0].get("exit") == "killed by SIGKILL"),
        **_model_fields(),
    }


# =========================================================================================
# the input clock steps back and ahead
# =========================================================================================
def _retimed(frame, offset_s: float):
    """``frame`` with its time (and every row's) moved by ``offset_s`` s."""
    import dataclasses

    from transports.frames import TrackFrame

    if not offset_s:
        return frame
    tr = dataclasses.replace(frame.tracks, t=frame.tracks.t + offset_s)
    return TrackFrame(frame.source, frame.t + offset_s, frame.seq, tr)


def clock_jumps(frames: int = 260, objects: int = 16, back_at: int = 80, ahead_at: int = 170,
                step_s: float = 10.0) -> dict:
    """The clock-step scenario (module docstring): 10 Hz frames of ``SyntheticTraffic``; from
    frame ``back_at`` on every frame's time is ``step_s`` s earlier, from ``ahead_at`` on it is
    ``step_s`` s later again (a step ahead of ``step_s`` from the clock before it)."""
    from edge.config import BudgetConfig
    from edge.runtime import EdgeRuntime
    from reliability.soak import SyntheticTraffic

    if not 0 < back_at < ahead_at < frames:
        raise HitEdgeError(f"clock_jumps: need 0 < back_at < ahead_at < frames, got {back_at}, {ahead_at}, {frames}")
    runtime = EdgeRuntime(_runtime_config(budget=BudgetConfig(max_targets=objects)))
    runtime.warmup()
    traffic = SyntheticTraffic(objects, seed=4, source="clock")
    offset, rows = 0.0, []
    restarts_before_reset = None
    for i in range(frames):
        if i == back_at:
            offset -= step_s
            restarts_before_reset = dict(runtime.buffers.restarts)
        elif i == ahead_at:
            offset += step_s
        frame = _retimed(traffic.frame(), offset)
        pred, diag = runtime.process(frame)
        rows.append((i, frame.t, int(pred.seq == frame.seq and len(pred) == len(frame)),
                     int(len(pred) - int(np.count_nonzero(pred.cv_fallback)))))

    def recovery(start: int, end: int) -> dict:
        first = next((r for r in rows[start:end] if r[3] > 0), None)
        return {"at_frame": start, "frames_to_model_answer": None if first is None else first[0] - start,
                "stream_s_to_model_answer": None if first is None else round(first[1] - rows[start][1], 3),
                "frames_answered": sum(r[2] for r in rows[start:end]), "frames": end - start,
                "model_answered_before": rows[start - 1][3] > 0}

    back, ahead = recovery(back_at, ahead_at), recovery(ahead_at, frames)
    st = runtime.stats
    answered = sum(r[2] for r in rows)
    cv_suspects = {k: int(v) for k, v in st.items() if k.startswith("time jump")}
    gap_restarts = int(runtime.buffers.restarts.get("gap", 0))
    return {
        "fault": f"input clock steps back {step_s:g} s, later ahead {step_s:g} s (sustained)",
        "frames": frames, "objects": objects, "step_s": step_s,
        "back": back, "ahead": ahead,
        "clock_resets": int(st["clock reset"]),
        "frames_answered_by_cv_not_ingested": cv_suspects,
        "track_restarts_by_gap_after_step_ahead": gap_restarts,
        "track_restarts_before_step_back": restarts_before_reset,
        "frames_received": frames, "frames_answered": answered, "frames_lost": frames - answered,
        "survived": bool(answered == frames and st["clock reset"] == 1 and back["frames_to_model_answer"] is not None
                         and ahead["frames_to_model_answer"] is not None and gap_restarts >= objects
                         and back["model_answered_before"] and ahead["model_answered_before"]),
        **_model_fields(),
    }


# =========================================================================================
# a subscriber that stalls
# =========================================================================================
def serve_stalled_subscriber(endpoint: str, stall_after: int, stall_s: float) -> None:
    """Child process body: a Zenoh client subscribed to ``hit/predictions/**`` whose callback
    blocks for ``stall_s`` s on its ``stall_after``-th answer; prints "ready", then, when stdin
    closes, a JSON line: answers received, the stall's start and end (monotonic s, the clock
    the parent shares on Linux)."""
    from transports import wire
    from transports.zenoh_io import ZenohConfig, open_session

    got: list[int] = []
    stall: dict = {}

    def on_sample(sample) -> None:
        got.append(int(wire.decode(sample.payload.to_bytes()).seq))
        if len(got) == stall_after:
            stall["start"] = time.monotonic()
            time.sleep(stall_s)                  # the consumer stops draining
            stall["end"] = time.monotonic()

    session = open_session(ZenohConfig(mode="client", connect=(endpoint,)))
    sub = session.declare_subscriber("hit/predictions/**", on_sample)
    print("ready", flush=True)
    sys.stdin.read()
    sub.undeclare()
    session.close()
    print(json.dumps({"received": len(got), "distinct": len(set(got)), "stall": stall}), flush=True)


class _TimedSink:
    """Wraps an open sink: ``send`` passes the frame on and records how long it took (s)."""

    def __init__(self, inner):
        self.inner = inner
        self.send_s: list[tuple[float, float]] = []      # (start, duration), monotonic s

    def send(self, frame) -> None:
        t0 = time.monotonic()
        self.inner.send(frame)
        self.send_s.append((t0, time.monotonic() - t0))

    def __getattr__(self, name):
        return getattr(self.inner, name)


def subscriber_stall(frames: int = 150, rate_hz: float = 10.0, objects: int = 16, stall_after: int = 30,
                     stall_s: float = 5.0, timeout_s: float = 60.0) -> dict:
    """The stalled-subscriber scenario (module docstring): the runtime (``StreamingLoop``, live
    settings: newest frame answered, oldest answer dropped when the publish queue is full)
    between a publisher process and two subscribers, one a process whose callback blocks for
    ``stall_s`` s after ``stall_after`` answers, one here."""
    from edge.config import LoopConfig
    from edge.loop import StreamingLoop
    from edge.runtime import EdgeRuntime
    from transports.zenoh_io import ZenohConfig, ZenohSink, ZenohSource, open_session, pick_free_port

    port = pick_free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    cfg = ZenohConfig(mode="client", connect=(endpoint,), node="fault-stall")
    router = _router(port)
    pub = stalled = None
    answers: list[tuple[float, float, bool]] = []        # (answer time, processing ms, in time), monotonic s
    try:
        stalled = _Child("import sys; from reliability.faults import serve_stalled_subscriber; "
                         "serve_stalled_subscriber(sys.argv[1], int(sys.argv[2]), float(sys.argv[3]))",
                         endpoint, str(stall_after), str(stall_s))
        if stalled.readline(20.0) != "ready":
            raise HitEdgeError(f"stalled subscriber did not start: {stalled.proc.stderr.read()[-500:]}")
        session = open_session(cfg)
        checker = open_session(cfg)
        plog = _PredictionLog(checker)
        runtime = EdgeRuntime(_runtime_config(loop=LoopConfig(node="fault-stall", warmup=True)))
        with ZenohSource(cfg, session=session) as source, ZenohSink(cfg, session=session) as zsink:
            sink = _TimedSink(zsink)
            loop = StreamingLoop(source, sink, runtime, on_answer=lambda p, d: answers.append(
                (time.monotonic(), float(d.processing_time_ms), bool(d.is_processing_in_time)))).start()
            pub = _publisher(endpoint, frames, rate_hz, objects, wait_s=timeout_s)
            pub_line = pub.readline(timeout_s + frames / rate_hz)
            pub.end()
            _wait(lambda: runtime.stats["frames"] >= source.counts["frames"], 5.0)
            time.sleep(0.5)
            stats = loop.stop()
            received = int(source.counts["frames"])
            sink_dropped = dict(zsink.dropped)
            sends = list(sink.send_s)
        stalled.proc.stdin.close()
        stalled_line = stalled.readline(stall_s + 20.0)
        plog.close()
        checker.close()
        session.close()
    finally:
        for child in (pub, stalled):
            if child is not None:
                child.end()
        router.end()
    published = json.loads(pub_line)
    sub = json.loads(stalled_line)
    st = sub.get("stall", {})
    t0, t1 = st.get("start"), st.get("end")
    if t0 is None or t1 is None:
        raise HitEdgeError(f"the stalled subscriber never stalled: {sub}")

    def inside(t: float) -> bool:
        return t0 <= t <= t1 + 0.5

    in_stall = [a for a in answers if inside(a[0])]
    outside = [a for a in answers if not inside(a[0])]
    send_in = [d for s, d in sends if inside(s)]
    send_out = [d for s, d in sends if not inside(s)]

    def ms(v: list[float], q: float) -> float | None:
        return round(float(np.percentile(v, q)), 2) if v else None

    answered = int(stats["frames answered"])
    stale = int(stats["stale frames dropped"])
    misses_in = sum(1 for a in in_stall if not a[2])
    return {
        "fault": f"a subscriber stalls {stall_s:g} s (its callback blocks)",
        "stall_s": round(t1 - t0, 3),
        "frames_published": int(published.get("sent", 0)),
        "frames_received": received, "frames_answered": answered, "stale_frames_dropped": stale,
        "frames_lost": received - answered - stale,
        "answers_in_stall_window": len(in_stall),
        "deadline_misses_in_stall": misses_in, "deadline_misses_total": int(stats["deadline misses"]),
        "processing_ms_in_stall": {"p50": ms([a[1] for a in in_stall], 50), "max": ms([a[1] for a in in_stall], 100)},
        "processing_ms_outside": {"p50": ms([a[1] for a in outside], 50), "max": ms([a[1] for a in outside], 100)},
        "publish_send_ms_in_stall_max": ms([d * 1e3 for d in send_in], 100),
        "publish_send_ms_outside_max": ms([d * 1e3 for d in send_out], 100),
        "answers_dropped_publish_queue": int(stats["answers dropped: sink slow"]),
        "answers_published": int(stats["answers published"]),
        "sink_dropped": sink_dropped,
        "healthy_subscriber_received": len({r[2] for r in plog.rows}),
        "stalled_subscriber_received": int(sub.get("received", 0)),
        "survived": bool(answers and in_stall and misses_in == 0 and received == answered + stale
                         and stats["answers dropped: sink slow"] == 0
                         and len({r[2] for r in plog.rows}) == answered),
        **_model_fields(),
    }


# =========================================================================================
# the file sink's disk is full
# =========================================================================================
def file_sink_full(frames: int = 40, path: str = "/dev/full", workdir: Path | None = None) -> dict:
    """The disk-full scenario (module docstring): a US-101 replay through the runtime into
    ``FileSink(path)`` (``/dev/full``: every write fails with ENOSPC), in-process (what the
    loop and the sink count) and as ``hit-edge run --sink file:PATH`` (exit code, stderr);
    then the same run into a real file as control (every answer written and read back)."""
    import errno as errno_

    from edge.config import LoopConfig
    from edge.loop import StreamingLoop
    from edge.runtime import EdgeRuntime
    from hit import paths
    from hit.cli import main
    from transports.file_io import FileSink, SinkWriteError, read_frames
    from transports.replay import open_replay

    if not Path(path).exists():
        raise HitEdgeError(f"{path} does not exist (a Linux /dev/full is needed for the disk-full fault)")
    tmp = Path(workdir) if workdir is not None else Path(tempfile.mkdtemp(prefix="hit-disk-fault-"))
    tmp.mkdir(parents=True, exist_ok=True)

    def loop_into(sink_path: str) -> tuple[dict, FileSink, BaseException | None]:
        runtime = EdgeRuntime(_runtime_config(loop=LoopConfig(answer="every", publish_full="wait")))
        sink = FileSink(sink_path)
        err = None
        with open_replay(paths.us101_extract(), max_frames=frames) as source, sink:
            loop = StreamingLoop(source, sink, runtime)
            try:
                loop.run()
            except HitEdgeError as exc:
                err = exc
        return dict(loop.stats), sink, err

    stats, sink, err = loop_into(path)
    cause = err.__cause__ if err is not None else None
    out = io.StringIO()
    with contextlib.redirect_stderr(out), contextlib.redirect_stdout(io.StringIO()):
        code = main(["run", "--source", f"replay:{paths.us101_extract()}", "--sink", f"file:{path}",
                     "--max-frames", str(frames)])
    cli_err = out.getvalue()
    good_path = tmp / "answers.bin"
    good_stats, good_sink, good_err = loop_into(str(good_path))
    read_back = sum(1 for _ in read_frames(good_path))
    if workdir is None:
        shutil.rmtree(tmp, ignore_errors=True)
    received, answered = int(stats.get("frames received", 0)), int(stats.get("frames answered", 0))
    names = isinstance(cause, SinkWriteError) and cause.path == path and cause.errno == errno_.ENOSPC
    cli_ok = code == 1 and path in cli_err and "ENOSPC" in cli_err
    control_ok = good_err is None and read_back == good_sink.written == 2 * int(good_stats["answers published"])
    return {
        "fault": f"file sink write fails (disk full: {path}, ENOSPC)",
        "policy": "stop: the write error is counted and raised naming the file and errno; hit-edge run exits 1",
        "frames_received": received, "frames_answered": answered, "frames_lost": received - answered,
        "answers_published": int(stats.get("answers published", 0)),
        "answers_not_written": answered - int(stats.get("answers published", 0)),
        "messages_written": sink.written,
        "sink_dropped": dict(sink.dropped),
        "error": str(err) if err is not None else None,
        "error_names_file_and_errno": bool(names),
        "cli_exit": code, "cli_stderr": cli_err.strip().splitlines()[-1] if cli_err.strip() else "",
        "control_messages_written": good_sink.written, "control_messages_read_back": read_back,
        "survived": bool(err is not None and names and cli_ok and control_ok and sink.written == 0
                         and sum(sink.dropped.values()) >= 1),
        **_model_fields(),
    }


# =========================================================================================
# the command
# =========================================================================================
SCENARIOS = {"zenoh": zenoh_router_restart, "can": can_pty_loss, "model": model_file_faults,
             "inference": inference_exceptions, "crash": runtime_crash_restart, "clock": clock_jumps,
             "stall": subscriber_stall, "disk": file_sink_full}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--only", nargs="*", choices=sorted(SCENARIOS), default=None, help="run only these scenarios")
    p.add_argument("--out", default=str(DEFAULT_OUT), help="result JSON (default docs/reliability/faults.json)")


def run(args) -> int:
    names = args.only or list(SCENARIOS)
    out = Path(args.out)
    results = json.loads(out.read_text()) if out.is_file() else {}
    results.pop("kind", None)
    for name in names:
        t = time.perf_counter()
        res = SCENARIOS[name]()
        res["wall_s"] = round(time.perf_counter() - t, 2)
        res["finished_utc"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
        results[name] = res
        print(f"{name}: survived={res['survived']} frames_lost={res['frames_lost']} ({res['wall_s']} s)")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"kind": "faults", **results}, indent=1, default=str) + "\n")
    print(f"written {out}")
    return 0 if all(results[n]["survived"] for n in names) else 1
