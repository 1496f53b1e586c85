"""hit-edge sim: determinism, labels, aggressiveness, layouts, lane changes, 10 Hz time, FCD conversion.

Scenes here are short (1 recorded minute after a 30-60 s warm-up); the 10-minute speed
target lives in benchmarks/test_sim_speed.py.
"""
from __future__ import annotations

import csv
import gzip
import math
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from hit.cli import main as cli_main
from hit.data.store import load_tracks
from hit.errors import ConfigError, SimulationError
from hit.schema import ObjectClass
from hit.sim import drivers as drv
from hit.sim.generate import count_lane_changes, generate_scene
from hit.sim.network import LANE_WIDTH, NetworkConfig, get_layout
from hit.sim.runner import _run_with_progress, sumo_binary
from hit.sim.scenario import SceneConfig

FILES = ("tracks.npz", "drivers.csv", "scene.json")


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    """us101 seed 3 (via the CLI, FCD kept), seed 3 again, seed 4; lanedrop seed 3."""
    root = tmp_path_factory.mktemp("sim")
    rc = cli_main(["sim", "--minutes", "1", "--seed", "3", "--out", str(root / "a"), "--keep-fcd", "--no-progress"])
    assert rc == 0
    generate_scene(SceneConfig(minutes=1.0, seed=3), root / "b", progress=False)
    generate_scene(SceneConfig(minutes=1, seed=4), root / "c", progress=False)
    generate_scene(SceneConfig(layout="lanedrop", minutes=1, seed=3), root / "ld", progress=False)
    return root


