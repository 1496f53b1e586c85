"""Paper-protocol windows: synthetic tracks with known answers, a slow reference, the real US-101 extract."""
from __future__ import annotations

import numpy as np
import pytest

from hit.data.maneuvers import CLASS_NAMES
from hit.data.split import DROP_GUARD, NOT_SPLIT, time_split, time_split_periods, vehicle_split
from hit.data.windows import (
    DROP_GAP_FUT, DROP_GAP_HIST, WindowConfig, Windows, load_windows, make_windows, save_windows,
    source_steps,
)
from hit.errors import ConfigError
from hit.schema import Tracks

CFG = WindowConfig(split_by="train")  # window-cutting tests: no split drops; splits are tested below


def track(tid, t, x, y, lane=-1, vx=0.0, vy=0.0):
    t = np.asarray(t, np.float64)
    n = t.shape[0]
    b = lambda v: np.broadcast_to(np.asarray(v, np.float64), (n,)).copy()  # noqa: E731
    return dict(track_id=np.full(n, tid, np.int64), t=t, x=b(x), y=b(y), vx=b(vx), vy=b(vy),
                lane=np.broadcast_to(np.asarray(lane, np.int16), (n,)).copy())


def build(parts, sources=("synthetic",)):
    cols = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    return Tracks.from_columns(sources=sources, **cols).sorted()


def t10(seconds, start=0.0):
    """10 Hz timestamps start ... start + seconds (exclusive)."""
    return start + np.arange(int(round(seconds * 10))) * 0.1


# --------------------------------------------------------------------------------------
# grid, counts, futures
def test_straight_lane_counts_and_future_timestamps():
    t = t10(20.0, start=1000.0)
    tr = build([track(1, t, 3.7, 100.0 + 10.0 * (t - 1000.0), lane=2, vy=10.0)])
    w = make_windows(tr, CFG, progress=False)
    # slots 0..99 at 0.2 s; t0 slot from 15 to 99 - 25
    assert len(w) == 99 - 25 - 15 + 1
    assert w.hist.shape == (len(w), 16, 25, 6) and w.fut.shape == (len(w), 25, 2)
    assert np.allclose(np.diff(w.t0), 0.2)
    assert w.t0[0] == pytest.approx(1003.0)
    # y = 10 m/s * t: the future's y / 10 are the future timestamps relative to t0
    assert np.allclose(w.fut[:, :, 1] / 10.0, 0.2 * np.arange(1, 26), atol=1e-5)
    assert np.allclose(w.fut[:, :, 0], 0.0)
    assert np.allclose(w.hist[:, :, 0, 1] / 10.0, 0.2 * np.arange(-15, 1), atol=1e-5)
    assert np.all(w.hist[:, -1, 0, :2] == 0.0)          # target at origin at t0
    assert np.all(w.hist[:, :, 0, 3] == 10.0)           # vy kept, not translated
    assert w.hist_mask[:, :, 0].all() and not w.hist_mask[:, :, 1:].any()
    assert np.all(w.node_ids[:, 0] == 1) and np.all(w.node_ids[:, 1:] == -1)
    assert np.all(w.lat == 0) and np.all(w.lon == 0)
    assert w.drops == {DROP_GAP_HIST: 0, DROP_GAP_FUT: 0}


@pytest.mark.parametrize("hz", [10, 25])
def test_source_rate_does_not_matter(hz):
    t = np.arange(20 * hz) / hz
    tr = build([track(7, t, 0.0, 20.0 * t, vy=20.0)])
    w = make_windows(tr, CFG, progress=False)
    assert len(w) == 60
    assert np.allclose(w.fut[:, :, 1] / 20.0, 0.2 * np.arange(1, 26), atol=1e-5)
    steps = source_steps(tr)
    assert steps["per_source"]["synthetic"] == pytest.approx(1.0 / hz)
    assert steps["irregular tracks"] == 0 and steps["tracks whose step does not divide dt"] == 0


