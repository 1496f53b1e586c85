"""NGSIM loaders on the shipped recordings (as shipped, ``.csv.gz``, and as plain CSV) and on small
hand-written native files."""
from __future__ import annotations

import csv
import gzip
from collections import Counter

import numpy as np
import pytest

from hit.data.loaders import load, load_ngsim_native, load_ngsim_us101_extract
from hit.errors import ConfigError, DataFormatError
from hit.schema import ObjectClass

FT = 0.3048
NATIVE_HEADER = ("Vehicle_ID,Frame_ID,Total_Frames,Global_Time,Local_X,Local_Y,Global_X,Global_Y,v_length,"
                 "v_Width,v_Class,v_Vel,v_Acc,Lane_ID,O_Zone,D_Zone,Int_ID,Section_ID,Direction,Movement,"
                 "Preceding,Following,Space_Headway,Time_Headway,Location")


@pytest.fixture(scope="module")
def us101(us101_path):
    return load_ngsim_us101_extract(us101_path)


def _csv_rows(path):
    """The rows as dicts, read by the csv module (an independent reference)."""
    opener = gzip.open if str(path).endswith(".gz") else open
    with opener(path, "rt", newline="") as f:
        return list(csv.DictReader(f))


def test_us101_extract_counts(us101, us101_path):
    tracks, report = us101
    assert tracks.n_tracks() == 240
    assert len(tracks) == 112_603
    assert report.rows_read == 112_603 and report.rows_kept == 112_603
    assert report.rows_skipped == 0, report.summary()
    assert report.split_tracks == 0
    # independent reference: the csv module
    rows = _csv_rows(us101_path)
    assert sorted({int(r["Vehicle_ID"]) for r in rows}) == tracks.track_ids().tolist()
    assert tracks.sources == ("us101-0750-extract",)


def test_us101_extract_values(us101, us101_path):
    tracks, _ = us101
    rows = _csv_rows(us101_path)
    for r in (rows[0], rows[5000], rows[-1]):
        vid, t = int(r["Vehicle_ID"]), int(r["Global_Time"]) / 1000.0
        i = np.nonzero((tracks.track_id == vid) & (tracks.t == t))[0]
        assert i.size == 1
        i = int(i[0])
        assert tracks.x[i] == float(r["local_x(m)"]) and tracks.y[i] == float(r["local_y(m)"])
        assert np.hypot(tracks.vx[i], tracks.vy[i]) == pytest.approx(float(r["v_Vel(m)"]), abs=1e-9)
        along = tracks.ax[i] * np.cos(tracks.heading[i]) + tracks.ay[i] * np.sin(tracks.heading[i])
        assert along == pytest.approx(float(r["v_Acc(m)"]), abs=1e-9)
        assert tracks.lane[i] == -1 and np.isnan(tracks.length[i]) and tracks.cls[i] == ObjectClass.UNKNOWN
    # sorted by (track, t); 10 Hz everywhere; driving towards +y
    same = np.diff(tracks.track_id) == 0
    assert np.all(np.diff(tracks.track_id) >= 0) and np.all(np.diff(tracks.t)[same] > 0)
    assert np.allclose(np.diff(tracks.t)[same], 0.1, atol=1e-6)
    assert np.median(tracks.vy) > 5 and np.median(np.abs(tracks.vx)) < 0.5


