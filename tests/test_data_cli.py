"""`hit-edge data stats` / `hit-edge data windows` on tracks files the test writes."""
from __future__ import annotations

import json

import numpy as np
import pytest

from hit.cli import main
from hit.data.maneuvers import CLASS_NAMES
from hit.data.store import save_tracks
from hit.data.windows import WindowConfig, load_windows, make_windows
from hit.schema import Tracks


def scene(n_vehicles: int, seed: int, name: str) -> Tracks:
    """Vehicles on 3 lanes at 10 Hz, some braking, one missing frame per vehicle."""
    rng = np.random.default_rng(seed)
    cols = {k: [] for k in ("track_id", "t", "x", "y", "vy", "lane")}
    for i in range(n_vehicles):
        t = np.round(rng.uniform(0, 20), 1) + np.arange(150) * 0.1
        t = np.delete(t, rng.integers(0, 150))
        v = rng.uniform(10, 30)
        brake = rng.random() < 0.3
        y = 30.0 * (i % 7) + v * (t - t[0]) - (1.5 * np.clip(t - t[0] - 6, 0, 5) ** 2 if brake else 0)
        lane = i % 3 + 1
        for k, val in (("track_id", np.full(t.shape, i)), ("t", t), ("x", np.full(t.shape, 1.85 + 3.7 * (lane - 1))),
                       ("y", y), ("vy", np.full(t.shape, v)), ("lane", np.full(t.shape, lane))):
            cols[k].append(val)
    return Tracks.from_columns(sources=(name,), **{k: np.concatenate(v) for k, v in cols.items()}).sorted()


@pytest.fixture()
def files(tmp_path):
    a, b = scene(30, 0, "a"), scene(12, 1, "b")
    return (save_tracks(tmp_path / "a.npz", a), a), (save_tracks(tmp_path / "b.npz", b), b)


def test_stats_json_matches_windows(files, capsys):
    (pa, ta), (pb, tb) = files
    assert main(["data", "stats", str(pa), str(pb), "--json", "--max-neighbors", "4"]) == 0
    out = json.loads(capsys.readouterr().out)
    cfg = WindowConfig(max_neighbors=4)
    wa, wb = make_windows(ta, cfg, progress=False), make_windows(tb, cfg, progress=False)
    fa, fb = out["files"]
    assert fa["rows"] == len(ta) and fa["tracks"] == 30 and fb["tracks"] == 12
    assert fa["windows"] == len(wa) > 0 and fb["windows"] == len(wb) > 0
    assert out["total"]["windows"] == len(wa) + len(wb)
    assert out["total"]["rows"] == len(ta) + len(tb)
    assert fa["maneuvers"] == dict(zip(CLASS_NAMES, np.bincount(wa.maneuver, minlength=9).tolist()))
    assert fa["maneuvers"]["keep-brake"] > 0
    assert fa["dropped_windows"] == wa.drops and sum(wa.drops.values()) > 0
    nb = (wa.node_ids[:, 1:] >= 0).sum(1)
    assert fa["neighbours_per_window"] == {"mean": round(float(nb.mean()), 3), "median": float(np.median(nb)),
                                           "max": int(nb.max())}
    assert fa["neighbours_per_window"]["max"] <= 4
    assert fa["shed"]["total"] == int(wa.n_shed.sum())
    assert sum(fa["splits"].values()) == fa["windows"]
    assert out["total"]["dropped_windows"]["gap in target history"] == (
        wa.drops["gap in target history"] + wb.drops["gap in target history"])
    assert fa["source_step_s"] == {"a": pytest.approx(0.1)}


def test_stats_text_and_stride(files, capsys):
    (pa, ta), _ = files
    assert main(["data", "stats", str(pa), "--stride", "5"]) == 0
    text = capsys.readouterr().out
    n = len(make_windows(ta, WindowConfig(stride=5), progress=False))
    assert f"windows       {n:,} (" in text
    for word in ("rows", "tracks", "neighbours", "keep-brake", "right-accelerate", "gap in target history",
                 "skipped rows"):
        assert word in text


def test_windows_command_saves(files, tmp_path, capsys):
    (pa, ta), (pb, tb) = files
    out = tmp_path / "w.npz"
    assert main(["data", "windows", str(pa), str(pb), "--out", str(out)]) == 0
    w = load_windows(out)
    wa = make_windows(ta, WindowConfig(), progress=False)
    assert w.sources == ("a", "b") and len(w) == len(wa) + len(make_windows(tb, progress=False))
    assert np.array_equal(w.hist[: len(wa)], wa.hist) and np.all(w.source[len(wa):] == 1)
    assert "windows from 2 file(s)" in capsys.readouterr().out


def test_missing_file_is_a_clear_error(tmp_path, capsys):
    assert main(["data", "stats", str(tmp_path / "nope.csv")]) == 1
    err = capsys.readouterr().err
    assert "nope.csv" in err and "no such file" in err


def test_stats_on_the_real_us101_extract(us101_path, capsys):
    """Acceptance: counts printed by `hit-edge data stats` on the shared US-101 extract."""
    assert main(["data", "stats", str(us101_path), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    f = out["files"][0]
    with capsys.disabled():
        print(f"\nhit-edge data stats US-101: rows {f['rows']}, tracks {f['tracks']}, windows {f['windows']}, "
              f"splits {f['splits']}, neighbours {f['neighbours_per_window']}, shed {f['shed']}, "
              f"dropped {f['dropped_windows']}, skipped rows {f['skipped_rows']}, maneuvers {f['maneuvers']}")
    assert f["rows"] == 112_603 and f["tracks"] == 240
    assert f["windows"] > 40_000 and sum(f["maneuvers"].values()) == f["windows"]
    assert f["source_step_s"] and all(abs(v - 0.1) < 1e-3 for v in f["source_step_s"].values())
