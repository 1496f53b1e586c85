"""Budget report: statistics and verdict on hand-made frames, presets, and `hit-edge budget`
end to end (an impossible budget fails naming the stage; a generous one passes)."""
import json

import numpy as np
import pytest

from edge.budget.report import (
    STAGES,
    STEAL_PARTS,
    blown_by,
    build_report,
    derive,
    host_summary,
    markdown,
    series_stats,
)
from edge.budget.spec import load_presets, spec_from
from hit.cli import main
from hit.errors import ConfigError


def _arrays(n=6):
    """n frames at 10 Hz: decode 0.2, buffering 0.5, featurize 1, infer 3, output 0.4, publish
    0.3 ms; frame 2 has infer 30 ms; frame 4 was never answered."""
    a = {k: np.full(n, np.nan) for k in ("t_due", "t_put", "t_pick", "decode_ms", "t_queued", "t_published",
                                          "processing_ms", "buffering_ms", "featurize_ms", "infer_ms", "output_ms",
                                          "cyclic_ms")}
    for k in ("received", "predicted", "model", "cv", "overload_cv", "target_shed", "capacity_shed", "invalid"):
        a[k] = np.zeros(n, np.int64)
    a["answered"] = np.ones(n, bool)
    a["in_time"] = np.ones(n, bool)
    a["t_due"] = 100.0 + 0.1 * np.arange(n)
    a["t_put"] = a["t_due"] + 0.0002
    a["t_pick"] = a["t_put"] + 0.0005
    a["decode_ms"][:] = 0.2
    a["buffering_ms"][:], a["featurize_ms"][:], a["infer_ms"][:], a["output_ms"][:] = 0.5, 1.0, 3.0, 0.4
    a["infer_ms"][2] = 30.0
    a["processing_ms"] = a["buffering_ms"] + a["featurize_ms"] + a["infer_ms"] + a["output_ms"]
    a["t_queued"] = a["t_pick"] + (a["decode_ms"] + a["processing_ms"] + 0.1) / 1e3     # 0.1 ms "other"
    a["t_published"] = a["t_queued"] + 0.3e-3
    a["received"][:], a["predicted"][:], a["model"][:], a["cv"][:] = 20, 20, 12, 8
    a["overload_cv"][2] = 5
    a["answered"][4] = False
    for k in ("t_pick", "decode_ms", "t_queued", "t_published", "processing_ms", "buffering_ms", "featurize_ms",
              "infer_ms", "output_ms"):
        a[k][4] = np.nan
    return a


def _child(t0):
    return {"ready": {"t_imports": t0 + 1.0, "t_built": t0 + 1.2, "t_warm": t0 + 2.0, "t_load": t0 + 2.1,
                      "cost_model": {}}, "loop_stats": {"stale frames dropped": 1}, "cost_model_end": {}}


def _spec(**kw):
    d = spec_from(None, objects=20, frames=6, deadline_ms=10.0, budget_ms=8.0).to_dict()
    d.update(kw)
    return d


def test_stages_sum_to_service_and_blame_the_crossing_stage():
    a = _arrays()
    d = derive(a)
    tot = sum(np.nan_to_num(d[s]) for s in STAGES)
    ok = np.isfinite(d["service"])
    np.testing.assert_allclose(tot[ok], d["service"][ok], atol=1e-6)
    np.testing.assert_allclose(d["other"][ok], 0.1, atol=1e-6)
    blame = blown_by(d, 8.0)
    assert blame == [None, None, "infer", None, None, None]
    # crossing point, not the biggest stage: with a 1.0 ms budget frame 0 is blown in featurize
    assert blown_by(d, 1.0)[0] == "featurize"


