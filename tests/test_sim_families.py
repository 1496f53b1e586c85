"""hit-edge sim --family: the seeded draw, the bend transform and its inverse, the four
families built by netconvert and simulated, scene.json records, source names.

Scenes here are short (1 recorded minute after a 20 s warm-up).
"""
from __future__ import annotations

import json
import math
import xml.etree.ElementTree as ET
import zlib
from dataclasses import fields, replace
from pathlib import Path

import numpy as np
import pytest

from hit.cli import main as cli_main
from hit.data.store import load_tracks
from hit.errors import ConfigError
from hit.schema import Tracks
from hit.sim import drivers as drv
from hit.sim.bend import Bend
from hit.sim.convert import to_road_frame
from hit.sim.families import FAMILIES, FamilyParams, draw_layout_params, family_layout
from hit.sim.generate import generate_scene
from hit.sim.network import LANE_WIDTH, build_network
from hit.sim.runner import sumo_binary
from hit.sim.scenario import SceneConfig

FILES = ("tracks.npz", "drivers.csv", "scene.json")
SHORT = dict(minutes=1.0, warmup_s=20.0)


# ---------------------------------------------------------------- the bend transform

BENDS = [Bend(1 / 600, -9.25, 250.0), Bend(-1 / 600, -5.55, 250.0), Bend(1 / 2999, -3.7, 0.0),
         Bend(-1 / 1234.5, -7.4, -100.0), Bend(1 / 150, 0.0, 0.0)]


def _arc_point_by_rotation(bend: Bend, s: float, n: float) -> tuple[float, float]:
    """Reference: the point (0, n) rotated by theta = k s about the circle's centre (0, n_c + 1/k)."""
    k = bend.curvature
    cx, cy = 0.0, bend.centre_offset + 1.0 / k
    th = k * s
    rot = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    px, py = rot @ np.array([0.0 - cx, n - cy])
    return cx + px, cy + py


@pytest.mark.parametrize("bend", BENDS)
def test_bend_matches_rotating_a_vector_and_round_trips(bend):
    rng = np.random.default_rng(5)
    s = rng.uniform(-700, 1200, 400)
    if bend.radius < 400:
        s = rng.uniform(-300, 300, 400)  # half a turn of the tight test bend at most
    n = rng.uniform(-45, 0, 400)
    X, Y = bend.to_world(s, n)
    ref = np.array([_arc_point_by_rotation(bend, a, b) for a, b in zip(s, n)])
    np.testing.assert_allclose(X, ref[:, 0], atol=1e-9)
    np.testing.assert_allclose(Y, ref[:, 1], atol=1e-9)
    s2, n2 = bend.to_road(X, Y)
    np.testing.assert_allclose(s2, s, atol=1e-8)
    np.testing.assert_allclose(n2, n, atol=1e-8)
    # the reference line keeps its arc length: distance between two close points ~ ds
    x0, y0 = bend.to_world([100.0, 100.001], [bend.centre_offset] * 2)
    assert math.hypot(x0[1] - x0[0], y0[1] - y0[0]) == pytest.approx(0.001, rel=1e-6)
    # the road heading at s is the direction of the mapped reference line
    ds = 1e-4
    xa, ya = bend.to_world([300.0 - ds, 300.0 + ds], [bend.centre_offset] * 2)
    assert math.atan2(ya[1] - ya[0], xa[1] - xa[0]) == pytest.approx(float(bend.heading(300.0)), abs=1e-7)


def test_left_bend_turns_left_and_right_bend_turns_right():
    for k, side in ((1 / 800, 1.0), (-1 / 800, -1.0)):
        X, Y = Bend(k, -5.0, 0.0).to_world([0.0, 400.0], [-5.0, -5.0])
        assert X[1] > 0 and np.sign(Y[1] - Y[0]) == side  # heading +x, drifting to +y (left) or -y


