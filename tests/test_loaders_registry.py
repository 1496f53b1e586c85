"""The loader registry (auto-detection, FORMATS) and the shared row/kinematics steps vs slow references."""
from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

from hit.data import loaders
from hit.data.loaders import FORMATS, detect_format, load
from hit.data.loaders import _common as common
from hit.data.loaders import _kinematics as kin
from hit.data.store import save_tracks
from hit.errors import ConfigError, DataFormatError
from hit.schema import LoadReport

from test_loaders_highd import _truth, write_highd
from test_loaders_sumo import _fcd, _veh


def test_formats_table():
    assert set(FORMATS) == {"ngsim", "ngsim_us101_extract", "highd", "sumo_fcd", "npz"}
    assert FORMATS["ngsim"] is loaders.load_ngsim_native


def test_auto_detects_every_format(us101_path, peachtree_path, tmp_path):
    assert detect_format(us101_path) == "ngsim_us101_extract"
    assert detect_format(peachtree_path) == "ngsim"
    hd = write_highd(tmp_path, _truth())
    assert detect_format(hd) == "highd"
    fcd = tmp_path / "run.xml"
    fcd.write_text(_fcd([(0.0, [_veh("v1", 0, 0, 90, 1.0)])]))
    assert detect_format(fcd) == "sumo_fcd"
    assert detect_format(tmp_path / "run.xml.gz") == "sumo_fcd"
    # every detected format loads through load(), npz round-trips exactly
    tracks, report = load(peachtree_path)
    assert report.rows_kept == 5000
    npz = save_tracks(tmp_path / "peach.npz", tracks)
    assert detect_format(npz) == "npz"
    back, rep2 = load(npz)
    assert back == tracks and rep2.rows_kept == len(tracks)
    assert len(load(hd)[0]) == 66 and len(load(fcd)[0]) == 1


def test_unknown_formats_raise_naming_file_and_expectation(tmp_path):
    odd = tmp_path / "odd.csv"
    odd.write_text("a,b,c\n1,2,3\n")
    with pytest.raises(DataFormatError) as err:
        load(odd)
    assert str(odd) in str(err.value) and err.value.line == 1
    assert "native NGSIM" in err.value.reason and "highD" in err.value.reason
    (tmp_path / "thing.parquet").write_bytes(b"PAR1")
    with pytest.raises(DataFormatError) as err:
        load(tmp_path / "thing.parquet")
    assert "unknown file type '.parquet'" in err.value.reason
    with pytest.raises(DataFormatError) as err:
        load(tmp_path / "missing.csv")
    assert err.value.reason == "no such file" and "missing.csv" in str(err.value)
    hd = write_highd(tmp_path, _truth())
    renamed = hd.with_name("tracks_01.csv")
    hd.rename(renamed)
    with pytest.raises(DataFormatError) as err:
        load(renamed)
    assert "NN_tracks.csv" in err.value.reason
    with pytest.raises(ConfigError):
        load(odd, fmt="kitti")


# ---- the shared steps against slow, obvious references -----------------------------------


def _random_rows(rng, n=400, n_keys=7):
    key = rng.integers(0, n_keys, n).astype(np.int64)
    t = rng.integers(0, 60, n) * 0.1
    line = np.arange(2, n + 2)
    return key, t, line


def _ref_clean(key, t, line, strict):
    seen, latest, keep = set(), {}, []
    dups, late = [], []
    for i in range(len(key)):  # file order
        k, tt = int(key[i]), float(t[i])
        if (k, tt) in seen:
            dups.append(line[i])
            continue
        seen.add((k, tt))
        if strict and k in latest and tt < latest[k]:
            late.append(line[i])
            continue
        latest[k] = max(latest.get(k, -np.inf), tt)
        keep.append(i)
    keep.sort(key=lambda i: (key[i], t[i]))
    return keep, dups, late


@pytest.mark.parametrize("strict", [False, True])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_clean_order_matches_reference(seed, strict):
    key, t, line = _random_rows(np.random.default_rng(seed))
    rep = LoadReport(path="x")
    got = common.clean_order(key, t, line, rep, strict_order=strict)
    keep, dups, late = _ref_clean(key, t, line, strict)
    assert got.tolist() == keep
    assert rep.skipped.get("duplicate (id, time)", 0) == len(dups)
    if dups:
        assert rep.examples["duplicate (id, time)"] == min(dups)
    assert rep.skipped.get("out of order (time goes back within the track)", 0) == len(late)


