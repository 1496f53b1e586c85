"""hit-edge profile (--quick) on a small real sample: a row per requested variant, fp32 metrics
equal to hit.eval's on the same validation windows (never the test split), skipped pruned
checkpoints noted, CSV/PNG/Markdown written; and the shipped-default rule on hand-made rows."""
import csv
import json
from pathlib import Path

import numpy as np
import pytest

from calibration.profile import ProfileConfig, choose_default, validation_data
from hit.errors import DataFormatError
from hit.metrics import HORIZONS_S

WEIGHTS = Path(__file__).resolve().parent.parent / "hit" / "weights"
RMSE = [f"rmse_{int(h)}s" for h in HORIZONS_S]
SETS = ("us101_val", "sim_val")  # calibration.profile_report.DATASETS


@pytest.fixture(scope="module")
def us101_sample(us101_path, tmp_path_factory):
    """330 train-split + 48 validation-split + 24 test-split windows of the real US-101 extract
    (time split): the profile must score the 48 (40 with --max-windows 40), never the 24."""
    from hit.data.loaders import load
    from hit.data.windows import make_windows, save_windows

    tracks, _ = load(us101_path)
    w = make_windows(tracks, progress=False)
    rng = np.random.default_rng(0)
    idx = np.sort(np.concatenate([rng.choice(np.flatnonzero(w.split == s), n, replace=False)
                                  for s, n in ((0, 330), (1, 48), (2, 24))]))
    return save_windows(tmp_path_factory.mktemp("prof") / "us.npz", w.take(idx))


@pytest.fixture(scope="module")
def quick_run(us101_sample, tmp_path_factory):
    from hit.cli import main

    d = tmp_path_factory.mktemp("profile")
    rc = main(["profile", "--quick", "--us101", str(us101_sample), "--sim", str(us101_sample),
               "--calib-windows", str(us101_sample), "--max-windows", "40", "--threads", "1",
               "--pruned", str(d / "hit-s-p25.pt"), "--work", str(d / "work"), "--out", str(d / "docs"),
               "--no-progress"])
    assert rc == 0
    return d / "docs", us101_sample


def _rows(out):
    with (out / "profile" / "profile.csv").open() as f:
        return list(csv.DictReader(f))


def test_quick_profile_has_a_row_per_variant_with_all_measurements(quick_run):
    out, _ = quick_run
    rows = _rows(out)
    assert [r["variant"] for r in rows] == ["fp32", "int8-minmax", "int8-dynamic"]
    for r in rows:
        for ds in SETS:
            vals = [float(r[f"{ds}_{k}"]) for k in (*RMSE, "ade", "fde", "maneuver_acc")]
            assert all(np.isfinite(vals)) and vals[0] < vals[4]  # RMSE grows with the horizon
        for b in (1, 24):
            assert 0 < float(r[f"lat_b{b}_t1_median_ms"]) <= float(r[f"lat_b{b}_t1_p99_ms"])
        assert int(r["parameters"]) > 80_000 and float(r["size_kib"]) > 100
    assert rows[1]["int8_matmul"].split("/")[0] == rows[1]["int8_matmul"].split("/")[1] != "0"  # all int8
    assert rows[0]["int8_matmul"].startswith("0/")


def test_quick_profile_fp32_equals_hit_eval_on_the_validation_windows(quick_run):
    """Both tables are split 1 of their files: 40 of the 48 validation windows (a test-split read
    would have only 24), with hit.eval's metrics on those windows."""
    from hit.eval import evaluate

    out, sample = quick_run
    fp32 = _rows(out)[0]
    meta = json.loads((out / "profile" / "profile.json").read_text())["meta"]
    assert meta["split"] == 1 and meta["windows"] == {"us101_val": 40, "sim_val": 40}
    ref = evaluate([sample], "val", {"hit": WEIGHTS / "hit-s.pt"}, baselines=False, max_windows=40, seed=0,
                   threads=1, progress=False)
    assert ref["windows"] == 40
    r = ref["results"]["hit"]
    for ds in SETS:  # --sim is the same sample here
        for k in (*RMSE, "ade", "fde", "min_ade", "maneuver_acc"):
            assert float(fp32[f"{ds}_{k}"]) == pytest.approx(r[k], abs=2e-4), (ds, k)


def test_profile_refuses_a_file_without_validation_windows(us101_sample, tmp_path):
    """A held-out test file (every window split 2) is no set to choose on: a clear error."""
    from hit.data.windows import load_windows, save_windows

    w = load_windows(us101_sample)
    only_test = save_windows(tmp_path / "test-only.npz", w.take(np.flatnonzero(w.split == 2)))
    with pytest.raises(DataFormatError, match="no validation windows"):
        validation_data(only_test, ProfileConfig(eval_threads=1), "centrality", progress=False)