def test_straight_bend_is_the_identity_bit_for_bit():
    s = np.array([-600.0, 0.1, 123.456789, 900.0])
    n = np.array([-0.3, -9.25, -22.2, 0.0])
    X, Y = Bend().to_world(s, n)
    assert np.array_equal(X, s) and np.array_equal(Y, n)
    a, b = Bend().to_road(X, Y)
    assert np.array_equal(a, s) and np.array_equal(b, n)
    tr = Tracks.from_columns(track_id=[1, 1], t=[0.0, 0.1], x=[1.85, 1.9], y=[10.0, 12.0], vx=[0.1, 0.2], vy=[20, 20])
    assert to_road_frame(tr, Bend()) is tr


def test_bend_refuses_bad_input():
    with pytest.raises(ConfigError):
        Bend(curvature=1 / 50)  # tighter than the 100 m limit
    with pytest.raises(ConfigError):
        Bend(curvature=1 / 600, centre_offset=1.0)
    with pytest.raises(ConfigError):
        Bend(curvature=1 / 600, s_ref=2000.0)  # more than half a turn from s = 0
    with pytest.raises(ConfigError):
        Bend(curvature=1 / 600).to_world([0.0], [700.0])  # beyond the centre of the circle


def _sumo_like_world(bend: Bend, t, x_road, y_road):
    """What the loader reports for a road-frame motion on a bent road: SUMO moves a vehicle's
    lane position at its speed and draws it on the lane shape, so the world velocity is the
    road-frame velocity rotated by the road heading; the acceleration is its numerical derivative."""
    vx, vy = np.gradient(x_road, t), np.gradient(y_road, t)
    th = bend.heading(y_road)
    c, s = np.cos(th), np.sin(th)
    # world (loader frame: x = -Y, y = X) is the road frame rotated by theta (counter-clockwise)
    wvx, wvy = c * vx - s * vy, s * vx + c * vy
    X, Y = bend.to_world(y_road, -x_road)
    return dict(x=-Y, y=X, vx=wvx, vy=wvy, ax=np.gradient(wvx, t), ay=np.gradient(wvy, t),
                heading=np.arctan2(wvy, wvx)), (vx, vy, np.gradient(vx, t), np.gradient(vy, t))


@pytest.mark.parametrize("k", [1 / 600, -1 / 600, 1 / 2500])
def test_to_road_frame_undoes_the_bend_for_lane_keeping_and_a_lane_change(k):
    bend = Bend(k, -7.4, 300.0)
    t = np.arange(0.0, 20.0, 0.001)
    y_road = 30.0 * t + 0.2 * t**2                     # m, accelerating 0.4 m/s^2 along the road
    x_road = 5.55 + 3.7 * np.clip((t - 5.0) / 4.0, 0, 1) ** 2 * (3 - 2 * np.clip((t - 5.0) / 4.0, 0, 1))  # lane 1 -> 2
    world, (vx, vy, ax, ay) = _sumo_like_world(bend, t, x_road, y_road)
    tr = Tracks.from_columns(track_id=np.ones(t.size, np.int64), t=t, **world)
    out = to_road_frame(tr, bend)
    inner = slice(10, -10)  # np.gradient is one-sided at the ends
    np.testing.assert_allclose(out.x, x_road, atol=1e-8)
    np.testing.assert_allclose(out.y, y_road, atol=1e-8)
    np.testing.assert_allclose(out.vx[inner], vx[inner], atol=1e-6)
    np.testing.assert_allclose(out.vy[inner], vy[inner], atol=1e-6)
    np.testing.assert_allclose(out.ax[inner], ax[inner], atol=2e-3)
    np.testing.assert_allclose(out.ay[inner], ay[inner], atol=2e-3)
    np.testing.assert_allclose(out.heading[inner], np.arctan2(vy, vx)[inner], atol=1e-7)
    # rotating the acceleration alone would leave the centripetal k v^2 (0.6-2 m/s^2 here) in ax
    lane_keeping = (t > 10.0) & (t < 19.0)
    assert np.abs(out.ax[lane_keeping]).max() < 1e-2 < abs(k) * 30.0**2