def _ref_split(key, t, gap, breaks):
    ids, k_of, prev = [], Counter(), None
    stride = common.id_stride(int(max(key)))
    for i in range(len(key)):
        if prev is not None and key[i] == key[prev] and (t[i] - t[prev] > gap or breaks[i] != breaks[prev]):
            k_of[int(key[i])] += 1
        ids.append(int(key[i]) + k_of[int(key[i])] * stride)
        prev = i
    return ids


def test_split_tracks_matches_reference():
    rng = np.random.default_rng(5)
    key = np.sort(rng.integers(0, 5, 300)).astype(np.int64)
    t = np.concatenate([np.sort(rng.uniform(0, 100, (key == k).sum())) for k in range(5)])
    breaks = rng.integers(0, 2, 300) * (rng.uniform(size=300) < 0.05)
    rep = common.SourceLoadReport(path="x")
    got = common.split_tracks(key, t, 5.0, rep, breaks=breaks)
    assert got.tolist() == _ref_split(key, t, 5.0, breaks)
    assert rep.split_tracks == len(np.unique(got)) - len(np.unique(key))


def _ref_kinematics(track, t, x, y, speed, accel, dt, k, span, moving):
    """Per-track Python loops: runs, chords, fills, derivatives."""
    n = len(t)
    ux, uy = np.full(n, np.nan), np.full(n, np.nan)
    assumed = np.zeros(n, bool)
    ax, ay = np.zeros(n), np.zeros(n)
    run_of = np.zeros(n, int)
    r = 0
    for i in range(1, n):
        if track[i] != track[i - 1] or t[i] - t[i - 1] > 1.5 * dt:
            r += 1
        run_of[i] = r
    for i in range(n):
        members = [j for j in range(n) if run_of[j] == run_of[i]]
        lo, hi = max(i - k, members[0]), min(i + k, members[-1])
        c = np.array([x[hi] - x[lo], y[hi] - y[lo]])
        if np.hypot(*c) >= 0.05 and moving[i]:
            ux[i], uy[i] = c / np.hypot(*c)
    for tid in np.unique(track):
        rows = [i for i in range(n) if track[i] == tid]
        valid = [i for i in rows if not np.isnan(ux[i])]
        for i in rows:
            if np.isnan(ux[i]):
                before = [j for j in valid if j < i]
                src = before[-1] if before else (valid[0] if valid else None)
                ux[i], uy[i] = (ux[src], uy[src]) if src is not None else (0.0, 1.0)
                assumed[i] = src is None
    vx, vy = speed * ux, speed * uy
    for i in range(n):
        members = [j for j in range(n) if run_of[j] == run_of[i]]
        lo, hi = max(i - span, members[0]), min(i + span, members[-1])
        if hi > lo:
            d = np.array([vx[hi] - vx[lo], vy[hi] - vy[lo]]) / (t[hi] - t[lo])
        else:
            d = np.zeros(2)
        u = np.array([ux[i], uy[i]])
        normal = d - (d @ u) * u
        ax[i], ay[i] = accel[i] * u + normal
    return ux, uy, vx, vy, ax, ay, assumed


def test_kinematics_match_reference():
    rng = np.random.default_rng(3)
    parts = []
    for tid in range(5):
        m = 1 if tid == 4 else int(rng.integers(40, 75))
        frames = np.sort(rng.choice(80, m, replace=False))  # long runs, gaps, single-row runs
        parts.append((np.full(m, tid), frames * 0.1))
    track = np.concatenate([p[0] for p in parts])
    t = np.concatenate([p[1] for p in parts])
    n = len(t)
    x = np.cumsum(rng.normal(0, 0.3, n))
    y = np.cumsum(rng.uniform(0, 2, n))
    speed = rng.uniform(0, 20, n)
    speed[rng.uniform(size=n) < 0.15] = 0.0
    accel = rng.normal(0, 1, n)
    moving = speed >= 0.5
    seg = common.segment_starts(track, t, 0.1)
    ts = common.segment_starts(track, t, np.inf)
    ux, uy, assumed = kin.chord_direction(x, y, seg, ts, k=3, moving=moving)
    vx, vy, ax, ay = kin.velocity_acceleration(speed, accel, ux, uy, t, seg, span=2)
    ref = _ref_kinematics(track, t, x, y, speed, accel, 0.1, 3, 2, moving)
    assert assumed.tolist() == ref[6].tolist() and assumed[track == 4].all()  # the 1-row track
    for got, want in zip((ux, uy, vx, vy, ax, ay), ref[:6]):
        assert np.allclose(got, want, atol=1e-9)
    normal = np.hypot(ax - accel * ux, ay - accel * uy)
    assert np.percentile(normal, 75) > 1.0  # the normal part is exercised, not trivially zero