def test_irregular_and_non_dividing_steps_are_reported():
    t13 = np.arange(300) / 13.0                         # 13 Hz radar-like: does not divide 0.2 s
    t_irr = np.sort(np.concatenate([t10(20.0), [5.03, 7.07]]))
    tr = build([track(1, t13, 0.0, t13), track(2, t_irr, 5.0, t_irr)])
    s = source_steps(tr)
    assert s["tracks whose step does not divide dt"] == 1
    assert s["irregular tracks"] == 1  # 13 Hz is regular; the extra rows at 5.03/7.07 s are not
    w = make_windows(tr, CFG, progress=False)
    assert w.counts["tracks whose step does not divide dt"] == 1 and w.counts["irregular-step tracks"] == 1


def test_gap_windows_dropped_and_counted_by_reason():
    t = t10(20.0)
    t = t[np.abs(t - 10.2) > 1e-6]                      # slot 51 (t = 10.2 s) missing
    tr = build([track(1, t, 0.0, 10.0 * t, vy=10.0)])
    w = make_windows(tr, CFG, progress=False)
    # t0 slots 15..74; history covers slot 51 for t0 in 51..66, future for t0 in 26..50
    assert w.drops[DROP_GAP_HIST] == 16
    assert w.drops[DROP_GAP_FUT] == 25
    assert len(w) == 60 - 41
    g = np.rint(w.t0 / 0.2).astype(int)
    assert not np.any((g >= 26) & (g <= 66))


def test_stride():
    t = t10(20.0)
    tr = build([track(1, t, 0.0, 10.0 * t)])
    w = make_windows(tr, WindowConfig(stride=5, split_by="train"), progress=False)
    g = np.rint(w.t0 / 0.2).astype(int)
    assert np.all(g % 5 == 0) and list(g) == list(range(15, 75, 5))


def test_reused_id_far_apart_makes_two_segments():
    a, b = t10(10.0), t10(10.0, start=200.0)
    tr = build([track(3, np.concatenate([a, b]), 0.0, np.concatenate([a, b]))])
    w = make_windows(tr, CFG, progress=False)
    assert w.counts["segments"] == 2
    assert len(w) == 2 * (49 - 25 - 15 + 1)
    assert w.drops[DROP_GAP_HIST] == 0 and w.drops[DROP_GAP_FUT] == 0


# --------------------------------------------------------------------------------------
# maneuvers
def lane_change_track(tid, lanes_known: bool, direction: int = -1):
    """Constant 15 m/s along y; moves one lane (3.7 m) toward smaller x (left, direction=-1)
    between t = 9.5 and 10.5 s; lane 2 -> 1 at t = 10.0 s."""
    t = t10(24.0)
    x = 5.55 + direction * 3.7 * np.clip(t - 9.5, 0.0, 1.0)
    lane = np.where(t < 10.0 - 1e-9, 2, 2 + direction) if lanes_known else -1
    return track(tid, t, x, 15.0 * t, lane=lane, vy=15.0)


@pytest.mark.parametrize("direction,label", [(-1, 1), (+1, 2)])
def test_lane_change_known_lanes(direction, label):
    w = make_windows(build([lane_change_track(1, True, direction)]), CFG, progress=False)
    changing = (w.t0 >= 6.0 - 1e-6) & (w.t0 <= 13.8 + 1e-6)   # lane differs at t0+4 or t0-4
    assert changing.sum() == 40
    assert np.all(w.lat[changing] == label)
    assert np.all(w.lat[~changing] == 0)
    assert np.all(w.lon == 0)


def test_lane_renumbering_without_movement_is_not_a_lane_change():
    t = t10(24.0)
    lane = np.where(t < 10.0, 0, 1)                        # SUMO: a ramp lane added on the right at 10 s
    w = make_windows(build([track(1, t, 5.0, 15.0 * t, lane=lane)]), CFG, progress=False)
    assert np.all(w.lat == 0)


def test_lane_change_unknown_lanes_uses_displacement():
    w = make_windows(build([lane_change_track(1, False)]), CFG, progress=False)
    # x drop between t0 and t0+4 (or t0-4 and t0) exceeds 1.85 m when the interval covers
    # more than half of the 9.5 ... 10.5 s manoeuvre, i.e. t0 in (6.0, 10.0) or (10.0, 14.0);
    # at t0 = 10.0 exactly each side moved exactly 1.85 m, not more: keep
    expect = (w.t0 > 6.0 + 1e-6) & (w.t0 < 14.0 - 1e-6) & (np.abs(w.t0 - 10.0) > 1e-6)
    assert np.array_equal(w.lat == 1, expect)
    assert np.all(w.lat[~expect] == 0)


