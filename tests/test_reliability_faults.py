"""Faults, each injected for real, on the runtime default model (``hit.paths.RUNTIME_ONNX``): a
Zenoh router process killed and restarted, the slcan pty closed and reopened, broken model
files, failing model calls, the runtime process killed under its supervisor, the input clock
stepping back and ahead, a stalled subscriber, a full disk under the file sink. The scenarios
live in reliability.faults (``hit-edge faults`` writes their figures for the docs table); these
tests assert on what they measured (counts, never wall times)."""
import errno
import os
import shutil
import signal
import subprocess
import sys
import time

import can
import numpy as np
import pytest

from edge.config import EdgeConfig, ModelConfig
from edge.predictor import INFERENCE_FALLBACK, OnnxPredictor, verify_model_file
from edge.runtime import EdgeRuntime
from edge.supervise import STOP_SIGNALS, SuperviseConfig, Supervisor, child_command, describe_exit, is_crash
from hit.errors import ConfigError, ModelLoadError, TransportUnavailable
from hit.paths import REPO_ROOT, RUNTIME_ONNX, file_sha256
from reliability import faults
from transports.can_ars408 import CanConfig, CanSource
from transports.file_io import FileSink, SinkWriteError

MODEL = {"model_file": RUNTIME_ONNX.name, "model_sha256": file_sha256(RUNTIME_ONNX)}


def _on_runtime_default(r: dict) -> None:
    assert {k: r[k] for k in MODEL} == MODEL


# -- (i) Zenoh router killed and restarted --------------------------------------------------
def test_router_restart_runtime_reconnects_resumes_and_reports_the_gap():
    down_s = 1.0
    r = faults.zenoh_router_restart(down_s=down_s, frames=100, rate_hz=10.0, kill_after=20)
    # nothing the runtime received went unanswered, and it kept answering after the restart
    assert r["frames_lost"] == 0 and r["frames_answered"] == r["frames_received"]
    assert r["predictions_after_gap"] >= 10
    # the gap is reported: one gap whose missed frames account for everything not received
    assert len(r["gaps"]) == 1, r["gaps"]
    gap = r["gaps"][0]
    assert gap["missed"] > 0 and not gap["seq_restarted"]
    assert r["frames_received"] + r["frames_missed_in_gaps"] == r["frames_published"] == 100
    # its duration covers the downtime (at least the sleep between the kill and the restart) and is
    # bounded by the downtime as the parent saw it + Zenoh's backoff (2 s at most) + slack
    assert down_s <= gap["frame_time_gap_s"] <= r["router_down_s"] + 4.0
    assert gap["frame_time_gap_s"] == pytest.approx((gap["seq"] - gap["last_seq"]) * 0.1, abs=1e-6)
    assert r["input_gap_ms_stat"] == round(gap["frame_time_gap_s"] * 1000)   # the source's stat entry
    # the link monitor saw the outage and the reconnection
    assert r["link_counts"] == {"link lost": 1, "link restored": 1}
    assert len(r["link_outages_s"]) == 1 and r["link_outages_s"][0] >= down_s
    _on_runtime_default(r)
    assert r["survived"]


# -- (ii) CAN source disappears --------------------------------------------------------------
@pytest.mark.skipif(shutil.which("socat") is None, reason="socat is not installed (apt-get install socat)")
def test_slcan_pty_closed_source_reconnects_with_backoff_and_resumes():
    r = faults.can_pty_loss(down_s=1.0, before=15, after=15)
    assert r["bus_lost"] == 1 and r["bus_reconnected"] == 1
    assert r["frames_after_reconnect"] >= 15
    assert r["frames_lost"] == 0 and r["frames_answered"] == r["frames_received"]
    (out,) = r["outages"]
    assert out["duration_s"] >= 1.0 and out["failed_attempts"] >= 1
    assert out["failed_attempts"] == r["reconnect_attempts_failed"]
    # backoff 0.1 s doubling to 0.5 s: tries over a ~1-2 s outage are few, not a busy loop
    assert out["failed_attempts"] <= 4 + out["duration_s"] / 0.5
    # the radar cycles lost meanwhile show up as one measurement-counter gap (decoder stats)
    mc = r["measurement_counter"]
    assert mc["measurement counter gap"] >= 1 and mc["cycles missed (measurement counter)"] > 0
    assert r["frames_received"] + mc["cycles missed (measurement counter)"] <= \
        r["radar_cycles_sent"] + r["radar_send_failures"]
    _on_runtime_default(r)
    assert r["survived"]


