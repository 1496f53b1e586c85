"""`hit-edge demo` (edge/demo/: cli.py, watch.py, plot.py): the pieces against references,
and one short end-to-end run on the real US-101 extract over loopback Zenoh."""
from __future__ import annotations

import itertools
import json
import subprocess
import sys

import numpy as np
import pytest

from edge.demo.cli import DemoConfig, ReplayPeriod, default_clip, split_periods, write_clip
from edge.demo.plot import (
    PAST_S,
    Sample,
    TruthTable,
    future_times,
    make_sample,
    mode_errors,
    pick_samples,
    plot_samples,
    summarize_errors,
)
from edge.demo.watch import percentiles
from hit import paths
from hit.data.loaders import load
from hit.errors import ConfigError
from hit.schema import Tracks


def _tracks(rows):
    """rows: (track_id, t, x, y)."""
    a = np.array(rows, np.float64)
    return Tracks.from_columns(track_id=a[:, 0].astype(np.int64), t=a[:, 1], x=a[:, 2], y=a[:, 3])


def _reference_position(rows, tid, t, max_gap):
    """Slow, obvious: scan the samples of ``tid`` for the pair around ``t``."""
    pts = sorted((r[1], r[2], r[3]) for r in rows if r[0] == tid)
    for (t0, x0, y0), (t1, x1, y1) in itertools.pairwise(pts):
        if abs(t - t0) < 1e-6:
            return (x0, y0)
        if t0 < t < t1:
            if t1 - t0 > max_gap:
                return (np.nan, np.nan)
            w = (t - t0) / (t1 - t0)
            return (x0 + w * (x1 - x0), y0 + w * (y1 - y0))
    if pts and abs(t - pts[-1][0]) < 1e-6:
        return pts[-1][1:]
    return (np.nan, np.nan)


def test_truth_table_matches_a_scan_of_the_samples():
    rng = np.random.default_rng(0)
    rows = []
    for tid in (3, 7, 11):
        t = np.sort(rng.choice(np.arange(0, 60) * 0.1, size=35, replace=False))   # gaps up to ~0.5 s
        for ti in t:
            rows.append((tid, 100.0 + ti, rng.normal(), 30 * ti + rng.normal()))
    rng.shuffle(rows)
    table = TruthTable(_tracks(rows), max_gap_s=0.25)
    for tid in (3, 7, 11, 99):
        q = 100.0 + rng.uniform(-0.5, 6.5, 200)
        q[:20] = [r[1] for r in rows if r[0] == tid][:20] if tid != 99 else q[:20]   # exact sample times too
        got = table.positions(tid, q)
        ref = np.array([_reference_position(rows, tid, t, 0.25) for t in q], np.float64)
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-9)
        assert np.isnan(got).any() and (tid == 99 or np.isfinite(got).any())
    assert 7 in table and 99 not in table


def test_mode_errors_by_hand():
    future = np.zeros((25, 2))
    future[:, 1] = np.arange(1, 26)                     # straight along y
    modes = np.zeros((2, 25, 2))
    modes[0, :, 1] = np.arange(1, 26)
    modes[0, :, 0] = 2.0                                # mode 0: 2 m to the side all along
    modes[1] = future
    modes[1, -1, 1] += 4.0                              # mode 1: exact but the last point 4 m long
    e = mode_errors(modes, np.array([0.7, 0.3]), future)
    assert e == pytest.approx({"ade": 2.0, "fde": 2.0, "min_ade": 4.0 / 25, "min_fde": 2.0})
    e = mode_errors(modes, np.array([0.2, 0.8]), future)
    assert e["ade"] == pytest.approx(4.0 / 25) and e["fde"] == pytest.approx(4.0)


def _sample(tid, lateral, dv=0.0, err=0.0):
    t = np.arange(1, 26) * 0.2
    future = np.stack([lateral * t / 5.0, 20 * t + 0.5 * dv * t ** 2], axis=1)
    modes = np.zeros((2, 25, 5), np.float32)
    modes[:, :, :2] = future + err
    modes[:, :, 2:4] = 0.5
    past = np.stack([np.zeros(16), np.linspace(-60, 0, 16)], axis=1)
    return Sample(tid, 10.0, np.array([0.6, 0.4], np.float32), modes, past, future)


