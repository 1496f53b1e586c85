"""SUMO FCD loader on tiny hand-written FCD files."""
from __future__ import annotations

import gzip

import numpy as np
import pytest

from hit.data.loaders import load, load_sumo_fcd
from hit.errors import ConfigError, DataFormatError
from hit.schema import ObjectClass

HEAD = '<?xml version="1.0" encoding="UTF-8"?>\n<fcd-export>\n'
TAIL = "</fcd-export>\n"


def _veh(vid, x, y, angle, speed, typ="car", lane="E0_0", extra=""):
    return (f'        <vehicle id="{vid}" x="{x}" y="{y}" angle="{angle}" type="{typ}" speed="{speed}" '
            f'pos="0" lane="{lane}" slope="0.00"{extra}/>\n')


def _fcd(steps):
    body = "".join(f'    <timestep time="{t:.2f}">\n' + "".join(vs) + "    </timestep>\n" for t, vs in steps)
    return HEAD + body + TAIL


def test_front_bumper_to_centre_and_axes(tmp_path):
    # flow.3 drives east (angle 90) along SUMO +x in lane 0 (y = -4.8): the road runs along +x.
    # flow.10 drives north-east (angle 45) with an FCD length attribute, lane 2.
    steps = []
    for k in range(5):
        t = 0.1 * k
        steps.append((t, [
            _veh("flow.3", 100.0 + 20.0 * t, -4.8, 90.0, 20.0, extra=' acceleration="0.50"'),
            _veh("flow.10", 50.0 + 10 * t, 3.2 + 10 * t, 45.0, 10 * np.sqrt(2), typ="truck", lane="E0_2",
                 extra=' acceleration="0.00" length="10.0"'),
        ]))
    p = tmp_path / "fcd.xml"
    p.write_text(_fcd(steps))
    tracks, report = load_sumo_fcd(p, road_axis="x", lengths={"car": 5.0})
    assert tracks.sources == ("fcd",)
    assert report.track_ids == {"flow.3": 3, "flow.10": 10}
    car = tracks.track_id == 3
    # centre = front - 2.5 m along +X; ours: y = X, x = -Y
    assert np.allclose(tracks.y[car], 100.0 + 20.0 * tracks.t[car] - 2.5)
    assert np.allclose(tracks.x[car], 4.8)
    assert np.allclose(tracks.vx[car], 0.0, atol=1e-12) and np.allclose(tracks.vy[car], 20.0)
    assert np.allclose(tracks.ay[car], 0.5) and np.allclose(tracks.ax[car], 0.0, atol=1e-9)
    assert np.allclose(tracks.heading[car], np.pi / 2)
    assert np.all(tracks.lane[car] == 0) and np.all(tracks.length[car] == 5.0)
    assert np.all(tracks.cls[car] == ObjectClass.CAR)
    truck = tracks.track_id == 10
    # heading 45 deg: centre = front - 5 m * (sin 45, cos 45); ours y = X, x = -Y
    back = 5.0 / np.sqrt(2)
    assert np.allclose(tracks.y[truck], 50.0 + 10 * tracks.t[truck] - back)
    assert np.allclose(tracks.x[truck], -(3.2 + 10 * tracks.t[truck] - back))
    assert np.allclose(tracks.vy[truck], 10.0) and np.allclose(tracks.vx[truck], -10.0)  # going left
    assert np.all(tracks.lane[truck] == 2) and np.all(tracks.cls[truck] == ObjectClass.TRUCK)
    assert report.rows_skipped == 0 and not report.flagged


@pytest.mark.parametrize("axis, ours", [
    ("x", lambda X, Y: (-Y, X)), ("-x", lambda X, Y: (Y, -X)),
    ("y", lambda X, Y: (X, Y)), ("-y", lambda X, Y: (-X, -Y)),
])
def test_road_axes_are_rotations(tmp_path, axis, ours):
    # one vehicle driving along the named axis; in our frame it must drive towards +y
    angle = {"x": 90.0, "-x": 270.0, "y": 0.0, "-y": 180.0}[axis]
    d = {"x": (1, 0), "-x": (-1, 0), "y": (0, 1), "-y": (0, -1)}[axis]
    steps = [(0.1 * k, [_veh("v1", 7.0 + d[0] * 2.0 * k, 3.0 + d[1] * 2.0 * k, angle, 20.0)]) for k in range(4)]
    p = tmp_path / "axis.xml"
    p.write_text(_fcd(steps))
    tracks, report = load_sumo_fcd(p, road_axis=axis)
    X = 7.0 + d[0] * 2.0 * np.arange(4)
    Y = 3.0 + d[1] * 2.0 * np.arange(4)
    ex, ey = ours(X, Y)
    assert np.allclose(tracks.x, ex) and np.allclose(tracks.y, ey)  # front kept: no length known
    assert np.allclose(tracks.vy, 20.0) and np.allclose(tracks.vx, 0.0, atol=1e-9)
    assert report.flagged[next(iter(report.flagged))] == 4
    assert "front bumper" in next(iter(report.flagged))