class _FailingBus:
    """A python-can bus whose recv fails ``n`` times, then behaves like ``inner``."""

    def __init__(self, inner, n):
        self.inner, self.n = inner, n

    def recv(self, timeout=None):
        if self.n:
            self.n -= 1
            raise can.CanOperationError("injected: device went away")
        return self.inner.recv(timeout)

    def shutdown(self):
        self.inner.shutdown()


def test_can_reconnect_gives_up_after_the_configured_attempts(monkeypatch):
    src = CanSource(interface="virtual", channel="hit-fault-giveup", reconnect_initial_s=0.01,
                    reconnect_max_s=0.02, reconnect_attempts=3)
    with src:
        src._bus = _FailingBus(src._bus, 1)
        monkeypatch.setattr(src, "_make_bus", lambda: (_ for _ in ()).throw(OSError("no such device")))
        with pytest.raises(TransportUnavailable, match="3 reopen tries failed"):
            for _ in range(100):
                assert src.recv(timeout=0.05) is None
    assert src.counts["bus lost"] == 1 and src.counts["reconnect attempts failed"] == 3
    assert src.counts["bus reconnected"] == 0


def test_can_source_reopens_a_virtual_bus_after_a_receive_error():
    with CanSource(interface="virtual", channel="hit-fault-reopen", reconnect_initial_s=0.01) as src:
        src._bus = _FailingBus(src._bus, 1)
        assert src.recv(timeout=0.2) is None          # the failure is absorbed, not raised
        assert src.connected and src.counts["bus reconnected"] == 1
        with can.Bus(interface="virtual", channel="hit-fault-reopen") as tx:
            tx.send(can.Message(arbitration_id=0x123, data=b"\x00", is_extended_id=False))
            assert src.recv(timeout=0.3) is None      # unknown id: ignored, but read from the new bus
        assert src.decoder.ignored_ids["0x123"] == 1


def test_a_caller_given_bus_is_not_reopened():
    from hit.errors import HitEdgeError

    with can.Bus(interface="virtual", channel="hit-fault-given") as bus:
        src = CanSource(bus=_FailingBus(bus, 1)).open()
        with pytest.raises(HitEdgeError, match="receive failed"):
            src.recv(timeout=0.1)


def test_can_config_rejects_bad_backoff():
    with pytest.raises(ConfigError):
        CanConfig(reconnect_initial_s=1.0, reconnect_max_s=0.5)
    with pytest.raises(ConfigError):
        CanConfig(reconnect_attempts=0)


# -- (iii) model file missing or corrupted ---------------------------------------------------
def test_broken_model_files_fail_start_up_naming_the_file_and_hashes(tmp_path):
    r = faults.model_file_faults(tmp_path)
    assert set(r["cases"]) == {"missing", "corrupted (1 byte flipped)", "truncated (half)", "empty",
                               "random bytes, no card entry"}
    for name, c in r["cases"].items():
        assert c["error"] == "ModelLoadError" and c["names_file"], (name, c)
        assert c["cli_exit"] == 1 and c["cli_names_file"], (name, c)
    for name in ("corrupted (1 byte flipped)", "truncated (half)", "empty"):
        msg = r["cases"][name]["message"]
        assert r["expected_sha256"] in msg and r["cases"][name]["actual_sha256"] in msg
        assert r["cases"][name]["actual_sha256"] != r["expected_sha256"]
    assert "not found" in r["cases"]["missing"]["message"]
    # the expected hash is the runtime default's card entry, which is the shipped file's hash
    assert r["expected_sha256"] == file_sha256(RUNTIME_ONNX) and r["card_matches_shipped_file"]
    _on_runtime_default(r)
    assert r["survived"]