def test_pick_samples_lane_changes_speed_change_typical_distinct_objects():
    glitch = _sample(6, 10.0)
    glitch.future[10, 0] += 2.0                          # a 2 m lateral jump in 0.2 s: not a manoeuvre
    samples = [_sample(1, 0.1), _sample(2, 3.5, err=1.0), _sample(2, 3.6), _sample(3, 0.0, dv=-3.0),
               _sample(4, 2.5, err=0.5), _sample(5, 0.2, err=1.0), glitch]
    picked = pick_samples(samples, 4)
    # best-covered lane change (2, minFDE 0), largest lateral left (4), speed change (3), typical (1)
    assert [s.track_id for s in picked] == [2, 4, 3, 1]
    assert picked[0] is samples[2]
    assert [s.track_id for s in pick_samples(samples, 9)] == [2, 4, 3, 1, 5]     # 6 is never picked
    assert [s.track_id for s in pick_samples(samples[:2], 4)] == [2, 1]
    assert pick_samples([glitch], 4) == []
    with pytest.raises(ConfigError):
        pick_samples(samples, 0)
    agg = summarize_errors([_sample(1, 0.0, err=1.0), _sample(2, 0.0, err=3.0)])
    assert agg["n"] == 2 and agg["fde"] == pytest.approx(np.sqrt(2) * 2.0)


def test_make_sample_needs_the_whole_future():
    rows = [(5, 0.1 * k, 1.0, 2.0 * k) for k in range(90)]     # 0-8.9 s at 10 Hz
    table = TruthTable(_tracks(rows))
    modes = np.zeros((1, 25, 5), np.float32)
    s = make_sample(table, 5, 3.0, np.ones(1), modes)
    assert s is not None and s.past.shape == (int(PAST_S / 0.2) + 1, 2)
    np.testing.assert_allclose(s.future[:, 1], 20 * future_times(3.0), atol=1e-9)
    assert make_sample(table, 5, 4.0, np.ones(1), modes) is None      # future ends at 9.0 s > 8.9 s


def test_plot_writes_a_png(tmp_path):
    import matplotlib.image as mpimg

    png = plot_samples([_sample(1, 3.0), _sample(2, 0.0, dv=-2.0), _sample(3, 1.0)], tmp_path / "p.png", "t")
    img = mpimg.imread(png)
    assert img.shape[0] == int(3.6 * 2 * 110) and img.shape[1] == int(6.4 * 2 * 110)
    assert img[..., :3].std() > 0.05                    # not a blank canvas
    with pytest.raises(ConfigError):
        plot_samples([], tmp_path / "q.png", "t")


def test_percentiles_and_config_checks():
    p = percentiles(np.arange(101.0))
    assert p == {"p50": 50.0, "p99": 99.0, "max": 100.0}
    assert np.isnan(percentiles([])["p50"])
    with pytest.raises(ConfigError):
        DemoConfig(speed=0)
    with pytest.raises(ConfigError):
        DemoConfig(model=paths.REPO_ROOT / "no-such.onnx")


def test_write_clip_cuts_the_recording(tmp_path, us101_path):
    tracks, _ = load(us101_path)
    clip, n, t0 = write_clip(tracks, 100.0, 5.0, tmp_path / "c.npz")
    rel = clip.t - t0
    assert n == 50 and rel.min() >= 100.0 and rel.max() < 105.0
    assert len(clip) == int(((tracks.t - t0 >= 100.0) & (tracks.t - t0 < 105.0)).sum())
    with pytest.raises(ConfigError, match="empty"):
        write_clip(tracks, 5000.0, 5.0, tmp_path / "d.npz")


@pytest.fixture(scope="module")
def us101_test_period(us101_path):
    """(tracks, test period (lo, hi) s into the recording) as `hit-edge data windows` splits the
    extract by default, read from its windows' ``split_info``; and the windows."""
    from hit.data.windows import make_windows

    tracks, _ = load(us101_path)
    w = make_windows(tracks, progress=False)
    lo, hi = w.split_info[tracks.sources[0]]["periods"][2]
    t0 = float(tracks.t.min())
    return tracks, (lo - t0, hi - t0), w


