"""Soak: the CI-sized run (2,000 frames x 64 objects, the runtime default model,
1 thread) through EdgeRuntime + StreamingLoop over the in-process transport, plus the pieces it
relies on (the synthetic traffic, the RSS probe). The hour-long run is `hit-edge soak`."""
import gc
import json
import resource

import numpy as np
import pytest

from hit.paths import RUNTIME_ONNX, file_sha256
from reliability.soak import FRAME_DT, MB, SoakConfig, SyntheticTraffic, _with_steal, rss_bytes, run_soak


def test_rss_probe_follows_an_allocation():
    """The probe sees a known allocation arrive and leave. The block (512 MiB, every page
    written, its own mmap) dwarfs what the rest of the process (threads left by earlier tests,
    allocator caches, a loaded host) can allocate or free meanwhile -- a 64 MiB block with
    +-12 % failed under load -- so the tolerance can be generous (-15 % / +25 %) and still
    refuse a probe that reads the wrong number (kB taken as bytes, VmHWM, VmSize, nothing)."""
    gc.collect()   # garbage of earlier tests freed now, not during the measurement (seen once: growth 0)
    size = 512 * MB
    before = rss_bytes()
    peak_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss       # Linux: KiB
    assert 0 < before <= peak_kb * 1024 * 1.01 + 4 * MB
    block = np.ones(int(size) // 8)                                     # touched: resident
    with_block = rss_bytes()
    assert 0.85 * size < with_block - before < 1.25 * size, (with_block - before) / MB
    del block                                                           # munmap: resident no more
    assert 0.85 * size < with_block - rss_bytes() < 1.25 * size, (with_block - rss_bytes()) / MB


def test_synthetic_traffic_is_consistent():
    n = 64
    tr = SyntheticTraffic(n, seed=4)
    frames = [tr.frame() for _ in range(600)]                           # 60 s
    for k, f in enumerate(frames):
        assert len(f) == n and len(np.unique(f.tracks.track_id)) == n
        assert f.seq == k and f.t == pytest.approx(1000.0 + k * FRAME_DT)
        rel = f.tracks.y - SyntheticTraffic.EGO_V * (f.t - 1000.0)
        assert rel.min() >= SyntheticTraffic.BACK - 1.0 and rel.max() <= SyntheticTraffic.FRONT + 1.0
        assert np.all((f.tracks.x > 0) & (f.tracks.x < SyntheticTraffic.LANES * SyntheticTraffic.LANE_W))
    # positions follow the reported velocities (central difference, objects present in 3 frames)
    for a, b, c in zip(frames, frames[1:], frames[2:]):
        ids = np.intersect1d(np.intersect1d(a.tracks.track_id, b.tracks.track_id), c.tracks.track_id)
        ia, ib, ic = (np.searchsorted(f.tracks.track_id, ids, sorter=np.argsort(f.tracks.track_id)) for f in (a, b, c))
        oa, ob, oc = (np.argsort(f.tracks.track_id) for f in (a, b, c))
        xa, xb, xc = a.tracks.x[oa[ia]], b.tracks.x[ob[ib]], c.tracks.x[oc[ic]]
        ya, yc = a.tracks.y[oa[ia]], c.tracks.y[oc[ic]]
        np.testing.assert_allclose((xc - xa) / (2 * FRAME_DT), b.tracks.vx[ob[ib]], atol=0.05)
        np.testing.assert_allclose((yc - ya) / (2 * FRAME_DT), b.tracks.vy[ob[ib]], atol=0.2)
    assert tr.next_id > n                                               # vehicles leave and new ids arrive
    assert any(np.any(f.tracks.vx != 0) for f in frames)                # lane changes happen


def test_short_soak_with_cv_accounts_for_every_object():
    res = run_soak(SoakConfig(frames=300, objects=64, predictor="cv", warmup_frames=50, rss_every=10), progress=False)
    assert res["frames_answered"] == res["frames_sent"] == 300 and res["frames_lost"] == 0
    assert res["frames_answered_twice"] == 0 and res["answers_dropped"] == 0
    assert res["objects_received"] == res["objects_predicted"] == 300 * 64
    assert res["model_predictions"] == 0 and res["cv_predictions"] == 300 * 64
    assert len(res["rss_mb"]["samples"]) == 31
    json.dumps(res)                                                     # the result is JSON-able


@pytest.mark.slow
def test_ci_soak_2000_frames_64_objects_with_the_model(record_property):
    res = run_soak(SoakConfig(frames=2000, objects=64, predictor="onnx", threads=1, warmup_frames=500,
                              rss_every=50), progress=False)
    assert res["frames_answered"] == res["frames_sent"] == 2000
    assert res["frames_lost"] == 0 and res["answers_dropped"] == 0 and res["frames_answered_twice"] == 0
    assert res["objects_received"] == res["objects_predicted"] == 2000 * 64
    assert res["model_predictions"] > 0.8 * 2000 * 64                  # the model, not the fallback, answered
    assert res["model_file"] == RUNTIME_ONNX.name and res["model_sha256"] == file_sha256(RUNTIME_ONNX)
    r = res["rss_mb"]
    record_property("rss_growth_mb", r["growth"])
    record_property("frames_per_s", res["frames_per_s"])
    print(f"\nCI soak: RSS {r['at_warmup']} MB at frame 500 -> {r['final']} MB (growth {r['growth']} MB, "
          f"max {r['max_growth']} MB); {res['frames_per_s']} frames/s")
    assert r["max_growth"] < 10.0                                       # the documented bar (docs/reliability.md)


def test_real_pace_sends_one_frame_per_tenth_of_a_second():
    """--pace real: 25 frames take at least 2.4 s of wall time (frame i leaves at 0.1 s * i), and
    every answer's end-to-end latency is measured; the accelerated run of the same frames does not wait."""
    real = run_soak(SoakConfig(frames=25, objects=8, predictor="cv", pace="real", warmup_frames=5, rss_every=5),
                    progress=False)
    fast = run_soak(SoakConfig(frames=25, objects=8, predictor="cv", pace="fast", warmup_frames=5, rss_every=5),
                    progress=False)
    assert real["frames_answered"] == fast["frames_answered"] == 25
    assert real["wall_s"] >= 2.4 > fast["wall_s"]
    assert real["e2e_latency_ms"]["p50"] is not None and real["e2e_latency_ms"]["max"] >= real["e2e_latency_ms"]["p50"]
    assert real["deadline_misses"] == 0 and real["deadline_misses_listed"] == []
    assert real["pace"].startswith("real") and fast["pace"].startswith("accelerated")


def test_each_deadline_miss_gets_the_steal_of_its_sample_interval():
    # samples after answers 1, 51, 101 with steal ticks 0, 2, 30 (USER_HZ 100: 20 ms, 280 ms)
    misses = [{"seq": 10, "answer": 9, "processing_ms": 130.0}, {"seq": 70, "answer": 69, "processing_ms": 400.0},
              {"seq": 200, "answer": 199, "processing_ms": 150.0}]
    out = _with_steal(misses, [1, 51, 101], [0, 2, 30])
    tick_ms = 1000.0 / __import__("os").sysconf("SC_CLK_TCK")
    assert [m["host_steal_ms"] for m in out] == [round(2 * tick_ms, 1), round(28 * tick_ms, 1), None]
    assert [m["seq"] for m in out] == [10, 70, 200]


# -- the docs table ----------------------------------------------------------------------------
def _results_dir(tmp_path, soak):
    import json as _json

    d = tmp_path / "results"
    d.mkdir()
    (d / "fuzz-wire-binary.json").write_text(_json.dumps(
        {"decoder": "wire-binary", "engine": "mutate", "seed": 0, "inputs": 100_000, "decoded": 1234,
         "rejected": 98_766, "escapes": 0, "oracle_failures": 0, "reasons": {"CRC mismatch": 50_000}, "wall_s": 9.5}))
    (d / "faults.json").write_text(_json.dumps({"kind": "faults", "inference": {
        "fault": "inference exception", "survived": False, "frames": 10, "frames_answered": 8, "frames_lost": 2,
        "failures_injected": 1, "model_calls": 5, "targets_answered_by_cv": 3}}))
    (d / "bad.json").write_text(_json.dumps({"kind": "inputs", "title": "Bad tracked objects", "categories": [
        {"category": "NaN fields", "inputs": 777, "detected": 777, "frames_lost": 0}]}))
    (d / "soak.json").write_text(_json.dumps(soak))
    return d


@pytest.fixture(scope="module")
def small_soak():
    return run_soak(SoakConfig(frames=120, objects=8, predictor="cv", warmup_frames=20, rss_every=10), progress=False)


def test_table_shows_every_result_and_counts_lost_frames(tmp_path, small_soak):
    import argparse

    from reliability import table

    d = _results_dir(tmp_path, small_soak)
    page_path = tmp_path / "reliability.md"
    args = argparse.Namespace(results=d, out=page_path, check=False, no_plot=False)
    assert table.run(args) == 0
    page = page_path.read_text()
    assert "| fuzz `wire-binary` (mutate) | 100,000 inputs | 0 escapes, 0 oracle failures" in page
    assert "| Bad tracked objects: NaN fields | 777 inputs | 777 detected" in page
    assert "survived: **NO** | 2 |" in page                           # a failed fault is flagged, its losses shown
    assert "Faults survived: **0 of 1**. Frames lost over all runs: **2**." in page
    assert f"| frames sent / answered / lost | 120 / {small_soak['frames_answered']} / 0 |" in page
    assert "![RSS during the soak](results/soak-rss.png)" in page and (d / "soak-rss.png").is_file()
    assert "| soak (accelerated): 120 frames x 8 objects, cv |" in page
    # --check: up to date now, stale once a result changes
    assert table.run(argparse.Namespace(results=d, out=page_path, check=True, no_plot=False)) == 0
    soak2 = dict(small_soak, frames_lost=1)
    (d / "soak.json").write_text(json.dumps(soak2))
    assert table.run(argparse.Namespace(results=d, out=page_path, check=True, no_plot=False)) == 1


def test_table_states_the_loops_real_diagnostics_default():
    """The page's "StreamingLoop's default keeps N" is the loop's actual keep_diagnostics default."""
    import inspect

    from edge.loop import StreamingLoop
    from reliability import table

    default = inspect.signature(StreamingLoop.__init__).parameters["keep_diagnostics"].default
    assert table.LOOP_KEEP_DIAGNOSTICS == default


def test_table_refuses_unknown_result_files(tmp_path):
    from hit.errors import DataFormatError
    from reliability.table import load_results

    (tmp_path / "x.json").write_text('{"kind": "mystery"}')
    with pytest.raises(DataFormatError, match="x.json"):
        load_results(tmp_path)


def test_table_lists_the_real_pace_soak_first_with_its_model_and_misses(tmp_path, small_soak):
    import argparse

    from reliability import table

    d = _results_dir(tmp_path, small_soak)
    (d / "soak.json").rename(d / "soak-accelerated.json")
    real = dict(small_soak, config=dict(small_soak["config"], pace="real"), model_file="m.onnx",
                model_sha256="ab" * 32, deadline_misses=3, deadline_ms=100.0,
                deadline_misses_listed=[{"seq": 5, "answer": 5, "processing_ms": 120.0, "host_steal_ms": 30.0},
                                        {"seq": 9, "answer": 9, "processing_ms": 180.0, "host_steal_ms": 10.0},
                                        {"seq": 11, "answer": 11, "processing_ms": 101.0, "host_steal_ms": None}])
    (d / "soak.json").write_text(json.dumps(real))
    page_path = tmp_path / "reliability.md"
    assert table.run(argparse.Namespace(results=d, out=page_path, check=False, no_plot=False)) == 0
    page = page_path.read_text()
    real_at, fast_at = page.index("## Soak, real 10 Hz pace (`soak.json`)"), page.index("## Soak, accelerated")
    assert real_at < fast_at
    assert "| soak (real 10 Hz pace): 120 frames x 8 objects, `m.onnx` (sha256 abababababab) |" in page
    assert "deadline misses: 3 (1 of the 3 listed within host steal)" in page     # only 120 - 100 <= 30 is covered
    assert "5: 120.0 ms, steal 30.0; 9: 180.0 ms, steal 10.0; 11: 101.0 ms, steal None." in page
    assert (d / "soak-rss.png").is_file() and (d / "soak-accelerated-rss.png").is_file()


def test_table_renders_the_failover_result_against_its_bars(tmp_path, small_soak):
    import argparse

    from reliability import table

    d = _results_dir(tmp_path, small_soak)
    kill = {"kill": 1, "claim_s": 0.04, "first_answer_s": 0.62, "unanswered": 7, "answered_twice": 1,
            "model_share_first_10": 0.9}
    (d / "failover.json").write_text(json.dumps({
        "kind": "failover", "model": {"file": "m.onnx", "sha256": "cd" * 32},
        "takeover": {"objects": 64, "rate_hz": 10.0, "kills": [kill], "first_answer_s": {"median": 0.62, "max": 0.62},
                     "unanswered_per_kill": {"median": 7, "max": 7}, "answered_twice_per_kill": {"median": 1, "max": 1},
                     "answered_twice_outside_takeovers": 0},
        "router_restart_in_takeover": {"unanswered": 30, "answered_twice": 0, "active_tokens_at_end": ["a", "b"],
                                       "one_active": False, "first_answer_after_router_up_s": 1.4},
        "throughput": [{"runtimes": 2, "shards_published": 4, "frames_sent_per_s": 40.0, "frames_answered_per_s": 39.0,
                        "model_share": 0.96, "runtime_cpu_per_s": [0.2, 0.3], "runtime_cpu_ms_per_frame_answered": 8.0,
                        "other_jobs_cpu_per_s": 0.1}]}))
    page_path = tmp_path / "reliability.md"
    assert table.run(argparse.Namespace(results=d, out=page_path, check=False, no_plot=True)) == 0
    page = page_path.read_text()
    assert "max 620 ms (bar 500 ms: **NO**)" in page and "max 7 (bar 5: **NO**)" in page   # a missed bar says so
    assert "one active runtime at the end: **NO**" in page
    assert "| 1 | 40 | 620 | 7 | 1 | 0.90 |" in page and "| 2 | 4 | 40.0 / 39.0 | 0.960 | 0.50 | 8.0 | 0.10 |" in page