def test_peachtree_known_row_converts_exactly(peachtree_path):
    # line 5 of the file, by hand:
    # 352,3377,1156,1163368000,-4.178999999999999,11.177,...,15.0,6.5,2,33.96,10.82,1,...
    with open(peachtree_path) as f:
        line5 = f.read().splitlines()[4].split(",")
    assert line5[:6] == ["352", "3377", "1156", "1163368000", "-4.178999999999999", "11.177"]
    assert line5[8:14] == ["15.0", "6.5", "2", "33.96", "10.82", "1"]
    tracks, report = load_ngsim_native(peachtree_path, position="front")
    # scaled clock: start_s = 1163368000 - 100 * 3377 = 1163030300 s; t = start_s + 337.7 s
    i = np.nonzero((tracks.track_id == 352) & (tracks.t == 1163030637.7))[0]
    assert i.size == 1
    i = int(i[0])
    assert tracks.x[i] == -4.178999999999999 * 0.3048
    assert tracks.y[i] == 11.177 * 0.3048
    assert tracks.length[i] == 15.0 * 0.3048 == pytest.approx(4.572, abs=1e-12)
    assert tracks.width[i] == 6.5 * 0.3048 == pytest.approx(1.9812, abs=1e-12)
    assert np.hypot(tracks.vx[i], tracks.vy[i]) == pytest.approx(33.96 * 0.3048, rel=1e-12)
    u = np.array([np.cos(tracks.heading[i]), np.sin(tracks.heading[i])])
    assert tracks.ax[i] * u[0] + tracks.ay[i] * u[1] == pytest.approx(10.82 * 0.3048, rel=1e-12)
    assert tracks.cls[i] == ObjectClass.CAR and tracks.lane[i] == 1
    assert tracks.vy[i] < 0  # Direction 4, southbound: towards -y in Peachtree's frame
    # default: centre = front - length/2 along the direction of travel
    centre, _ = load_ngsim_native(peachtree_path)
    j = int(np.nonzero((centre.track_id == 352) & (centre.t == 1163030637.7))[0][0])
    front = np.array([tracks.x[i], tracks.y[i]])
    assert np.allclose(np.array([centre.x[j], centre.y[j]]), front - 0.5 * 4.572 * u, atol=1e-12)
    assert any("scaled form" in n for n in report.notes)


def test_peachtree_reused_ids_split(peachtree_path):
    tracks, report = load_ngsim_native(peachtree_path)
    rows = _csv_rows(peachtree_path)
    n_ids = len({r["Vehicle_ID"] for r in rows})
    assert report.rows_read == 5000 and report.rows_kept == 5000 and report.rows_skipped == 0
    assert tracks.n_tracks() == n_ids + report.split_tracks
    # Vehicle 70 appears in both recordings (Total_Frames 628 and 775, same scaled Global_Time):
    # two tracks 3.25 h apart, the reuse has id 70 + 1_000_000
    assert {70, 1_000_070} <= set(tracks.track_ids().tolist())
    t70 = tracks.t[tracks.track_id == 70]
    t70b = tracks.t[tracks.track_id == 1_000_070]
    assert abs(t70.mean() - t70b.mean()) > 3 * 3600
    assert np.all(tracks.track_ids() % 1_000_000 <= max(int(r["Vehicle_ID"]) for r in rows))
    # no (track, time) twice
    key = np.stack([tracks.track_id, np.round(tracks.t * 10).astype(np.int64)])
    assert np.unique(key, axis=1).shape[1] == len(tracks)


def _cut_copy(src, dst, line_no, frac=0.5):
    data = src.read_bytes()
    lines = data.split(b"\n")
    start = sum(len(s) + 1 for s in lines[: line_no - 1])
    dst.write_bytes(data[: start + int(len(lines[line_no - 1]) * frac)])


def test_plain_and_gzip_copies_load_the_same(us101, us101_csv):
    plain, plain_report = load_ngsim_us101_extract(us101_csv)
    tracks, report = us101
    assert len(plain) == len(tracks) and plain.sources == tracks.sources
    assert plain_report.summary().split(": ", 1)[1] == report.summary().split(": ", 1)[1]
    for col in ("track_id", "t", "x", "y", "vx", "vy", "ax", "ay", "heading"):
        assert np.array_equal(getattr(plain, col), getattr(tracks, col)), col


def test_truncated_us101_copy_names_the_line(us101_csv, tmp_path):
    n_lines = us101_csv.read_bytes().count(b"\n")
    bad = tmp_path / "us101-truncated.csv"
    _cut_copy(us101_csv, bad, n_lines)  # last data line cut in half
    with pytest.raises(DataFormatError) as err:
        load(bad)
    assert err.value.line == n_lines
    assert "fields" in err.value.reason and "truncated" in err.value.reason
    assert str(bad) in str(err.value) and f"line {n_lines}" in str(err.value)