def test_circle_normal_acceleration_points_to_centre(tmp_path):
    # counter-clockwise circle (a left turn) of radius 50 m at 10 m/s, 10 Hz, SUMO frame, axis "y"
    r, v = 50.0, 10.0
    steps = []
    for k in range(40):
        t = 0.1 * k
        th = v * t / r
        X, Y = r * np.cos(th), r * np.sin(th)
        hx, hy = -np.sin(th), np.cos(th)                 # unit tangent
        angle = np.degrees(np.arctan2(hx, hy)) % 360.0   # clockwise from north
        steps.append((t, [_veh("v0", f"{X:.6f}", f"{Y:.6f}", f"{angle:.6f}", v, extra=' acceleration="0"')]))
    p = tmp_path / "circle.xml"
    p.write_text(_fcd(steps))
    tracks, _ = load_sumo_fcd(p, road_axis="y")
    inner = slice(2, -2)
    a_n = np.hypot(tracks.ax, tracks.ay)[inner]
    assert np.allclose(a_n, v * v / r, rtol=1e-3)
    # direction: towards the centre (origin)
    to_c = -np.stack([tracks.x, tracks.y])[:, inner]
    a = np.stack([tracks.ax, tracks.ay])[:, inner]
    assert np.all(np.sum(a * to_c, axis=0) > 0.99 * np.hypot(*a) * np.hypot(*to_c))


def test_ids_lanes_classes_and_gz(tmp_path):
    # ids whose numeric suffixes collide: first appearance order; internal lane ':J0_0_1' -> 1
    steps = [(0.0, [_veh("a.1", 0, 0, 90, 1.0, typ="truck_heavy", lane=":J0_0_1"),
                    _veh("b.1", 5, 0, 90, 1.0, typ="moto", lane="E1_3")]),
             (0.1, [_veh("b.1", 5.1, 0, 90, 1.0, typ="moto", lane="E1_3"),
                    _veh("c", 9, 0, 90, 1.0, typ="vt0", lane="E1_0")])]
    p = tmp_path / "ids.xml.gz"
    with gzip.open(p, "wt") as f:
        f.write(_fcd(steps))
    tracks, report = load(p, classes={"vt0": ObjectClass.BICYCLE})
    assert tracks.sources == ("ids",)
    assert report.track_ids == {"a.1": 0, "b.1": 1, "c": 2}
    lane = {int(i): int(tracks.lane[tracks.track_id == i][0]) for i in (0, 1, 2)}
    assert lane == {0: 1, 1: 3, 2: 0}
    cls = {int(i): int(tracks.cls[tracks.track_id == i][0]) for i in (0, 1, 2)}
    assert cls == {0: ObjectClass.TRUCK, 1: ObjectClass.MOTORCYCLE, 2: ObjectClass.BICYCLE}


def test_content_problems_counted(tmp_path):
    steps = [
        (0.0, [_veh("veh1", 0.0, 0, 90, 10.0), _veh("veh2", 20.0, 0, 90, 10.0)]),
        (0.1, [_veh("veh1", 1.0, 0, 90, 10.0), _veh("veh2", "nan", 0, 90, 10.0)]),
        (0.1, [_veh("veh1", 1.0, 0, 90, 10.0)]),                  # the same timestep again: duplicate
        (0.2, [_veh("veh1", 2.0, 0, 90, 10.0), '        <person id="p0" x="1" y="2" angle="0" speed="1"/>\n']),
        (0.05, [_veh("veh1", 0.5, 0, 90, 10.0)]),                 # time goes back: out of order
    ]
    p = tmp_path / "messy.xml"
    text = _fcd(steps)
    p.write_text(text)
    lines = text.splitlines()
    tracks, report = load_sumo_fcd(p, lengths={"car": 4.0})
    assert report.skipped == {
        "missing or NaN value in column 'x'": 1,
        "duplicate (vehicle id, time)": 1,
        "out of order (time goes back within the track)": 1,
        "<person> element (not a vehicle)": 1,
    }
    assert report.examples["missing or NaN value in column 'x'"] == next(
        i + 1 for i, s in enumerate(lines) if 'x="nan"' in s)
    assert report.examples["duplicate (vehicle id, time)"] == 12
    person_line = next(i + 1 for i, s in enumerate(lines) if "person" in s)
    assert report.examples["<person> element (not a vehicle)"] == person_line
    assert report.examples["out of order (time goes back within the track)"] == len(lines) - 2
    assert report.rows_read == 8 and report.rows_kept == len(tracks) == 4  # the <person> counts as read
    assert tracks.t[tracks.track_id == 1].tolist() == [0.0, 0.1, 0.2]