def test_shipped_model_passes_its_card_check_and_an_explicit_hash_is_enforced(tmp_path):
    digest, checked = verify_model_file(RUNTIME_ONNX)
    assert checked and digest == file_sha256(RUNTIME_ONNX)
    copy = tmp_path / "mine.onnx"                     # no card next to it: loads unchecked
    shutil.copy(RUNTIME_ONNX, copy)
    p = OnnxPredictor(copy)
    assert not p.sha256_checked and p.sha256 == digest
    with pytest.raises(ModelLoadError, match="expected 0{64}"):
        OnnxPredictor(copy, expected_sha256="0" * 64)
    with pytest.raises(ModelLoadError, match="not a regular file"):
        EdgeRuntime(EdgeConfig(model=ModelConfig(kind="onnx", onnx_path=str(tmp_path))))


# -- (iv) inference exceptions ---------------------------------------------------------------
def test_failed_model_calls_are_answered_by_cv_and_counted():
    raise_on, nan_on = (3, 10, 11), (20,)
    r = faults.inference_exceptions(frames=120, objects=12, raise_on=raise_on, nan_on=nan_on)
    assert r["frames_answered"] == r["frames"] == 120 and r["frames_lost"] == 0
    assert r["failures_injected"] == r["failures_counted"] == len(raise_on) + len(nan_on)
    assert r["targets_answered_by_cv"] == r["targets_failed"] > 0
    assert r["model_calls"] > max(nan_on)
    # the scene-level model: the NaN calls reached the real session, which answered non-finite
    assert r["scene_level_model"] and r["nan_calls"] == len(nan_on)
    assert r["nan_refused_by_session"] == len(nan_on) and r["nan_answered_by_session"] == 0
    _on_runtime_default(r)
    assert r["survived"]


def test_inference_fallback_marks_exactly_the_failed_targets():
    """One frame whose model call fails: its model-ready targets are flagged cv_fallback with
    one mode, counted in that frame's shed; the next tick's call succeeds again."""
    from reliability.soak import SyntheticTraffic

    flaky = faults.FlakyPredictor(OnnxPredictor(RUNTIME_ONNX), raise_on=(0,))
    rt = EdgeRuntime(predictor=flaky)
    traffic = SyntheticTraffic(6, seed=3)
    seen = []
    for _ in range(60):
        pred, diag = rt.process(traffic.frame())
        seen.append((flaky.calls, diag.shed.get(INFERENCE_FALLBACK, 0), pred))
    first = next(i for i, (calls, _, _) in enumerate(seen) if calls == 1)
    calls, n_failed, pred = seen[first]
    assert n_failed == flaky.failed_batches[0] > 0
    assert int(pred.cv_fallback.sum()) == len(pred) and np.all(pred.n_modes == 1)
    ok = next(p for c, n, p in seen if c >= 2)                      # a later call worked
    assert not ok.cv_fallback.all() and ok.n_modes.max() > 1
    assert rt.stats[INFERENCE_FALLBACK] == n_failed and rt.stats["inference failures"] == 1


# -- (v) the runtime process killed under its supervisor ----------------------------------------
def test_supervised_runtime_killed_restarts_answers_again_and_answers_nothing_twice():
    r = faults.runtime_crash_restart(frames=300, objects=16, kill_after_model=10, backoff_s=0.2)
    assert r["answers_before_kill"] >= 10
    # the supervisor counted one restart: the first child killed by SIGKILL, the second ended cleanly
    assert r["restarts_counted"] == 1 and r["child_starts"] == 2
    assert r["child_exits"] == ["killed by SIGKILL", "exit code 0"]
    assert r["supervisor_exit"] == 0 and r["supervisor_state"] == "ended"
    assert r["supervisor_log_restart_lines"] == 1
    # the restarted runtime answered, by CV first (empty buffers), then by the model again
    assert r["first_seq_answered_after_outage"] > r["last_seq_answered_before_outage"]
    assert r["kill_to_model_answer_s"] is not None and r["frames_cv_only_after_restart"] >= 1
    assert r["model_share_last_20"] > 0.5
    # nothing answered twice; every frame not answered falls in the one outage
    assert r["answered_twice"] == 0
    assert r["frames_unanswered"] == r["frames_unanswered_in_outage"] > 0 and r["frames_lost"] == 0
    assert r["frames_answered"] + r["frames_unanswered"] == r["frames_published"] == 300
    _on_runtime_default(r)
    assert r["survived"]