def test_report_fields_misses_and_verdict():
    a = _arrays()
    rep = build_report(_spec(), a, _child(50.0), {"t_spawn": 50.0, "rss": [(100.0, 200.0), (100.5, 203.0)],
                                                  "limits": {"model": "x.onnx"}, "notes": []})
    v = rep["verdict"]
    assert v["passed"] is False
    assert v["frames_released"] == 6 and v["frames_published"] == 5 and v["frames_answered"] == 5
    assert v["deadline_misses"] == 2            # frame 2 (e2e > 10 ms) and frame 4 (no answer)
    assert v["budget_misses"] == 1 and v["budget_blown_by"] == {"infer": 1}
    assert v["worst_frame"]["frame"] == 2 and v["worst_frame"]["blown_by"] == "infer"
    assert any("infer" in r for r in v["reasons"]) and any("no published answer" in r for r in v["reasons"])
    for s in STAGES:
        assert set(rep["stages_ms"][s]) == {"n", "p50", "p90", "p99", "p99.9", "max", "mean", "jitter"}
    e2e = derive(a)["e2e"]
    e2e = e2e[np.isfinite(e2e)]
    assert rep["end_to_end_ms"]["p99"] == pytest.approx(np.percentile(e2e, 99))
    assert rep["end_to_end_ms"]["max"] == pytest.approx(e2e.max())
    assert rep["end_to_end_ms"]["jitter"] == pytest.approx(e2e.std())
    c = rep["cold_start"]
    assert c["cold_start_ms"] == pytest.approx(1200.0) and c["jit_warmup_ms"] == pytest.approx(800.0)
    assert rep["memory"]["growth_mib"] == pytest.approx(3.0) and rep["memory"]["max_mib"] == 203.0
    o = rep["overload"]
    assert o["objects_to_cv_by_overload"] == 5 and o["frames_with_overload"] == 1
    assert o["model_predictions"] == 60 and o["cv_predictions"] == 40


def test_host_summary_counts_steal_and_misses_near_it():
    a = _arrays()
    d = derive(a)
    tick = {"user": 0, "nice": 0, "system": 0, "idle": 0, "iowait": 0, "irq": 0, "softirq": 0, "steal": 0}
    host = [(100.0 + 0.2 * i, dict(tick, user=20 * i, idle=20 * i, steal=3 if i >= 2 else 0)) for i in range(5)]
    h = host_summary(host, a, d["service"], 8.0, np.isfinite(a["t_published"]))
    assert h["steal_ms_total"] == 30.0 and h["steal_ms_max_interval"] == 30.0
    assert h["busy_share"] == pytest.approx((80 + 3) / (80 + 3 + 80))      # steal is not idle
    assert h["budget_misses"] == 1 and h["budget_misses_near_steal"] == 1     # frame 2 at t=100.2, steal at 100.4


def test_series_stats_of_nothing_and_nan():
    assert series_stats(np.array([np.nan]))["n"] == 0
    s = series_stats(np.array([1.0, np.nan, 3.0]))
    assert s["n"] == 2 and s["max"] == 3.0 and s["p50"] == 2.0


def test_presets_file():
    presets = load_presets()
    assert {"2core-full", "2core-50pct", "2core-50pct-quota", "1core-25pct"} <= set(presets)
    s = spec_from("2core-50pct", objects=64)
    # half speed by a FIFO load above the runtime, on a 1 ms duty cycle; no cgroup budget
    assert s.cpus == (0, 1) and s.cpu_quota is None and s.objects == 64 and s.profile == "2core-50pct"
    assert (s.background_load, s.background_period_us, s.background_fifo) == (0.5, 1000, 60)
    assert s.background_fifo > s.sched_fifo
    q = spec_from("2core-50pct-quota")
    assert q.cpu_quota == 0.5 and q.cgroup_period_us == 2000 and q.background_load == 0
    assert spec_from("2core-full").cpu_quota is None
    assert spec_from("1core-25pct", threads=1).cpus == (0,)
    with pytest.raises(ConfigError, match="unknown budget profile"):
        spec_from("8core-npu")


def test_grid_phases_go_from_preset_or_option_into_the_measured_runtime():
    """2core-50pct runs one grid phase (its CPU total is what limits it); an override wins; no
    preset: the runtime's default (2)."""
    from edge.budget.child import _edge_config
    from edge.config import EdgeConfig, LoopConfig, ModelConfig, load_config

    def phases(spec):
        return _edge_config(spec, EdgeConfig, LoopConfig, ModelConfig, load_config).grid.phases

    assert spec_from("2core-50pct").grid_phases == 1 and phases(spec_from("2core-50pct")) == 1
    assert phases(spec_from("2core-50pct", grid_phases=2)) == 2
    assert spec_from("2core-full").grid_phases is None and phases(spec_from("2core-full")) == 2
    with pytest.raises(ConfigError, match="grid_phases"):
        spec_from("2core-full", grid_phases=0)


def test_presets_reject_unknown_keys(tmp_path):
    p = tmp_path / "p.toml"
    p.write_text('["x"]\ncpus = [0]\nturbo = true\n')
    with pytest.raises(ConfigError, match="unknown keys"):
        load_presets(p)