def test_quick_profile_writes_report_plots_and_skip_note(quick_run):
    out, _ = quick_run
    md = (out / "quant-profile.md").read_text()
    for v in ("fp32", "int8-minmax", "int8-dynamic"):
        assert f"| {v} |" in md
    assert "## Accuracy: US-101 extract, validation period (split 1) (40 windows)" in md
    assert "## Accuracy: SUMO validation scenes (split 1) (40 windows)" in md
    assert "on the US-101 extract, validation period" in md and "test split" not in md.split("## Data")[0]
    assert "hit-s-p25.pt` not found" in md and "wall time" in md
    for png in ("rmse_horizon.png", "accuracy_latency.png"):
        data = (out / "profile" / png).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
    res = json.loads((out / "profile" / "profile.json").read_text())
    want, _ = choose_default([{**r, **{k: float(r[k]) for k in r if k.startswith("us101_val_rmse")}}
                              for r in _rows(out)])
    assert (res["default"] or {}).get("variant") == (want or {}).get("variant")


def _row(name, prune, precision, rmse, test_rmse=None):
    """A profile row; ``test_rmse`` adds US-101 *test* figures under the key test results would
    carry (``us101_test_*``), which the choice must never read."""
    out = {"variant": name, "prune": prune, "precision": precision,
           **{f"us101_val_{k}": v for k, v in zip(RMSE, rmse)}}
    if test_rmse is not None:
        out.update({f"us101_test_{k}": v for k, v in zip(RMSE, test_rmse)})
    return out


def test_choose_default_is_the_most_pruned_int8_within_two_percent():
    base = [1.0, 2.0, 3.0, 4.0, 5.0]
    rows = [_row("fp32", "-", "fp32", base),
            _row("int8-minmax", "-", "int8 static", [v * 1.01 for v in base]),
            _row("p25-fp32", "p25", "fp32", base),
            _row("p25-int8-minmax", "p25", "int8 static", [v * 1.019 for v in base]),
            _row("p25-int8-entropy", "p25", "int8 static", [v * 1.005 for v in base]),
            _row("p50-int8-minmax", "p50", "int8 static", [1.0, 2.0, 3.0, 4.0, 5.0 * 1.021]),  # 5 s misses
            _row("int8-dynamic", "-", "int8 dynamic", base)]
    best, why = choose_default(rows)
    assert best["variant"] == "p25-int8-entropy" and "(3 qualify)" in why
    rows[-2] = _row("p50-int8-minmax", "p50", "int8 static", [v * 1.02 for v in base])  # exactly +2 %: allowed
    assert choose_default(rows)[0]["variant"] == "p50-int8-minmax"
    worse = [rows[0], _row("int8-minmax", "-", "int8 static", [1.1, 2.0, 3.0, 4.0, 5.0])]
    assert choose_default(worse)[0] is None
    # chosen on validation: test figures that would flip the choice are not read
    flip = [_row("fp32", "-", "fp32", base, test_rmse=base),
            _row("int8-minmax", "-", "int8 static", [v * 1.01 for v in base], test_rmse=[v * 1.5 for v in base]),
            _row("p25-int8-minmax", "p25", "int8 static", [v * 1.05 for v in base], test_rmse=base)]
    best, why = choose_default(flip)
    assert best["variant"] == "int8-minmax" and "validation" in why and "test" not in why


def test_cpu_default_is_the_fastest_of_the_most_pruned_int8_static_or_dynamic():
    """--cpu-default: dynamic int8 competes; among the most pruned qualifying variants the
    lowest B=24 latency wins (not the most accurate), and a slower static one still loses."""
    base = [1.0, 2.0, 3.0, 4.0, 5.0]

    def row(name, prune, precision, k, ms):
        return {**_row(name, prune, precision, [v * k for v in base]), "lat_b24_t1_median_ms": ms}

    rows = [row("fp32", "-", "fp32", 1.0, 3.0),
            row("int8-dynamic", "-", "int8 dynamic", 1.0, 1.0),        # fastest, but not pruned
            row("p25-int8-minmax", "p25", "int8 static", 1.005, 3.9),  # most accurate of the p25 ones
            row("p25-int8-dynamic", "p25", "int8 dynamic", 1.01, 2.7),
            row("p50-int8-dynamic", "p50", "int8 dynamic", 1.03, 2.0)]  # misses +2 %
    best, why = choose_default(rows, cpu=True)
    assert best["variant"] == "p25-int8-dynamic" and "fastest" in why and "(3 qualify)" in why
    assert choose_default(rows)[0]["variant"] == "p25-int8-minmax"     # the NPU rule: static only
    rows[2]["lat_b24_t1_median_ms"] = 2.0
    assert choose_default(rows, cpu=True)[0]["variant"] == "p25-int8-minmax"