def speed_profile_y(s, v0, accel, t_change, duration=4.0):
    """Position (m) at times s: v0 until t_change, then ``accel`` for ``duration`` s, then constant."""
    d = np.clip(s - t_change, 0.0, duration)
    return v0 * s + 0.5 * accel * d**2 + accel * duration * np.clip(s - t_change - duration, 0.0, None)


def test_braking_and_accelerating():
    for accel, label in ((-3.0, 1), (+3.0, 2)):
        t = t10(30.0)
        w = make_windows(build([track(1, t, 0.0, speed_profile_y(t, 20.0, accel, 10.0))]), CFG, progress=False)
        assert np.all(w.lon[w.t0 < 5.0 - 1e-6] == 0)           # future ends before the change
        i = np.argmin(np.abs(w.t0 - 10.0))                      # v_past 20, v_fut (20 * 5 + a * 8 + 4a) / 5
        assert w.lon[i] == label
        # the rule, computed from the known positions
        y = lambda s: speed_profile_y(s, 20.0, accel, 10.0)  # noqa: E731
        ratio = ((y(w.t0 + 5) - y(w.t0)) / 5) / ((y(w.t0) - y(w.t0 - 3)) / 3)
        expect = np.where(ratio < 0.8, 1, np.where(ratio > 1.25, 2, 0))
        assert np.array_equal(w.lon, expect) and (expect == label).sum() > 5
    assert set(CLASS_NAMES) >= {"keep-brake", "left-accelerate", "right-keep"} and len(CLASS_NAMES) == 9


def test_standing_vehicle_is_keep():
    t = t10(20.0)
    rng = np.random.default_rng(0)
    w = make_windows(build([track(1, t, rng.normal(0, 0.02, t.shape), rng.normal(0, 0.02, t.shape))]),
                     CFG, progress=False)
    assert np.all(w.lon == 0) and np.all(w.lat == 0)


# --------------------------------------------------------------------------------------
# neighbours
def test_more_than_k_neighbours_nearest_kept_and_rest_shed():
    t = t10(10.0)
    parts = [track(0, t, 5.55, 10.0 * t, lane=2)]
    rng = np.random.default_rng(1)
    offsets = rng.permutation(np.linspace(-26.0, 26.0, 30))     # 30 neighbours in lanes 1..3
    for i, dy in enumerate(offsets):
        lane = 1 + i % 3
        parts.append(track(100 + i, t, 1.85 + 3.7 * (lane - 1), 10.0 * t + dy, lane=lane))
    w = make_windows(build(parts), CFG, progress=False)
    tw = w.take(w.node_ids[:, 0] == 0)
    assert len(tw) == 10                                          # t0 slots 15 ... 24
    assert np.all(tw.n_shed == 30 - 24)
    assert np.all(tw.node_ids[:, 1:] >= 100)
    d = np.hypot(tw.hist[:, -1, 1:, 0], tw.hist[:, -1, 1:, 1])
    assert np.all(np.diff(d, axis=1) >= -1e-5)                 # nearest first
    ids = np.array([100 + i for i in range(30)])
    dist = np.hypot(1.85 + 3.7 * (np.arange(30) % 3) - 5.55, offsets)
    assert np.array_equal(tw.node_ids[0, 1:], ids[np.argsort(dist, kind="stable")][:24])
    assert tw.hist_mask[:, :, :].all()