def test_default_clip_is_the_temporal_test_period(us101_test_period, tmp_path):
    """The default replay starts at the test period's first frame (where the first test window's
    history starts), runs 90 s inside it, never touches the train or validation period, and is
    clipped to the period's end when longer; a given start is described by what it overlaps."""
    tracks, (lo, hi), w = us101_test_period
    t_first = float(tracks.t.min())
    periods = split_periods(tracks)
    assert periods["test"] == pytest.approx((lo, hi), abs=1e-6)
    assert DemoConfig().start_s is None and DemoConfig().duration_s == 90.0
    start, dur = default_clip(tracks, 90.0, periods)
    assert lo <= start < lo + 0.1 + 1e-6 and dur == 90.0 and start + dur <= hi
    first_test_history = float(w.t0[w.split == 2].min()) - 3.0 - t_first  # the first test window's history start
    assert abs(first_test_history - start) <= 0.2 + 1e-6
    clip, n, t0 = write_clip(tracks, start, dur, tmp_path / "c.npz")
    rel = np.unique(clip.t) - t0
    assert n == 900 and rel.min() >= lo and rel.max() <= hi
    for name in ("train", "val"):
        assert rel.min() > periods[name][1] + 8.0 - 1e-6 or rel.max() < periods[name][0]  # a guard away at least
    replay = ReplayPeriod.of(rel.min(), rel.max(), periods, default=True)
    assert replay.overlaps == ("test",) and replay.describe() == (
        f"{rel.min():.0f}-{rel.max():.0f} s: the temporal test period ({lo:.0f}-{hi:.0f} s), never trained on")
    # longer than what is left of the period: it ends with the period (the recording's end)
    start, dur = default_clip(tracks, 300.0, periods)
    long_clip, _, _ = write_clip(tracks, start, dur, tmp_path / "l.npz")
    assert float(long_clip.t.max()) - t0 == pytest.approx(hi) and float(long_clip.t.min()) - t0 == pytest.approx(start)
    # a given start that reaches into the training and validation periods says so
    text = ReplayPeriod.of(400.0, 450.0, periods, default=False).describe()
    assert ReplayPeriod.of(400.0, 450.0, periods, default=False).overlaps == ("train", "val")
    assert "overlaps the training period" in text and "the validation period" in text and "never trained on" in text
    assert ReplayPeriod.of(600.0, 650.0, periods, default=False).describe().startswith(
        "600-650 s: inside the temporal test period")
    with pytest.raises(ConfigError):
        DemoConfig(start_s=-1.0)


def test_demo_end_to_end_short(tmp_path, us101_path):
    """`hit-edge demo` on 15 s of the recording at 5x from the default start (the temporal test
    period): router, runtime and publisher processes, the subscriber here; the summary counts
    what the subscriber saw, says what was replayed, and the PNG exists."""
    out = tmp_path / "demo"
    proc = subprocess.run([sys.executable, "-m", "hit.cli", "demo", "--duration", "15",
                           "--speed", "5", "--out", str(out)], check=False, capture_output=True, text=True, timeout=240,
                          cwd=paths.REPO_ROOT)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    s = json.loads((out / "summary.json").read_text())
    tracks, _ = load(us101_path)
    rel = tracks.t - tracks.t.min()
    start, _ = default_clip(tracks, 15.0, split_periods(tracks))
    lo, hi = split_periods(tracks)["test"]
    assert lo <= start and start + 15.0 <= hi
    in_clip = (rel >= start) & (rel < start + 15.0)
    r = s["replayed"]
    assert r["default"] and r["overlaps"] == ["test"] and r["start_s"] == pytest.approx(start)
    assert f"replayed    {start:.0f}-{start + 14.9:.0f} s: the temporal test period" in proc.stdout
    assert s["frames published"] == len(np.unique(tracks.t[in_clip])) == 150
    assert s["frames seen by the subscriber"] == 150
    assert s["objects received"] == int(in_clip.sum())
    assert 0 < s["frames answered"] <= 150
    assert s["frames answered"] + s["frames not answered (skipped by the runtime)"] == 150
    assert s["id mismatches"] == 0 and s["objects not answered"] == 0 and s["answers without a seen track frame"] == 0
    assert s["objects predicted"] == (s["objects predicted by the model"]
                                      + s["objects predicted by constant velocity (short history)"])
    assert s["objects predicted by the model"] > 0
    lat = s["runtime processing ms (received -> answer queued)"]
    assert 0 < lat["p50"] <= lat["p99"] <= lat["max"]
    assert 0 <= s["deadline misses"] <= s["frames answered"]
    err = s["prediction error vs the recording (m)"]
    assert err["n"] > 0 and 0 < err["min_ade"] <= err["ade"] and err["min_fde"] <= err["fde"]
    assert f"answered {s['frames answered']} of" in s["runtime summary"]
    ids = set(np.unique(tracks.track_id[in_clip]).tolist())
    assert s["plotted objects"] and all(o["track_id"] in ids and start <= o["t_s"] < start + 15.0
                                        for o in s["plotted objects"])
    assert (out / "predictions.png").stat().st_size > 10_000
    assert "frames      published 150" in proc.stdout