@pytest.mark.parametrize("garble, expect", [
    (lambda s: s.replace(b",", b"", 1), "fields"),             # a lost separator
    (lambda s: s.replace(b",13.662,", b",1a#62,"), "expected a number"),  # text in a number
    (lambda s: s[:10] + b"\xff\xfe\x00" + s[13:], "not UTF-8"),  # binary garbage
    (lambda s: s[:10] + b"\x00\x00" + s[12:], "NUL"),
])
def test_garbled_peachtree_copy_names_the_line(peachtree_path, tmp_path, garble, expect):
    lines = peachtree_path.read_bytes().split(b"\n")
    target = 777  # 1-based file line
    lines[target - 1] = garble(lines[target - 1])
    bad = tmp_path / "peachtree-garbled.csv"
    bad.write_bytes(b"\n".join(lines))
    with pytest.raises(DataFormatError) as err:
        load(bad)
    assert err.value.line == target, str(err.value)
    assert expect in err.value.reason
    if expect == "expected a number":
        assert err.value.column is not None and "'" in err.value.reason


def _native_row(vid, frame, gt, x, y, vel=30.0, acc=0.0, total=100, length="15.0", vclass="2", lane="2"):
    return (f"{vid},{frame},{total},{gt},{x},{y},0,0,{length},6.0,{vclass},{vel},{acc},{lane},"
            "0,0,0,0,2,1,0,0,0,0,test")


def test_content_problems_are_counted_by_reason(tmp_path):
    base = 1_118_846_980_000
    rows = [_native_row(1, f, base + 100 * f, 10.0, 3.0 * f) for f in range(10)]
    rows.insert(3, _native_row(1, 2, base + 200, 99.0, 99.0))      # line 5: duplicate of frame 2
    rows.append(_native_row(2, 1, base + 100, "", 5.0))            # line 13: empty Local_X
    rows.append(_native_row(2, 2, base + 200, 10.0, "nan"))        # line 14: NaN Local_Y
    rows.append(_native_row(2, 3, base + 300, 10.0, 9.0, vel=""))  # line 15: empty v_Vel
    rows.append(_native_row(1, 5, base + 500, 10.0, 15.0))         # line 16: duplicate, and late
    rows.append(_native_row(1, 4, base + 450, 10.0, 13.5))         # line 17: out of order (t < 0.9 s)
    rows.append("")                                                # line 18: blank
    rows.append(_native_row(3, 1, base + 100, 10.0, 5.0, vclass="7"))
    p = tmp_path / "native.csv"
    p.write_text(NATIVE_HEADER + "\n" + "\n".join(rows) + "\n")

    tracks, report = load(p, strict_order=True)
    assert report.rows_read == 18  # data lines 2..19, the blank one included
    assert report.skipped == {
        "duplicate (Vehicle_ID, time)": 2,
        "missing or NaN value in column 'Local_X'": 1,
        "missing or NaN value in column 'Local_Y'": 1,
        "missing or NaN value in column 'v_Vel'": 1,
        "out of order (time goes back within the track)": 1,
        "blank line": 1,
    }
    assert report.examples["duplicate (Vehicle_ID, time)"] == 5
    assert report.examples["missing or NaN value in column 'Local_X'"] == 13
    assert report.examples["out of order (time goes back within the track)"] == 17
    assert report.rows_kept == len(tracks) == 18 - 7
    # the first row in file order wins a duplicate
    assert not np.any(tracks.x == 99.0 * FT)
    assert report.flagged["v_Class not 1/2/3: class UNKNOWN"] == 1
    assert tracks.cls[tracks.track_id == 3][0] == ObjectClass.UNKNOWN
    assert "skipped 2 rows: duplicate" in report.summary()

    # without strict order the late row is simply sorted in
    tracks2, report2 = load(p)
    assert "out of order (time goes back within the track)" not in report2.skipped
    assert len(tracks2) == len(tracks) + 1
    assert np.all(np.diff(tracks2.t[tracks2.track_id == 1]) > 0)