def test_impossible_budget_fails_names_the_stage_and_sheds_to_cv(tmp_path, capsys):
    out = tmp_path / "r"
    rc = main(["budget", "--objects", "16", "--frames", "50", "--rate", "20", "--cpus", "0", "--budget-ms", "0.1",
               "--deadline-ms", "100", "--out", str(out)])
    assert rc == 1
    rep = json.loads((out / "report.json").read_text())
    v = rep["verdict"]
    assert v["passed"] is False and v["budget_misses"] > 0
    assert v["budget_blown_by"] and set(v["budget_blown_by"]) <= set(STAGES)
    assert rep["overload"]["objects_to_cv_by_overload"] > 0 and rep["overload"]["frames_with_overload"] > 0
    md = (out / "report.md").read_text()
    assert "FAILED" in md and "the stage that blew it" in md
    for png in ("latency_hist.png", "latency_timeline.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "FAILED" in capsys.readouterr().out


def test_a_limit_not_applied_fails_an_otherwise_clean_run():
    """A run that met its deadlines under limits it did not get says nothing about those limits."""
    a = _arrays()
    parent = {"t_spawn": 50.0, "rss": [(100.0, 200.0)], "limits": {}, "notes": []}
    clean = {k: (v[:2] if hasattr(v, "shape") and v.shape[:1] == a["t_due"].shape[:1] else v) for k, v in a.items()}
    ok = build_report(_spec(), clean, _child(50.0), parent)["verdict"]
    refused = build_report(_spec(), clean, _child(50.0), {**parent, "not_applied": ["CPU quota 0.5 per core: no cgroup v2"]})
    v = refused["verdict"]
    assert ok["passed"] is True and ok["limits_not_applied"] == []
    assert v["passed"] is False and v["limits_not_applied"] == ["CPU quota 0.5 per core: no cgroup v2"]
    assert v["reasons"][0].startswith("a requested limit was not applied: CPU quota")
    assert "FAILED" in markdown(refused).splitlines()[0]


def test_generous_budget_passes_with_exit_0(tmp_path):
    out = tmp_path / "r"
    rc = main(["budget", "--cv", "--objects", "8", "--frames", "20", "--rate", "20", "--budget-ms", "5000",
               "--deadline-ms", "5000", "--out", str(out)])
    rep = json.loads((out / "report.json").read_text())
    assert rc == 0 and rep["verdict"]["passed"] is True and rep["verdict"]["frames_published"] == 20
    assert rep["limits"]["onnxruntime_session"] is None and rep["limits"]["model"] == "cv"
    ps = rep["host"]["per_frame_steal"]                  # edge.budget.steal: measured per frame and thread
    assert ps["measured"] is True, ps["why_not"]
    g = rep["gc"]                                        # LoopConfig.gc_freeze in the measured process
    assert g["frozen_objects"] > 10_000 and set(g["collections"]) == {"0", "1", "2"}
    assert g["max_ms"] <= g["total_ms"] and len(g["longest"]) <= 10
    assert "Python cyclic GC in the run" in (out / "report.md").read_text()
    with np.load(out / "frames.npz") as z:
        for k in STEAL_PARTS:
            x = z[k]
            assert np.isfinite(x).sum() >= 15 and (x[np.isfinite(x)] >= 0).all(), k


def test_config_files_fail_with_the_file_and_the_reason(tmp_path):
    from edge.budget.spec import load_presets
    from edge.config import load_config
    from hit.errors import ConfigError

    with pytest.raises(ConfigError, match=r"nope\.json: edge config file not found"):
        load_config(tmp_path / "nope.json")
    bad_json = tmp_path / "bad.json"
    bad_json.write_text('{"budget": ')
    with pytest.raises(ConfigError, match=r"bad\.json: not valid JSON"):
        load_config(bad_json)
    bad_toml = tmp_path / "bad.toml"
    bad_toml.write_text("[2core\ncpus = ")
    with pytest.raises(ConfigError, match=r"bad\.toml: not valid TOML"):
        load_presets(bad_toml)
    with pytest.raises(ConfigError, match="budget presets file not found"):
        load_presets(tmp_path / "none.toml")
    good = tmp_path / "p.toml"
    good.write_text('[mine]\ncpus = [0]\n')
    assert load_presets(good) == {"mine": {"cpus": [0]}}