def _drivers(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_same_seed_gives_identical_bytes(scenes):
    for name in FILES:
        assert (scenes / "a" / name).read_bytes() == (scenes / "b" / name).read_bytes(), name


def test_different_seed_gives_different_output(scenes):
    for name in FILES:
        assert (scenes / "a" / name).read_bytes() != (scenes / "c" / name).read_bytes(), name


@pytest.mark.parametrize("scene", ["a", "ld"])
def test_every_track_has_a_driver_label_and_score(scenes, scene):
    tracks = load_tracks(scenes / scene / "tracks.npz")
    rows = _drivers(scenes / scene / "drivers.csv")
    by_id = {int(r["track_id"]): r for r in rows}
    ids, counts = np.unique(tracks.track_id, return_counts=True)
    assert len(ids) > 20
    for tid, n in zip(ids.tolist(), counts.tolist()):
        r = by_id[tid]  # KeyError = a track without a label
        assert r["label"] in drv.DRIVER_TYPES
        assert int(r["observed_rows"]) == n
        assert int(r["sumo_id"][1:]) == tid
    assert sum(int(r["observed_rows"]) for r in rows) == len(tracks)
    for r in rows:
        a = float(r["aggressiveness"])
        assert 0.0 <= a <= 1.0
        # the stored score is the documented formula applied to the stored parameters
        assert a == pytest.approx(drv.aggressiveness({k: float(r[k]) for k in drv.AGGRESSIVENESS_WEIGHTS}), abs=2e-4)
    # class in tracks agrees with drivers.csv
    cls = dict(zip(tracks.track_id.tolist(), tracks.cls.tolist()))
    for tid in ids.tolist():
        want = ObjectClass.TRUCK if by_id[tid]["vehicle_class"] == "truck" else ObjectClass.CAR
        assert cls[tid] == int(want)


def test_aggressiveness_orders_hand_made_driver_sets():
    calm = dict(accel=0.9, decel=1.8, tau=2.0, minGap=3.2, speedFactor=0.9, lcAssertive=0.6,
                lcSpeedGain=0.4, lcCooperative=1.0, lcKeepRight=1.8)
    aggressive = dict(accel=2.6, decel=3.8, tau=0.7, minGap=1.4, speedFactor=1.2, lcAssertive=2.2,
                      lcSpeedGain=2.5, lcCooperative=0.3, lcKeepRight=0.3)
    a_calm, a_aggr = drv.aggressiveness(calm), drv.aggressiveness(aggressive)
    assert 0.0 <= a_calm < 0.25 < 0.7 < a_aggr <= 1.0
    # the extremes of every bound map to exactly 0 and 1
    lo = {k: drv.PARAMETERS[k][0 if s > 0 else 1] for k, (_, s) in drv.AGGRESSIVENESS_WEIGHTS.items()}
    hi = {k: drv.PARAMETERS[k][1 if s > 0 else 0] for k, (_, s) in drv.AGGRESSIVENESS_WEIGHTS.items()}
    assert drv.aggressiveness(lo) == pytest.approx(0.0) and drv.aggressiveness(hi) == pytest.approx(1.0)
    # each parameter moves the score in its documented direction (from the middle of all bounds)
    mid = {k: sum(drv.PARAMETERS[k][:2]) / 2 for k in drv.AGGRESSIVENESS_WEIGHTS}
    for k, (w, s) in drv.AGGRESSIVENESS_WEIGHTS.items():
        bumped = dict(mid, **{k: mid[k] + 0.1})
        assert np.sign(drv.aggressiveness(bumped) - drv.aggressiveness(mid)) == s, k
    with pytest.raises(ConfigError):
        drv.aggressiveness({"accel": 1.0})


def test_driver_draws_follow_the_documented_mixture():
    rng = np.random.default_rng(0)
    cfg = drv.DriverConfig()
    ds = [drv.draw_driver(rng, cfg) for _ in range(3000)]
    labels = np.array([d.label for d in ds])
    for name, w in zip(drv.DRIVER_TYPES, cfg.type_weights):
        assert abs(np.mean(labels == name) - w) < 0.03, name
    assert abs(np.mean([d.is_truck for d in ds]) - cfg.truck_share) < 0.015
    cars = [d for d in ds if not d.is_truck]
    means = [np.mean([d.aggressiveness for d in cars if d.label == n]) for n in drv.DRIVER_TYPES]
    assert means[0] < means[1] < means[2]
    for d in ds:
        for k, (lo, hi, _) in drv.PARAMETERS.items():
            assert lo * (0.5 if d.is_truck else 1.0) <= d.params[k] <= hi, k
    with pytest.raises(ConfigError):
        drv.DriverConfig(type_weights=(0.5, 0.5, 0.5))


def test_lanedrop_has_three_then_two_lanes(scenes):
    tr = load_tracks(scenes / "ld" / "tracks.npz")
    drop = NetworkConfig().drop_at
    before = set(np.unique(tr.lane[tr.y < drop - 10]).tolist())
    after = set(np.unique(tr.lane[tr.y > drop + 10]).tolist())
    assert before == {0, 1, 2}
    assert after == {0, 1}
    scene = (scenes / "ld" / "scene.json").read_text()
    assert '"layout": "lanedrop"' in scene


def test_us101_vehicles_change_lanes_merge_and_brake(scenes):
    tr = load_tracks(scenes / "a" / "tracks.npz")
    assert set(np.unique(tr.lane).tolist()) == set(range(get_layout("us101").n_lanes_max))
    n_lc = count_lane_changes(tr)
    assert n_lc > 20
    # on-ramp vehicles enter on the auxiliary lane (5) and some merge left into the mainline
    rows = _drivers(scenes / "a" / "drivers.csv")
    entering = {int(r["track_id"]) for r in rows if r["route"] == "enter"}
    merged = 0
    for _, tid, sl in tr.track_slices():
        if tid in entering and tr.lane[sl][0] == 5 and tr.lane[sl].min() <= 4:
            merged += 1
    assert merged > 0
    # lane changes are continuous lateral motion (lanechange.duration), not 3.7 m jumps
    same = np.diff(tr.track_id) == 0
    assert np.abs(np.diff(tr.x)[same]).max() < 0.5 * LANE_WIDTH
    # vehicles interact: someone brakes harder than 1.5 m/s^2 along the road
    assert (tr.ay < -1.5).any()


def test_drawn_parameters_reach_sumo_aggressive_cars_drive_faster(scenes):
    """Per-vehicle vTypes take effect: aggressive cars (higher speedFactor, shorter tau) are faster."""
    tr = load_tracks(scenes / "a" / "tracks.npz")
    rows = {int(r["track_id"]): r for r in _drivers(scenes / "a" / "drivers.csv")}
    speed = np.hypot(tr.vx, tr.vy)
    by_label: dict[str, list[float]] = {n: [] for n in drv.DRIVER_TYPES}
    for _, tid, sl in tr.track_slices():
        if rows[tid]["vehicle_class"] == "car" and sl.stop - sl.start >= 50:
            by_label[rows[tid]["label"]].append(float(speed[sl].mean()))
    assert min(len(v) for v in by_label.values()) >= 5
    assert np.mean(by_label["aggressive"]) > np.mean(by_label["calm"]) + 1.0


@pytest.mark.parametrize("scene", ["a", "ld"])
def test_timestamps_are_exact_10hz(scenes, scene):
    tr = load_tracks(scenes / scene / "tracks.npz")
    tenths = np.round(tr.t * 10.0)
    assert np.array_equal(tr.t, tenths / 10.0)  # each t is exactly the float of k / 10
    same = np.diff(tr.track_id) == 0
    assert np.all(np.diff(tenths)[same] == 1.0)  # consecutive rows of a track are 0.1 s apart, no gaps
    assert tr.t.min() >= SceneConfig().warmup_s
    assert np.all(np.diff(np.unique(tenths)) == 1.0)


def test_tracks_match_a_plain_reference_conversion_of_the_fcd(scenes):
    """Slow, obvious re-derivation from the kept FCD: centre, frame, heading, velocity, lane."""
    tr = load_tracks(scenes / "a" / "tracks.npz")
    length = {r["sumo_id"]: float(r["length_m"]) for r in _drivers(scenes / "a" / "drivers.csv")}
    ref = {}
    with gzip.open(scenes / "a" / "fcd.xml.gz") as f:
        t = None
        for _, el in ET.iterparse(f, events=("start",)):
            if el.tag == "timestep":
                t = round(float(el.get("time")) * 10) / 10
            elif el.tag == "vehicle":
                a = math.radians(float(el.get("angle")))
                half = length[el.get("id")] / 2
                cx, cy = float(el.get("x")) - half * math.sin(a), float(el.get("y")) - half * math.cos(a)
                ref[(int(el.get("id")[1:]), t)] = (-cy, cx, float(el.get("speed")), a)
    kept = 0
    for i in range(0, len(tr), 97):  # a sample of rows
        x, y, v, a = ref[(int(tr.track_id[i]), float(tr.t[i]))]
        assert tr.x[i] == pytest.approx(x, abs=1e-9) and tr.y[i] == pytest.approx(y, abs=1e-9)
        ux, uy = -math.cos(a), math.sin(a)  # heading unit in our frame
        assert tr.vx[i] == pytest.approx(v * ux, abs=1e-9) and tr.vy[i] == pytest.approx(v * uy, abs=1e-9)
        assert tr.heading[i] == pytest.approx(math.atan2(uy, ux), abs=1e-9)
        assert tr.lane[i] == math.floor(x / LANE_WIDTH)
        assert 0.0 <= tr.y[i] <= 640.0
        kept += 1
    assert kept > 100
    # every FCD row of the recorded window whose centre is inside the section is in the tracks
    want = sum(1 for (_, t), (x, y, _, _) in ref.items() if t >= 60.0 and 0.0 <= y <= 640.0)
    assert want == len(tr)


def test_sumo_failure_raises_simulation_error_with_stderr(tmp_path):
    cmd = [sumo_binary("sumo"), "--net-file", str(tmp_path / "missing.net.xml")]
    with pytest.raises(SimulationError) as exc:
        _run_with_progress(cmd, 1.0, tmp_path / "err.txt", False, "test")
    assert "missing.net.xml" in str(exc.value) and "exit code" in str(exc.value)


def test_bad_scene_config_is_rejected():
    with pytest.raises(ConfigError):
        SceneConfig(minutes=0)
    with pytest.raises(ConfigError):
        SceneConfig(step_length=0.2)
    with pytest.raises(ConfigError):
        get_layout("no-such-road")