# ---------------------------------------------------------------- the draw

def test_same_seed_same_params_and_the_rng_is_the_documented_one():
    for fam in FAMILIES:
        a = draw_layout_params(fam, 17)
        np.random.seed(0)  # a global RNG must not matter
        np.random.random(10)
        assert draw_layout_params(fam, 17) == a
        assert a.family == fam and a.seed == 17
    # the stream is default_rng([seed, crc32(family)]): its first draw is the lane count
    rng = np.random.default_rng([17, zlib.crc32(b"merge")])
    assert draw_layout_params("merge", 17).n_lanes == int(rng.integers(2, 6))


def test_different_seeds_and_families_give_different_params():
    for fam in FAMILIES:
        drawn = [draw_layout_params(fam, s).as_dict() for s in range(1, 21)]
        for d in drawn:
            d.pop("seed")
        assert all(drawn[i] != drawn[j] for i in range(20) for j in range(i))
    assert draw_layout_params("weave", 3).speed_limit_kmh != draw_layout_params("merge", 3).speed_limit_kmh


def test_drawn_ranges_hold_over_many_seeds():
    seeds = range(400)
    for fam in FAMILIES:
        ps = [draw_layout_params(fam, s) for s in seeds]
        lanes = [p.n_lanes for p in ps]
        assert set(lanes) == ({3, 4, 5} if fam == "lanedrop" else {2, 3, 4, 5}), fam
        assert all(80.0 <= p.speed_limit_kmh <= 130.0 for p in ps)
        turns = [p.turn for p in ps]
        assert abs(turns.count("straight") / len(ps) - 1 / 3) < 0.08, fam
        assert turns.count("left") > 80 and turns.count("right") > 80, fam
        assert all(600.0 <= p.radius_m <= 3000.0 for p in ps if p.turn != "straight")
        assert all(p.radius_m is None and p.curvature == 0.0 for p in ps if p.turn == "straight")
        assert all(500.0 <= p.observed_length_m <= 800.0 for p in ps)
        assert all(0.0 <= p.truck_share <= 0.2 for p in ps)
        assert max(p.truck_share for p in ps) > 0.18 and min(p.truck_share for p in ps) < 0.02
        # per lane upstream; lanedrop: per lane after the drop
        flows = [p.flow_per_lane_veh_h * (p.n_lanes / (p.n_lanes - 1) if fam == "lanedrop" else 1) for p in ps]
        assert min(flows) >= 300 - 1 and max(flows) <= 2000 + 1 and min(flows) < 400 and max(flows) > 1900
        bottleneck = [p.bottleneck_speed_kmh for p in ps if p.bottleneck_speed_kmh is not None]
        assert 0.3 < len(bottleneck) / len(ps) < 0.5
        assert all(0.4 * p.speed_limit_kmh - 0.1 <= p.bottleneck_speed_kmh <= 0.75 * p.speed_limit_kmh + 0.1
                   for p in ps if p.bottleneck_speed_kmh is not None)
        w = np.array([p.type_weights for p in ps])
        assert np.allclose(w.sum(axis=1), 1.0) and (w >= 0).all()
        np.testing.assert_allclose(w.mean(axis=0), drv.DriverConfig().type_weights, atol=0.03)
        assert w.std(axis=0).min() > 0.05  # the mix varies between seeds
        for p in ps:
            L = p.observed_length_m
            if fam == "lanedrop":
                assert 0.3 * L - 0.1 <= p.drop_at_m <= 0.7 * L + 0.1 and p.aux_start_m is None
            else:
                assert 0.0 < p.aux_start_m < p.aux_end_m < L and p.drop_at_m is None
                assert 50.0 <= p.ramp_speed_kmh <= 80.0
            if fam == "merge":
                assert 120.0 - 0.2 <= p.aux_end_m - p.aux_start_m <= 350.0 + 0.2
            if fam == "diverge":
                assert 100.0 - 0.2 <= p.aux_end_m - p.aux_start_m <= 300.0 + 0.2
            if fam == "weave":
                assert p.aux_end_m - p.aux_start_m >= 250.0 - 0.2
            if fam in ("weave", "merge"):
                assert 150.0 <= p.on_ramp_length_m <= 300.0 and 100 <= p.on_ramp_flow_veh_h <= 1000
            if fam in ("weave", "diverge"):
                assert 150.0 <= p.off_ramp_length_m <= 300.0 and 0.05 <= p.exit_share <= 0.3