def test_watcher_counts_what_arrives_over_zenoh():
    """The demo's subscriber on a real router: ids matched by (source, seq) in either arrival
    order, a foreign id and a missing id counted, diagnostics' latency and misses kept."""
    import time

    from edge.demo.watch import Watcher
    from transports.frames import Diagnostics, PredictionFrame, TrackFrame
    from transports.zenoh_io import (
        EmbeddedRouter,
        ZenohSink,
        open_session,
        pick_free_port,
    )

    def track(seq, ids):
        n = len(ids)
        return TrackFrame.from_rows("cam", 10.0 + seq, seq, track_id=np.array(ids), x=np.zeros(n), y=np.arange(n) * 9.0)

    def pred(seq, ids, cv):
        n = len(ids)
        return PredictionFrame("cam", 10.0 + seq, seq, track_id=ids, t_obj=np.full(n, 10.0 + seq), cv_fallback=cv,
                               n_modes=np.ones(n, np.int64), probs=np.ones((n, 9)) * (np.arange(9) == 0),
                               points=np.zeros((n, 9, 25, 5)))

    with EmbeddedRouter(pick_free_port()) as router, open_session(router.client_config()) as session:
        w = Watcher(session, truth=None)
        with ZenohSink(router.client_config()) as sink:
            sent = [track(0, [1, 2, 3]), pred(0, [1, 2, 3], [False, True, False]),      # exact
                    pred(1, [4, 5], [False, False]), track(1, [4, 5]),                  # answer first
                    track(2, [6, 7]), pred(2, [6, 8], [True, True]),                    # 8 foreign, 7 missing
                    pred(3, [9], [False]),                                              # frame never seen
                    Diagnostics("hit-edge", "cam", 0, 10.0, 2.0, 0.0, True, 3, 3),
                    Diagnostics("hit-edge", "cam", 1, 11.0, 9.0, 100.0, False, 2, 2)]
            for f in sent:
                assert sink.wait_for_subscribers(sink.key_for(f), 5.0)
                sink.send(f)
                time.sleep(0.05)                # keep the order on the wire
            deadline = time.monotonic() + 5.0
            while w.counts["diagnostics"] < 2 and time.monotonic() < deadline:
                w.drain()
                time.sleep(0.02)
        w.close()
    c = w.counts
    assert c["track frames"] == 3 and c["track objects"] == 7 and c["frames answered"] == 4
    assert c["objects predicted"] == 8 and c["objects cv"] == 3 and c["objects model"] == 5
    assert c["id mismatches"] == 1 and c["objects not answered"] == 1 and w.unmatched == 1
    assert len(w.e2e_ms) == 2 and min(w.e2e_ms) >= 0        # the answer-first frame has no e2e figure
    assert w.processing_ms == [2.0, 9.0] and c["deadline misses"] == 1