def test_region_bounds_lanes_known_and_unknown():
    t = t10(10.0)
    y = 10.0 * t
    parts = [
        track(0, t, 5.55, y, lane=2),                    # target
        track(1, t, 5.55, y + 27.0, lane=2),              # inside along the road
        track(2, t, 5.55, y - 27.6, lane=2),              # outside: > 27.432 m behind
        track(3, t, 12.95, y + 5.0, lane=4),              # two lanes away: outside
        track(4, t, 9.25, y - 3.0, lane=3),               # adjacent lane: inside
        track(5, t, 5.55 + 5.9, y + 1.0, lane=-1),        # lane unknown, |dx| 5.9 <= 6: inside
        track(6, t, 5.55 - 6.1, y + 1.0, lane=-1),        # lane unknown, |dx| 6.1 > 6: outside
    ]
    w = make_windows(build(parts), CFG, progress=False)
    tw = w.take(w.node_ids[:, 0] == 0)
    assert len(tw) > 0
    for row in tw.node_ids:
        assert list(row[1:4]) == [4, 5, 1] and np.all(row[4:] == -1)
    assert np.all(tw.n_shed == 0)
    # narrower region by config
    w2 = make_windows(build(parts), WindowConfig(region_along=10.0, region_lateral=5.0, split_by="train"), progress=False)
    tw2 = w2.take(w2.node_ids[:, 0] == 0)
    assert list(tw2.node_ids[0, 1:3]) == [4, -1]


def test_neighbour_history_masked_where_absent():
    t = t10(12.0)
    late = t[t >= 4.0 - 1e-9]                              # neighbour appears at t = 4.0 s
    tr = build([track(0, t, 0.0, 10.0 * t), track(9, late, 1.0, 10.0 * late + 5.0)])
    w = make_windows(tr, CFG, progress=False)
    tw = w.take(w.node_ids[:, 0] == 0)
    first = tw.take(np.argmin(tw.t0))                       # t0 = 3.0: neighbour absent
    assert first.t0[0] == pytest.approx(3.0) and first.node_ids[0, 1] == -1
    i = np.argmin(np.abs(tw.t0 - 5.0))                      # t0 = 5.0: present from 4.0 s = step 10
    assert tw.node_ids[i, 1] == 9
    assert list(tw.hist_mask[i, :, 1]) == [False] * 10 + [True] * 6
    assert np.all(tw.hist[i, :10, 1] == 0.0)
    assert np.allclose(tw.hist[i, 10:, 1, 0], 1.0) and np.allclose(tw.hist[i, -1, 1, 1], 5.0)


def test_max_neighbors_zero_and_override():
    t = t10(10.0)
    tr = build([track(0, t, 0.0, 10 * t), track(1, t, 1.0, 10 * t + 3)])
    w = make_windows(tr, WindowConfig(max_neighbors=0, split_by="train"), progress=False)
    assert w.hist.shape[2] == 1 and np.all(w.n_shed == 1)


# --------------------------------------------------------------------------------------
# splits
def window_spans(w, cfg: WindowConfig) -> tuple[np.ndarray, np.ndarray]:
    """(W,) start and end seconds of every window's span (first history sample, last future sample)."""
    return w.t0 - cfg.hist_seconds, w.t0 + cfg.fut_seconds


def assert_time_split_cannot_leak(w, cfg: WindowConfig) -> None:
    """Per source: every val/test window starts at least guard_s after the last train window
    ends (and test after val), so no window, target or neighbour shares a moment across splits."""
    a, b = window_spans(w, cfg)
    for src in np.unique(w.source):
        s = w.source == src
        for early, late in ((0, 1), (0, 2), (1, 2)):
            e, l_ = s & (w.split == early), s & (w.split == late)
            if e.any() and l_.any():
                assert a[l_].min() - b[e].max() >= cfg.guard_s - 1e-6, (w.sources[src], early, late)
        assert w.split_info[w.sources[src]]["by"] == "time"


def test_time_split_periods_and_guard():
    periods = time_split_periods(100.0, 200.0, (0.6, 0.15, 0.25), guard_s=8.0)
    assert np.allclose(periods, ((100.0, 156.0), (164.0, 171.0), (179.0, 200.0)))
    labels = time_split(np.array([100.0, 150.0, 150.0, 164.0, 170.0, 180.0]),
                        np.array([108.0, 156.0, 158.0, 171.0, 178.0, 188.0]), periods)
    assert labels.tolist() == [0, 0, NOT_SPLIT, 1, NOT_SPLIT, 2]
    with pytest.raises(ConfigError):
        WindowConfig(guard_s=7.0)  # shorter than one 8 s window span: windows could overlap
    assert WindowConfig(split_by="vehicle", guard_s=0.0).split_fractions == (0.7, 0.1, 0.2)