def test_family_params_refuse_inconsistent_fields():
    good = draw_layout_params("merge", 2)
    assert FamilyParams(**{f.name: getattr(good, f.name) for f in fields(good)}) == good
    for change in (dict(drop_at_m=100.0),                     # lanedrop's field on a merge
                   dict(aux_end_m=None),                      # merge needs it
                   dict(aux_end_m=good.observed_length_m),    # the lane must end inside the section
                   dict(turn="left", radius_m=None),
                   dict(turn="straight", radius_m=900.0),
                   dict(n_lanes=1),
                   dict(bottleneck_speed_kmh=good.speed_limit_kmh + 1),
                   dict(type_weights=(0.5, 0.5, 0.5)),
                   dict(on_ramp_length_m=2000.0)):
        with pytest.raises(ConfigError):
            replace(good, **change)
    with pytest.raises(ConfigError):
        draw_layout_params("clover", 1)
    with pytest.raises(ConfigError):
        draw_layout_params("merge", -1)


def test_scene_config_with_a_family():
    cfg = SceneConfig(family="diverge", seed=4)
    assert cfg.layout == "diverge" and replace(cfg, seed=5).layout == "diverge"
    with pytest.raises(ConfigError):
        SceneConfig(family="diverge", layout="lanedrop")
    with pytest.raises(ConfigError):
        SceneConfig(family="diverge", drivers=drv.DriverConfig(truck_share=0.1))
    with pytest.raises(ConfigError):
        SceneConfig(family="roundabout")


# ---------------------------------------------------------------- netconvert geometry

def _lane_shapes(net: Path) -> dict[str, list[tuple[float, float]]]:
    out = {}
    for _, el in ET.iterparse(net, events=("start",)):
        if el.tag == "lane":
            out[el.get("id")] = [tuple(map(float, p.split(","))) for p in el.get("shape").split()]
    return out


@pytest.mark.parametrize("family", FAMILIES)
def test_every_family_builds_and_its_lanes_lie_where_the_road_frame_says(family, tmp_path):
    """Several seeds per family through netconvert; lane centre lines of the observed edges, mapped
    back with the inverse bend, are straight lines at (lanes - i - 0.5) * LANE_WIDTH from the left."""
    nc = sumo_binary("netconvert")
    curved = 0
    for seed in range(1, 7):
        p = draw_layout_params(family, seed)
        layout = family_layout(p)
        curved += not layout.bend.straight
        shapes = _lane_shapes(build_network(layout, tmp_path / f"s{seed}", nc))
        lanes_of = {e[0]: e[3] for e in layout.edges}
        assert max(lanes_of[e] for e in layout.observed_edges) == layout.n_lanes_max
        for edge in layout.observed_edges:
            n = lanes_of[edge]
            assert sorted(k for k in shapes if k.rsplit("_", 1)[0] == edge) == [f"{edge}_{i}" for i in range(n)]
            for i in range(n):
                pts = np.array(shapes[f"{edge}_{i}"])
                s, lat = layout.bend.to_road(pts[:, 0], pts[:, 1])
                middle = (s > s.min() + 15) & (s < s.max() - 15)
                np.testing.assert_allclose(-lat[middle], (n - i - 0.5) * LANE_WIDTH, atol=0.05)
    assert curved >= 2, family


# ---------------------------------------------------------------- simulated scenes