_CHILD = """
import os, signal, sys, time
counter, plan = sys.argv[1], sys.argv[2].split(",")
n = int(open(counter).read()) if os.path.exists(counter) else 0
open(counter, "w").write(str(n + 1))
step = plan[min(n, len(plan) - 1)]
if step == "sleep":
    time.sleep(60)
elif step.startswith("sig"):
    os.kill(os.getpid(), int(step[3:]))
    time.sleep(5)
sys.exit(int(step) if step.lstrip("-").isdigit() else 0)
"""


def _supervise(tmp_path, plan: str, **cfg) -> tuple[Supervisor, int, list[str]]:
    """A Supervisor of a python child that, on its k-th start, does ``plan.split(",")[k]``: an
    exit code, ``sigN`` (kills itself with signal N) or ``sleep``; returns (supervisor, its exit
    code, its log lines)."""
    lines: list[str] = []
    sup = Supervisor([sys.executable, "-c", _CHILD, str(tmp_path / "n"), plan],
                     SuperviseConfig(**{"backoff_s": 0.01, "backoff_max_s": 0.04, **cfg}),
                     status_path=tmp_path / "status.json", log=lines.append)
    return sup, sup.run(), lines


def test_supervisor_restarts_crashes_with_bounded_backoff_and_counts_them(tmp_path):
    sup, code, lines = _supervise(tmp_path, f"1,sig{int(signal.SIGKILL)},sig{int(signal.SIGUSR1)},3,0")
    assert code == 0 and sup.starts == 5 and sup.restarts == 4
    assert [h["exit"] for h in sup.history] == ["exit code 1", "killed by SIGKILL", "killed by SIGUSR1",
                                                 "exit code 3", "exit code 0"]
    assert [h.get("restart_in_s") for h in sup.history] == [0.01, 0.02, 0.04, 0.04, None]   # doubling, capped
    status = faults._read_json(tmp_path / "status.json")
    assert status["state"] == "ended" and status["restarts"] == 4 and status["child_pid"] is None
    assert sum("crash (" in ln for ln in lines) == 4 and "not restarted (clean end)" in lines[-1]


def test_supervisor_gives_up_after_max_restarts_in_a_row(tmp_path):
    sup, code, lines = _supervise(tmp_path, "1", max_restarts=2)
    assert code == 1 and sup.starts == 3 and sup.restarts == 2 and sup.state == "gave up"
    assert "gave up: 2 restarts in a row" in lines[-1]


@pytest.mark.parametrize("plan, code", [(f"sig{int(signal.SIGTERM)}", 0), (f"sig{int(signal.SIGINT)}", 0),
                                        ("2", 2), ("0", 0)])
def test_clean_ends_stop_signals_and_usage_errors_are_not_restarted(tmp_path, plan, code):
    sup, got, _ = _supervise(tmp_path, plan)
    assert got == code and sup.starts == 1 and sup.restarts == 0


def test_a_long_healthy_run_resets_the_backoff(tmp_path):
    """reset_after_s tiny: every child counts as healthy, so the restarts in a row never pile up."""
    sup, code, _ = _supervise(tmp_path, "1,1,1,0", max_restarts=1, reset_after_s=1e-9)
    assert code == 0 and sup.restarts == 3
    assert [h.get("restart_in_s") for h in sup.history[:3]] == [0.01, 0.01, 0.01]