def test_bad_files_are_fatal_with_line(tmp_path):
    good = _fcd([(0.1 * k, [_veh("v", k, 0, 90, 10.0)]) for k in range(5)])
    lines = good.splitlines(keepends=True)
    trunc = tmp_path / "trunc.xml"
    trunc.write_text("".join(lines[:9]) + lines[9][:30])  # cut inside a <vehicle> tag on line 10
    with pytest.raises(DataFormatError) as err:
        load(trunc)
    assert err.value.line == 10 and "truncated" in err.value.reason
    bad = tmp_path / "bad.xml"
    bad.write_text(good.replace('x="3"', 'x="3,5"'))
    with pytest.raises(DataFormatError) as err:
        load(bad)
    assert err.value.column == "x" and "'3,5'" in err.value.reason
    assert err.value.line == next(i + 1 for i, s in enumerate(lines) if 'x="3"' in s)
    missing = tmp_path / "missing.xml"
    missing.write_text(good.replace(' angle="90"', "", 1))
    with pytest.raises(DataFormatError) as err:
        load(missing)
    assert err.value.column == "angle" and err.value.line == 4
    other = tmp_path / "other.xml"
    other.write_text('<?xml version="1.0"?>\n<routes>\n</routes>\n')
    with pytest.raises(DataFormatError) as err:
        load(other)
    assert "fcd-export" in err.value.reason and err.value.line == 2
    gz = tmp_path / "broken.xml.gz"
    gz.write_bytes(gzip.compress(good.encode())[:-20])
    with pytest.raises(DataFormatError):
        load(gz)
    with pytest.raises(ConfigError):
        load_sumo_fcd(trunc, road_axis="z")


# -- bad_lines: "skip" (lossless replays) and "strict" -------------------------------------------
def test_skip_mode_lists_each_bad_record_and_keeps_the_rest(tmp_path):
    from hit.data.loaders import sumo_fcd

    steps = [(0.1 * k, [_veh("veh1", 1.0 * k, 0, 90, 10.0), _veh("veh2", 20.0 + k, 0, 90, 10.0)]) for k in range(6)]
    text = _fcd(steps)
    lines = text.splitlines(keepends=True)
    veh2 = [i for i, s in enumerate(lines) if 'id="veh2"' in s]
    lines[veh2[1]] = lines[veh2[1]].replace(' speed="10.0"', "")                 # lacks speed
    lines[veh2[2]] = lines[veh2[2]].replace('x="22.0"', 'x="2,2"')               # not a number
    lines[veh2[3]] = lines[veh2[3]].replace('y="0"', 'y="nan"')                   # NaN
    ts = [i for i, s in enumerate(lines) if "<timestep" in s]
    lines[ts[5]] = lines[ts[5]].replace('time="0.50"', 'time="0.5s"')             # its 2 vehicles lose their time
    lines.insert(2, _veh("veh3", 0, 0, 90, 1.0))                                   # before any <timestep>
    p = tmp_path / "bad.xml"
    p.write_text("".join(lines))
    with pytest.raises(DataFormatError) as err:
        load(p)
    assert err.value.line == 3 and "outside a <timestep>" in err.value.reason
    tracks, report = load(p, bad_lines="skip")
    expect = {3: sumo_fcd.OUTSIDE_TIMESTEP, veh2[1] + 2: sumo_fcd.lacks_attribute("speed"),
              veh2[2] + 2: sumo_fcd.NOT_A_NUMBER, veh2[3] + 2: "missing or NaN value in column 'y'",
              ts[5] + 3: sumo_fcd.TIMESTEP_TIME, ts[5] + 4: sumo_fcd.TIMESTEP_TIME}
    assert [(n, r) for n, r, _ in report.malformed] == sorted(expect.items())
    assert report.skipped == {r: list(expect.values()).count(r) for r in expect.values()}
    assert "time '0.5s'" in dict((n, d) for n, _, d in report.malformed)[ts[5] + 3]
    assert report.rows_read == 13 and report.rows_kept == len(tracks) == 7
    assert tracks.t[tracks.track_id == 1].tolist() == pytest.approx([0.0, 0.1, 0.2, 0.3, 0.4])
    assert tracks.t[tracks.track_id == 2].tolist() == pytest.approx([0.0, 0.4])
    with pytest.raises(DataFormatError) as err:
        load(p, bad_lines="strict")
    assert err.value.line == 3 and err.value.reason.startswith(sumo_fcd.OUTSIDE_TIMESTEP)


def test_clean_file_loads_identically_in_every_mode(tmp_path):
    steps = [(0.1 * k, [_veh(f"flow.{v}", 5.0 * v + k, -1.6 * v, 90, 10.0, extra=' acceleration="0.1"')
                        for v in range(5)]) for k in range(30)]
    p = tmp_path / "clean.xml.gz"
    with gzip.open(p, "wt") as f:
        f.write(_fcd(steps))
    tracks, report = load(p)
    for mode in ("skip", "strict"):
        t2, r2 = load(p, bad_lines=mode)
        assert r2.summary() == report.summary() and not r2.malformed
        assert t2 == tracks