def _curved_seed(family: str, turn: str) -> int:
    """The first seed of ``family`` turning ``turn`` with enough ramp / exit traffic for a short scene."""
    def busy(p: FamilyParams) -> bool:
        exit_flow = (p.exit_share or 0.0) * p.flow_per_lane_veh_h * p.n_lanes
        ramp = p.on_ramp_flow_veh_h or 0.0
        return {"weave": exit_flow >= 200 and ramp >= 300, "merge": ramp >= 500,
                "diverge": exit_flow >= 300 and p.bottleneck_speed_kmh is None, "lanedrop": True}[family]
    return next(s for s in range(1, 500) if draw_layout_params(family, s).turn == turn
                and busy(draw_layout_params(family, s)))


SEEDS = {"weave": _curved_seed("weave", "left"), "merge": _curved_seed("merge", "right"),
         "diverge": _curved_seed("diverge", "left"), "lanedrop": _curved_seed("lanedrop", "right")}


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    """One curved scene per family (merge via the CLI), merge again (same seed) and at another seed."""
    root = tmp_path_factory.mktemp("fam")
    for fam, seed in SEEDS.items():
        if fam == "merge":
            rc = cli_main(["sim", "--family", "merge", "--seed", str(seed), "--minutes", str(SHORT["minutes"]),
                           "--warmup", str(SHORT["warmup_s"]), "--out", str(root / fam), "--no-progress"])
            assert rc == 0
        else:
            generate_scene(SceneConfig(family=fam, seed=seed, **SHORT), root / fam, progress=False)
    generate_scene(SceneConfig(family="merge", seed=SEEDS["merge"], **SHORT), root / "merge-again", progress=False)
    generate_scene(SceneConfig(family="merge", seed=SEEDS["merge"] + 1, **SHORT), root / "merge-other", progress=False)
    return root


def _drivers(path: Path) -> dict[int, dict]:
    import csv

    with open(path, newline="") as f:
        return {int(r["track_id"]): r for r in csv.DictReader(f)}


def test_same_seed_same_bytes_other_seed_other_bytes(scenes):
    for name in FILES:
        assert (scenes / "merge" / name).read_bytes() == (scenes / "merge-again" / name).read_bytes(), name
        assert (scenes / "merge" / name).read_bytes() != (scenes / "merge-other" / name).read_bytes(), name


@pytest.mark.parametrize("family", FAMILIES)
def test_scene_json_records_family_params_and_source_name(scenes, family):
    scene = json.loads((scenes / family / "scene.json").read_text())
    seed = SEEDS[family]
    assert scene["family"] == family and scene["layout"] == family and scene["seed"] == seed
    assert scene["config"]["family"] == family
    assert scene["layout_params"] == json.loads(json.dumps(draw_layout_params(family, seed).as_dict()))
    assert scene["layout_params"]["turn"] in ("left", "right")
    p = draw_layout_params(family, seed)
    assert scene["drivers"]["type_weights"] == list(p.type_weights)
    assert scene["drivers"]["truck_share"] == p.truck_share
    tr = load_tracks(scenes / family / "tracks.npz")
    assert tr.sources == (f"sumo-{family}-seed{seed}",)
    assert "arc" in scene["frame"]