def test_sigterm_to_the_supervisor_is_forwarded_and_ends_it(tmp_path):
    """The supervisor process gets SIGTERM while its child sleeps: the child dies of the
    forwarded SIGTERM, nothing is restarted, the supervisor exits 0."""
    status = tmp_path / "status.json"
    code = ("import sys; from edge.supervise import Supervisor, SuperviseConfig; "
            f"sys.exit(Supervisor(sys.argv[1:], SuperviseConfig(backoff_s=0.01), status_path={str(status)!r}).run())")
    proc = subprocess.Popen([sys.executable, "-c", code, sys.executable, "-c", _CHILD, str(tmp_path / "n"), "sleep"],
                            stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not faults._read_json(status).get("child_pid"):
            time.sleep(0.05)
        child = faults._read_json(status)["child_pid"]
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(60) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
    final = faults._read_json(status)
    assert final["state"] == "stopped" and final["restarts"] == 0
    assert final["history"][0]["pid"] == child and final["history"][0]["exit"] == "killed by SIGTERM"
    assert "SIGTERM received: stopping, forwarded to child pid" in proc.stderr.read()


def test_crash_classification_and_config_rules():
    assert [is_crash(c) for c in (0, 2, -int(signal.SIGTERM), -int(signal.SIGINT))] == [False] * 4
    assert all(is_crash(c) for c in (1, 3, 137, -int(signal.SIGKILL), -int(signal.SIGSEGV), -int(signal.SIGABRT)))
    assert describe_exit(-9) == "killed by SIGKILL" and describe_exit(1) == "exit code 1"
    assert set(STOP_SIGNALS) == {signal.SIGTERM, signal.SIGINT}
    cfg = SuperviseConfig(backoff_s=1.0, backoff_factor=2.0, backoff_max_s=5.0)
    assert [cfg.backoff(k) for k in (1, 2, 3, 4, 10)] == [1.0, 2.0, 4.0, 5.0, 5.0]
    with pytest.raises(ConfigError, match="backoff_max_s"):
        SuperviseConfig(backoff_s=2.0, backoff_max_s=1.0)
    with pytest.raises(ConfigError, match="max_restarts"):
        SuperviseConfig(max_restarts=-1)
    with pytest.raises(ConfigError, match="-- run"):
        child_command(["--", "soak"])
    with pytest.raises(SystemExit):                   # a usage error of `run` stops before any child
        child_command(["--", "run", "--source", "zenoh"])
    argv = child_command(["--", "run", "--source", "zenoh", "--sink", "stdout"])
    assert argv[:3] == [sys.executable, "-m", "hit.cli"] and argv[3:] == ["run", "--source", "zenoh", "--sink", "stdout"]


def test_the_shipped_systemd_unit_supervises_the_runtime_and_is_hardened():
    unit = (REPO_ROOT / "deploy" / "systemd" / "hit-edge.service").read_text()
    keys: dict[str, str] = {}
    for line in unit.splitlines():
        if "=" in line and not line.lstrip().startswith(("#", ";")):
            k, v = line.split("=", 1)
            keys[k.strip()] = v.strip()
    assert "hit-edge supervise" in keys["ExecStart"] and " -- run " in keys["ExecStart"]
    assert keys["Restart"] == "on-failure" and float(keys["RestartSec"].rstrip("s")) > 0
    assert keys["KillMode"] == "mixed" and keys["KillSignal"] == "SIGTERM"
    for k, v in {"NoNewPrivileges": "yes", "ProtectSystem": "strict", "ProtectHome": "yes", "PrivateTmp": "yes",
                 "RestrictAddressFamilies": "AF_UNIX AF_INET AF_INET6", "IPAddressDeny": "any",
                 "IPAddressAllow": "localhost"}.items():
        assert keys.get(k) == v, (k, keys.get(k))
    assert "User" in keys or "DynamicUser" in keys


# -- (vi) the input clock steps back and ahead ------------------------------------------------
def test_clock_steps_back_and_ahead_restart_tracks_and_the_model_answers_again():
    r = faults.clock_jumps(frames=240, objects=16, back_at=70, ahead_at=150, step_s=10.0)
    assert r["frames_answered"] == r["frames"] == 240 and r["frames_lost"] == 0
    # back 10 s: one suspect frame answered by CV, then the step confirmed: one clock reset
    assert r["clock_resets"] == 1
    assert r["frames_answered_by_cv_not_ingested"] == {"time jump backward (answered by CV, not ingested)": 1}
    # ahead 10 s (< forward_jump_s): accepted; every track restarts on the gap
    assert r["track_restarts_by_gap_after_step_ahead"] == 16
    for step in (r["back"], r["ahead"]):
        assert step["model_answered_before"]
        # the model answers again once T = 16 ticks at 5 Hz (3 s of 10 Hz frames) are in: not before
        assert 30 <= step["frames_to_model_answer"] <= 35, step
        assert step["frames_answered"] == step["frames"]
    _on_runtime_default(r)
    assert r["survived"]


# -- (vii) a stalled subscriber -----------------------------------------------------------------
def test_a_stalled_subscriber_does_not_stall_the_runtime_loop():
    r = faults.subscriber_stall(frames=120, objects=16, stall_after=20, stall_s=5.0)
    assert r["stall_s"] >= 5.0
    assert r["answers_in_stall_window"] >= 20          # the loop kept answering while the consumer slept
    assert r["deadline_misses_in_stall"] == 0
    assert r["frames_lost"] == 0 and r["frames_received"] == r["frames_answered"] + r["stale_frames_dropped"]
    assert r["answers_dropped_publish_queue"] == 0
    assert r["healthy_subscriber_received"] == r["frames_answered"] == r["answers_published"]
    assert r["stalled_subscriber_received"] <= r["frames_answered"]
    _on_runtime_default(r)
    assert r["survived"]


# -- (viii) the file sink's disk is full ----------------------------------------------------------
needs_dev_full = pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs Linux /dev/full")


@needs_dev_full
def test_disk_full_under_the_file_sink_stops_the_run_naming_the_file_and_errno(tmp_path):
    r = faults.file_sink_full(frames=20, workdir=tmp_path)
    assert r["error_names_file_and_errno"] and "/dev/full" in r["error"] and "ENOSPC" in r["error"]
    assert r["cli_exit"] == 1 and "/dev/full" in r["cli_stderr"] and "ENOSPC" in r["cli_stderr"]
    assert r["messages_written"] == 0 and r["answers_published"] == 0
    assert r["sink_dropped"]["write failed: ENOSPC"] >= 1       # counted, not silent
    assert r["frames_lost"] == 0 and r["frames_answered"] >= 1
    assert r["control_messages_read_back"] == r["control_messages_written"] > 0
    _on_runtime_default(r)
    assert r["survived"]


@needs_dev_full
def test_file_sink_write_error_is_raised_counted_and_sticky():
    from reliability.soak import SyntheticTraffic

    traffic = SyntheticTraffic(3, seed=5)
    sink = FileSink("/dev/full").open()
    for k in (1, 2):
        with pytest.raises(SinkWriteError) as err:
            sink.send(traffic.frame())
        assert err.value.errno == errno.ENOSPC and err.value.path == "/dev/full" and err.value.written == 0
        assert sink.dropped["write failed: ENOSPC"] == k
    sink.close()                                      # the failure was raised already: close stays quiet
    assert sink.written == 0 and sink.counts["TrackFrame"] == 0


def test_file_sink_writes_each_message_whole(tmp_path):
    from reliability.soak import SyntheticTraffic
    from transports.file_io import read_frames

    traffic = SyntheticTraffic(3, seed=6)
    frames = [traffic.frame() for _ in range(4)]
    path = tmp_path / "out.bin"
    with FileSink(path) as sink:
        for k, f in enumerate(frames, 1):
            sink.send(f)
            assert sum(1 for _ in read_frames(path)) == k      # on disk at once, not in a buffer
    assert [g.seq for g in read_frames(path)] == [f.seq for f in frames] and sink.written == 4


# -- the committed results ------------------------------------------------------------------------
def test_committed_fault_results_ran_the_runtime_default_and_the_table_names_it():
    """docs/reliability/faults.json (``hit-edge faults``) holds every scenario, each run on the
    runtime default model as it is shipped now; the docs table names the file and its short hash."""
    import json

    from reliability import table

    doc = json.loads((REPO_ROOT / "docs" / "reliability" / "faults.json").read_text())
    results = {k: v for k, v in doc.items() if k != "kind"}
    assert set(results) == set(faults.SCENARIOS)
    for name, r in results.items():
        assert {k: r.get(k) for k in MODEL} == MODEL, name
    lines = table._faults_section(results)
    rows = [ln for ln in lines if ln.startswith("| ") and not ln.startswith("| fault |")]
    assert len(rows) == len(results)
    assert all(f"`{RUNTIME_ONNX.name}` ({MODEL['model_sha256'][:12]})" in ln for ln in rows)