def test_time_split_drops_straddling_windows_and_cannot_leak():
    t = t10(200.0)
    parts = [track(i, t, 3.7 * (i % 5), 10 * t + 40.0 * (i // 5)) for i in range(20)]
    tr = build(parts)
    everything = make_windows(tr, CFG, progress=False)
    w = make_windows(tr, WindowConfig(), progress=False)
    a, b = window_spans(everything, WindowConfig())
    periods = time_split_periods(float(tr.t.min()), float(tr.t.max()))
    inside = np.zeros(len(everything), bool)
    for lo, hi in periods:  # the reference: a window is kept iff its span lies inside one period
        inside |= (a >= lo - 1e-6) & (b <= hi + 1e-6)
    assert len(w) == int(inside.sum()) and w.drops[DROP_GUARD] == len(everything) - len(w) > 0
    assert set(np.unique(w.split).tolist()) == {0, 1, 2}
    assert_time_split_cannot_leak(w, WindowConfig())
    # a train window reaching into the guard would be a leak: the check must see it
    bad_split = w.split.copy()
    bad_split[np.flatnonzero(w.split == 1)[0]] = 0
    leaky = w.take(np.arange(len(w)))
    leaky.split = bad_split
    with pytest.raises(AssertionError):
        assert_time_split_cannot_leak(leaky, WindowConfig())


def test_whole_file_split_and_saved_split_info(tmp_path):
    t = t10(20.0)
    tr = build([track(i, t, 3.7 * i, 10 * t) for i in range(3)])
    w = make_windows(tr, WindowConfig(split_by="test"), progress=False)
    assert len(w) > 0 and np.all(w.split == 2) and DROP_GUARD not in w.drops
    back = load_windows(save_windows(tmp_path / "w.npz", w))
    assert back.split_info == w.split_info == {w.sources[0]: {"by": "test"}}


def test_split_by_vehicle_disjoint_and_proportional():
    t = t10(10.0)
    parts = [track(i, t, 3.7 * (i % 5), 10 * t + 40.0 * (i // 5)) for i in range(300)]
    by_vehicle = WindowConfig(split_by="vehicle")
    w = make_windows(build(parts), by_vehicle, progress=False)
    owner = {}
    for tid, s in zip(w.node_ids[:, 0].tolist(), w.split.tolist()):
        assert owner.setdefault(tid, s) == s                 # one vehicle, one split
    counts = np.bincount(list(owner.values()), minlength=3)
    assert list(counts) == [210, 30, 60]
    again = make_windows(build(parts), by_vehicle, progress=False)
    assert np.array_equal(again.split, w.split)
    other = make_windows(build(parts), WindowConfig(split_by="vehicle", seed=1), progress=False)
    assert not np.array_equal(other.split, w.split)


def test_vehicle_split_per_recording_independent():
    a = vehicle_split(np.arange(100), "rec-a", seed=3)
    b = vehicle_split(np.arange(100), "rec-b", seed=3)
    assert a != b and sorted(a) == sorted(b) == list(range(100))
    assert vehicle_split(np.arange(100), "rec-a", seed=3) == a
    with pytest.raises(ConfigError):
        vehicle_split(np.arange(3), "x", fractions=(0.5, 0.5, 0.5))


# --------------------------------------------------------------------------------------
# a slow, obvious reference over a random scene
def reference_windows(tr: Tracks, cfg: WindowConfig):
    """Per-window Python loops implementing the module docstring's rules directly."""
    out = []
    drops = {DROP_GAP_HIST: 0, DROP_GAP_FUT: 0}
    origin = tr.t.min()
    rows = {}                                                # tid -> {slot: row}, closest row wins
    best = {}
    for r in range(len(tr)):
        k = int(round((tr.t[r] - origin) / cfg.dt))
        res = abs(tr.t[r] - origin - k * cfg.dt)
        key = (int(tr.track_id[r]), k)
        if res <= cfg.time_tol + 1e-9 and res < best.get(key, np.inf):
            best[key] = res
            rows.setdefault(key[0], {})[k] = r
    H, F, K = cfg.hist_steps, cfg.fut_steps, cfg.max_neighbors
    lc = int(round(cfg.lane_change_window / cfg.dt))
    for tid, slots in rows.items():
        first, last = min(slots), max(slots)
        for g in range(first + H - 1, last - F + 1):
            if g % cfg.stride:
                continue
            if any(s not in slots for s in range(g - H + 1, g + 1)):
                drops[DROP_GAP_HIST] += 1
                continue
            if any(s not in slots for s in range(g + 1, g + F + 1)):
                drops[DROP_GAP_FUT] += 1
                continue
            r0 = slots[g]
            x0, y0, l0 = tr.x[r0], tr.y[r0], int(tr.lane[r0])
            cands = []
            for ot, oslots in rows.items():
                if ot == tid or g not in oslots:
                    continue
                r = oslots[g]
                dx, dy, ol = tr.x[r] - x0, tr.y[r] - y0, int(tr.lane[r])
                lat_ok = abs(ol - l0) <= cfg.region_lanes if (ol >= 0 and l0 >= 0) else abs(dx) <= cfg.region_lateral
                if abs(dy) <= cfg.region_along and lat_ok:
                    cands.append((float(np.hypot(dx, dy)), ot))
            cands.sort()
            nodes = [tid] + [c[1] for c in cands[:K]]
            hist = np.zeros((H, K + 1, 6))
            mask = np.zeros((H, K + 1), bool)
            for j, nt in enumerate(nodes):
                for i, s in enumerate(range(g - H + 1, g + 1)):
                    r = rows[nt].get(s)
                    if r is not None:
                        mask[i, j] = True
                        hist[i, j] = [tr.x[r] - x0, tr.y[r] - y0, tr.vx[r], tr.vy[r], tr.ax[r], tr.ay[r]]
            fut = np.array([[tr.x[slots[s]] - x0, tr.y[slots[s]] - y0] for s in range(g + 1, g + F + 1)])
            # lateral
            rp = slots.get(max(g - lc, first), slots[g - H + 1])
            rf = slots[g + min(lc, F)]
            lanes = [int(tr.lane[rp]), l0, int(tr.lane[rf])]
            dxf, dxp = tr.x[rf] - x0, x0 - tr.x[rp]
            known = min(lanes) >= 0
            mdx = cfg.min_lane_change_dx
            ch_f = (lanes[2] != lanes[1] and abs(dxf) >= mdx) if known else abs(dxf) > cfg.lateral_threshold
            ch_p = (lanes[1] != lanes[0] and abs(dxp) >= mdx) if known else abs(dxp) > cfg.lateral_threshold
            sign = lambda d: 1 if d < 0 else (2 if d > 0 else 0)  # noqa: E731
            lat = sign(dxf) if ch_f else (sign(dxp) if ch_p else 0)
            # longitudinal
            rh, re = slots[g - H + 1], slots[g + F]
            vp = np.hypot(x0 - tr.x[rh], y0 - tr.y[rh]) / ((H - 1) * cfg.dt)
            vf = np.hypot(tr.x[re] - x0, tr.y[re] - y0) / (F * cfg.dt)
            lon = 0
            if max(vp, vf) >= cfg.min_speed:
                ratio = vf / vp if vp > 0 else np.inf
                lon = 1 if ratio < cfg.brake_ratio else (2 if ratio > cfg.accel_ratio else 0)
            out.append(dict(t0=tr.t[r0], tid=tid, nodes=nodes + [-1] * (K + 1 - len(nodes)),
                            shed=max(len(cands) - K, 0), hist=hist, mask=mask, fut=fut, lat=lat, lon=lon))
    out.sort(key=lambda d: (round(d["t0"], 6), d["tid"]))
    return out, drops


def random_scene(seed=0, n=40, seconds=30.0, hz=10):
    rng = np.random.default_rng(seed)
    parts = []
    for i in range(n):
        start = round(rng.uniform(0, seconds / 2) * hz) / hz   # one frame clock, as in highD
        t = start + np.arange(int(rng.uniform(6.0, seconds - start) * hz)) / hz
        keep = rng.random(t.shape) > 0.01                    # occasional missing frames
        t = t[keep]
        v = rng.uniform(5, 25)
        acc = rng.choice([0.0, -2.0, 2.0])
        y = rng.uniform(-20, 100) + v * (t - t[0]) + 0.5 * acc * np.clip(t - t[0] - 4, 0, None) ** 2
        lane0 = int(rng.integers(1, 6))
        x = 1.85 + 3.7 * (lane0 - 1) + rng.normal(0, 0.05, t.shape)
        lane = np.full(t.shape, lane0)
        if rng.random() < 0.4:                               # a lane change somewhere
            tc = rng.uniform(t[0], t[-1])
            d = rng.choice([-1, 1])
            x = x + d * 3.7 * np.clip(t - tc, 0, 1)
            lane = np.where(t < tc + 0.5, lane0, lane0 + d)
        if rng.random() < 0.3:
            lane = np.full(t.shape, -1)
        p = track(100 + i, t, x, y, lane=lane.astype(np.int16), vx=rng.normal(0, .1, t.shape), vy=v)
        p["ax"] = rng.normal(0, 1, t.shape)
        p["ay"] = rng.normal(0, 1, t.shape)
        parts.append(p)
    return build(parts)


@pytest.mark.parametrize("cfg,hz", [
    (WindowConfig(split_by="train"), 10),
    (WindowConfig(max_neighbors=3, stride=2, split_by="train"), 10),
    (WindowConfig(max_neighbors=5, stride=3, region_along=15.0, region_lateral=4.0, split_by="train"), 25),
])
def test_matches_slow_reference(cfg, hz):
    tr = random_scene(hz=hz)
    w = make_windows(tr, cfg, progress=False)
    ref, drops = reference_windows(tr, cfg)
    assert len(w) == len(ref) > 100
    assert w.drops == drops and drops[DROP_GAP_HIST] > 0
    assert np.array_equal(w.node_ids[:, 0], [d["tid"] for d in ref])
    assert np.allclose(w.t0, [d["t0"] for d in ref])
    assert np.array_equal(w.node_ids, np.array([d["nodes"] for d in ref]))
    assert np.array_equal(w.n_shed, [d["shed"] for d in ref])
    assert np.array_equal(w.hist_mask, np.array([d["mask"] for d in ref]))
    assert np.allclose(w.hist, np.array([d["hist"] for d in ref]), atol=1e-4)
    assert np.allclose(w.fut, np.array([d["fut"] for d in ref]), atol=1e-4)
    assert np.array_equal(w.lat, [d["lat"] for d in ref])
    assert np.array_equal(w.lon, [d["lon"] for d in ref])
    assert len(set(w.maneuver.tolist())) >= 4
    if cfg.max_neighbors == 3:
        assert w.n_shed.max() > 0
    assert (w.lat > 0).any() and (w.lon > 0).any()


# --------------------------------------------------------------------------------------
# containers
def test_save_load_take_concat(tmp_path):
    w = make_windows(random_scene(1, n=15), CFG, progress=False)
    p = save_windows(tmp_path / "w.npz", w)
    back = load_windows(p)
    for k, v in w.arrays().items():
        assert np.array_equal(getattr(back, k), v) and getattr(back, k).dtype == v.dtype
    assert back.sources == w.sources and back.drops == w.drops and back.counts == w.counts
    assert save_windows(tmp_path / "w2.npz", back).read_bytes() == p.read_bytes()
    half = w.take(np.arange(len(w)) % 2 == 0)
    assert len(half) == (len(w) + 1) // 2
    other = Windows(**{k: v for k, v in w.arrays().items()}, sources=("other",), drops={DROP_GAP_HIST: 2})
    both = Windows.concat([w, other])
    assert len(both) == 2 * len(w) and both.sources == ("synthetic", "other")
    assert set(both.source[len(w):].tolist()) == {1}
    assert both.drops[DROP_GAP_HIST] == w.drops[DROP_GAP_HIST] + 2


def test_bad_config_and_bad_file(tmp_path):
    with pytest.raises(ConfigError, match="time_tol"):
        WindowConfig(time_tol=0.15)
    with pytest.raises(ConfigError, match="accel_ratio"):
        WindowConfig(brake_ratio=1.3)
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    from hit.errors import DataFormatError
    with pytest.raises(DataFormatError, match="bad.npz"):
        load_windows(bad)


# --------------------------------------------------------------------------------------
# the real US-101 extract
def load_us101(path) -> Tracks:
    from hit.data.loaders import load  # noqa: PLC0415
    tracks, _report = load(path)
    return tracks


def test_us101_windows(us101_path, capsys):
    tr = load_us101(us101_path)
    w = make_windows(tr, WindowConfig(), progress=False)  # the default: split by time
    assert len(w) > 10000
    assert w.fut.shape[1:] == (25, 2) and w.hist.shape[1:] == (16, 25, 6)
    assert np.isfinite(w.fut).all() and np.isfinite(w.hist).all()
    # every future is at t0 + 0.2 k: look the target's rows up by timestamp
    key = {(int(i), int(round(t * 100))): r for r, (i, t) in enumerate(zip(tr.track_id, tr.t))}
    sample = np.random.default_rng(0).choice(len(w), 300, replace=False)
    for j in sample:
        tid = int(w.node_ids[j, 0])
        r0 = key[(tid, int(round(w.t0[j] * 100)))]
        for k in range(25):
            r = key[(tid, int(round((w.t0[j] + 0.2 * (k + 1)) * 100)))]
            assert abs(tr.t[r] - w.t0[j] - 0.2 * (k + 1)) < 0.02
            assert w.fut[j, k, 0] == pytest.approx(tr.x[r] - tr.x[r0], abs=1e-4)
            assert w.fut[j, k, 1] == pytest.approx(tr.y[r] - tr.y[r0], abs=1e-4)
    hist9 = np.bincount(w.maneuver, minlength=9)
    nb = (w.node_ids[:, 1:] >= 0).sum(1)
    with capsys.disabled():
        print(f"\nUS-101: {len(tr)} rows, {tr.n_tracks()} tracks, {len(w)} windows, drops {w.drops}, "
              f"neighbours mean {nb.mean():.2f} max {nb.max()}, shed {int(w.n_shed.sum())}, "
              f"split {np.bincount(w.split, minlength=3).tolist()}, "
              + ", ".join(f"{n}={c}" for n, c in zip(CLASS_NAMES, hist9)))
    splits = np.bincount(w.split, minlength=3) / len(w)
    assert 0.5 < splits[0] < 0.7 and 0.1 < splits[1] < 0.2 and 0.18 < splits[2] < 0.32
    assert_time_split_cannot_leak(w, WindowConfig())
    assert hist9[0] < len(w)  # not all keep-keep


def test_recordings_are_independent():
    """Two recordings with the same ids at the same places: no cross-recording neighbours,
    each recording's windows equal those it gives alone, splits seeded per recording."""
    a = random_scene(2, n=20)
    b = {**a.columns(), "source": a.source + 1}          # the same rows as recording 1, "other"
    both = Tracks(**{k: np.concatenate([v, b[k]]) for k, v in a.columns().items()},
                  sources=a.sources + ("other",)).sorted()
    w = make_windows(both, CFG, progress=False)
    wa = make_windows(a, CFG, progress=False)
    assert both.sources == ("synthetic", "other") and len(w) == 2 * len(wa)
    for src in (0, 1):
        part = w.take(w.source == src)
        assert np.array_equal(part.node_ids, wa.node_ids)
        assert np.array_equal(part.hist, wa.hist) and np.array_equal(part.lat, wa.lat)
    assert np.array_equal(w.take(w.source == 0).split, wa.split)
    assert w.counts["tracks"] == 2 * wa.counts["tracks"]


def test_non_finite_rows_become_gaps():
    t = t10(20.0)
    p = track(1, t, 0.0, 10.0 * t)
    p["x"][np.argmin(np.abs(t - 10.2))] = np.nan
    w = make_windows(build([p]), CFG, progress=False)
    assert w.counts["rows with non-finite state (treated as absent)"] == 1
    assert w.drops[DROP_GAP_HIST] == 16 and w.drops[DROP_GAP_FUT] == 25
    assert np.isfinite(w.hist).all() and np.isfinite(w.fut).all()


def test_track_off_the_grid_phase_is_counted():
    t = t10(20.0)
    tr = build([track(1, t, 0.0, t), track(2, np.arange(500) / 25.0 + 0.02, 3.0, t10(50.0)[:500])])
    w = make_windows(tr, CFG, progress=False)                # track 2's 25 Hz clock is 0.02 s off
    assert w.counts["tracks with no row on the dt grid"] == 1
    assert set(w.node_ids[:, 0].tolist()) == {1}