@pytest.mark.parametrize("family", FAMILIES)
def test_curved_scene_stays_in_the_road_frame(scenes, family):
    p = draw_layout_params(family, SEEDS[family])
    layout = family_layout(p)
    tr = load_tracks(scenes / family / "tracks.npz")
    assert len(tr) > 500
    assert tr.lane.min() >= 0 and tr.lane.max() < layout.n_lanes_max
    assert tr.x.min() > 0.0 and tr.x.max() < layout.n_lanes_max * LANE_WIDTH
    assert tr.y.min() >= 0.0 and tr.y.max() <= p.observed_length_m
    assert np.array_equal(tr.lane, np.floor(tr.x / LANE_WIDTH).astype(np.int16))
    # lateral motion is continuous: no jumps at junctions, ramp joins or lane changes
    same = np.diff(tr.track_id) == 0
    assert np.abs(np.diff(tr.x)[same]).max() < 0.5 * LANE_WIDTH
    # lane-keeping rows sit on lane centres and drive along +y, and dy/dt matches vy
    keep = np.abs(tr.vx) < 0.01
    centre = (np.floor(tr.x / LANE_WIDTH) + 0.5) * LANE_WIDTH
    assert np.median(np.abs(tr.x[keep] - centre[keep])) < 0.02
    moving = same & keep[1:] & keep[:-1] & (tr.vy[1:] > 5.0)
    ratio = np.diff(tr.y)[moving] / 0.1 / (0.5 * (tr.vy[1:] + tr.vy[:-1])[moving])
    assert abs(np.median(ratio) - 1.0) < 0.005
    # no centripetal offset in the lateral acceleration of lane-keeping vehicles (k v^2 >= 0.1 m/s^2 here)
    assert abs(np.mean(tr.ax[keep & (tr.vy > 15)])) < 0.03 < abs(p.curvature) * 15.0**2 / 2


def test_forced_lane_changes_happen(scenes):
    # merge: on-ramp vehicles start on the acceleration lane (index n) and all leave it before it ends
    p = draw_layout_params("merge", SEEDS["merge"])
    tr = load_tracks(scenes / "merge" / "tracks.npz")
    rows = _drivers(scenes / "merge" / "drivers.csv")
    merged = 0
    for _, tid, sl in tr.track_slices():
        if rows[tid]["route"] == "enter" and tr.lane[sl][0] == p.n_lanes:
            merged += tr.lane[sl].min() < p.n_lanes
    assert merged >= 3
    assert not np.any((tr.lane == p.n_lanes) & (tr.y > p.aux_end_m + 1.0))
    # weave: ramp vehicles change left, exiting vehicles change right into the aux lane
    p = draw_layout_params("weave", SEEDS["weave"])
    tr = load_tracks(scenes / "weave" / "tracks.npz")
    rows = _drivers(scenes / "weave" / "drivers.csv")
    left = right = 0
    for _, tid, sl in tr.track_slices():
        lane = tr.lane[sl]
        if rows[tid]["route"] == "enter" and lane[0] == p.n_lanes:
            left += lane.min() < p.n_lanes
        if rows[tid]["route"] == "exit" and lane[0] < p.n_lanes:
            right += lane.max() == p.n_lanes
    assert left >= 1 and right >= 1
    # diverge: exiting vehicles reach the deceleration lane
    p = draw_layout_params("diverge", SEEDS["diverge"])
    tr = load_tracks(scenes / "diverge" / "tracks.npz")
    rows = _drivers(scenes / "diverge" / "drivers.csv")
    exits = [tr.lane[sl].max() == p.n_lanes for _, tid, sl in tr.track_slices()
             if rows[tid]["route"] == "exit" and tr.y[sl].max() > p.aux_end_m - 5.0]
    assert len(exits) >= 3 and all(exits)
    starts = np.r_[True, np.diff(tr.track_id) != 0]
    assert not np.any(starts & (tr.lane == p.n_lanes))  # nothing leads into it: everyone changes in
    # lanedrop: n lanes before the drop, n-1 after
    p = draw_layout_params("lanedrop", SEEDS["lanedrop"])
    tr = load_tracks(scenes / "lanedrop" / "tracks.npz")
    assert set(np.unique(tr.lane[tr.y < p.drop_at_m - 20]).tolist()) == set(range(p.n_lanes))
    assert set(np.unique(tr.lane[tr.y > p.drop_at_m + 20]).tolist()) == set(range(p.n_lanes - 1))


def test_cli_refuses_family_with_layout_or_truck_share(tmp_path, capsys):
    with pytest.raises(SystemExit):
        cli_main(["sim", "--family", "merge", "--layout", "us101", "--out", str(tmp_path)])
    assert cli_main(["sim", "--family", "merge", "--truck-share", "0.1", "--out", str(tmp_path)]) == 1
    assert "truck" in capsys.readouterr().err