def test_header_problems_are_fatal(tmp_path):
    p = tmp_path / "short.csv"
    p.write_text(NATIVE_HEADER.replace(",v_Vel", ",speed") + "\n" + _native_row(1, 1, 100, 1, 1) + "\n")
    with pytest.raises(DataFormatError) as err:
        load_ngsim_native(p)
    assert err.value.line == 1 and "v_Vel" in err.value.reason
    empty = tmp_path / "empty.csv"
    empty.write_text("")
    with pytest.raises(DataFormatError) as err:
        load_ngsim_native(empty)
    assert err.value.line == 1
    frac = tmp_path / "frac.csv"
    frac.write_text(NATIVE_HEADER + "\n" + _native_row("1.5", 1, 100, 1, 1) + "\n")
    with pytest.raises(DataFormatError) as err:
        load_ngsim_native(frac)
    assert err.value.line == 2 and err.value.column == "Vehicle_ID" and "integer" in err.value.reason


def test_stand_still_keeps_heading_and_lane_change_moves_x(tmp_path):
    base = 1_118_846_980_000
    rows = []
    rng = np.random.default_rng(0)
    # drive +y at 10 m/s (32.8 ft/s), stand still with position jitter (frames 20-39), move on
    y = 0.0
    for f in range(60):
        moving = not (20 <= f < 40)
        vel = 10.0 / FT if moving else 0.0
        y += 1.0 / FT if moving else 0.0
        jx, jy = (0.0, 0.0) if moving else rng.normal(0.0, 0.3, 2)
        x = 12.0 + (0.02 * max(0, f - 45) ** 2 if f > 45 else 0.0)  # drifts right after frame 45
        rows.append(_native_row(5, f, base + 100 * f, x + jx, y + jy, vel=vel))
    p = tmp_path / "still.csv"
    p.write_text(NATIVE_HEADER + "\n" + "\n".join(rows) + "\n")
    tracks, _ = load_ngsim_native(p, position="front")
    h = tracks.heading
    assert np.allclose(h[:17], np.pi / 2, atol=1e-12)
    assert abs(h[19] - np.pi / 2) < 0.1
    assert np.all(h[20:40] == h[19])                  # held through the stop despite the jitter
    assert np.all(tracks.vx[50:] > 0)                 # moving to the right: x grows
    assert np.all(h[50:] < np.pi / 2)


def test_cut_inside_the_last_field_is_flagged(peachtree_path, tmp_path):
    data = peachtree_path.read_bytes()
    cut = tmp_path / "peachtree-cut.csv"
    cut.write_bytes(data[:-4])  # "...,peachtree\n" -> "...,peach": all fields still there
    tracks, report = load(cut)
    n_lines = data.count(b"\n")
    assert len(tracks) == 5000 and report.rows_skipped == 0
    key = "last line has no line end (file cut inside its last field?)"
    assert report.flagged[key] == 1 and report.flag_examples[key] == n_lines
    full, full_report = load(peachtree_path)
    assert key not in full_report.flagged


# -- bad_lines: "skip" (lossless replays) and "strict" -------------------------------------------
def _native_with_bad_lines():
    """A native file with good rows of vehicle 1 (frames 0..19) and one bad line of each kind;
    returns (text, {1-based line: reason})."""
    from hit.data.loaders import _csv

    base = 1_118_846_980_000
    good = [_native_row(1, f, base + 100 * f, 10.0, 3.0 * f) for f in range(20)]
    bad = [
        ("missing or NaN value in column 'Local_Y'", _native_row(2, 1, base + 100, 10.0, "nan")),
        (_csv.FIELD_COUNT, _native_row(2, 2, base + 200, 10.0, 5.0).replace(",", "", 1)),
        (_csv.NOT_A_NUMBER, _native_row(2, 3, base + 300, "12.x", 5.0)),
        ("missing or NaN value in column 'v_Vel'", _native_row(2, 4, base + 400, 10.0, 5.0, vel="inf")),
        ("negative value in column 'Frame_ID'", _native_row(2, -5, base + 500, 10.0, 5.0)),
        ("negative value in column 'Vehicle_ID'", _native_row(-2, 6, base + 600, 10.0, 5.0)),
        (_csv.NOT_AN_INTEGER, _native_row(2, 7, base + 700, 10.0, 5.0, lane="1.5")),
        (_csv.FIELD_COUNT, _native_row(2, 8, base + 800, 10.0, 5.0) + ",extra"),
    ]
    lines, expect = [], {}
    for k, row in enumerate(good):
        lines.append(row)
        if k % 2 == 1 and bad:
            reason, text = bad.pop(0)
            lines.append(text)
            expect[len(lines) + 1] = reason
    return NATIVE_HEADER + "\n" + "\n".join(lines) + "\n", expect


def test_skip_mode_skips_each_bad_line_by_reason_and_keeps_the_rest(tmp_path):
    text, expect = _native_with_bad_lines()
    p = tmp_path / "native-bad.csv"
    p.write_text(text)
    with pytest.raises(DataFormatError) as err:       # the default: structural problems are fatal
        load(p)
    assert err.value.line == next(n for n, r in sorted(expect.items()) if r.startswith("malformed"))
    tracks, report = load(p, bad_lines="skip", position="front")
    assert tracks.track_ids().tolist() == [1] and len(tracks) == 20
    assert np.allclose(tracks.y, 3.0 * np.arange(20) * FT)
    assert report.skipped == dict(Counter(expect.values()))
    assert [(n, r) for n, r, _ in report.malformed] == sorted(expect.items())
    assert report.rows_read == 28 and report.rows_kept == 20
    details = {n: d for n, _, d in report.malformed}
    assert "row has 24 fields, header has 25" in details[min(n for n, r in expect.items() if "fields" in r)]
    assert details[next(n for n, r in expect.items() if "not a number" in r)] == \
        "column 'Local_X': expected a number, got '12.x'"


def test_strict_mode_names_the_first_bad_line_even_a_value(tmp_path):
    """The first bad line is a NaN (a value problem found after parsing), a field-count problem
    comes later: strict names the NaN's line."""
    text, expect = _native_with_bad_lines()
    p = tmp_path / "native-bad.csv"
    p.write_text(text)
    first = min(expect)
    assert "NaN" in expect[first]
    with pytest.raises(DataFormatError) as err:
        load(p, bad_lines="strict")
    assert err.value.line == first and str(p) in str(err.value)
    assert err.value.reason == "missing or NaN value in column 'Local_Y' (Local_Y is empty or NaN)"
    with pytest.raises(ConfigError, match="bad_lines"):
        load(p, bad_lines="lenient")


@pytest.mark.parametrize("which", ["us101", "peachtree"])
def test_clean_files_load_identically_in_every_mode(which, us101, us101_path, peachtree_path):
    """The shipped files are clean: "skip" and "strict" give the default's tracks and report."""
    path = us101_path if which == "us101" else peachtree_path
    tracks, report = us101 if which == "us101" else load(path)
    for mode in ("skip", "strict"):
        t2, r2 = load(path, bad_lines=mode)
        assert r2.summary() == report.summary() and not r2.malformed
        for col in ("track_id", "t", "x", "y", "vx", "vy", "ax", "ay", "heading", "length", "lane", "cls"):
            assert np.array_equal(getattr(t2, col), getattr(tracks, col), equal_nan=True), (mode, col)


def test_truncated_last_line_is_one_skipped_line(us101_csv, tmp_path):
    n_lines = us101_csv.read_bytes().count(b"\n")
    bad = tmp_path / "us101-truncated.csv"
    _cut_copy(us101_csv, bad, n_lines)
    tracks, report = load(bad, bad_lines="skip")
    (line, reason, detail), = report.malformed
    assert line == n_lines and "wrong number of fields" in reason and "(file truncated?)" in detail
    assert len(tracks) == 112_603 - 1
