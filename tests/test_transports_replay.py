"""Replay sources: loader files grouped into frames, CAN logs in three formats, pacing."""
from __future__ import annotations

import csv
import gzip
import io
import time
from collections import Counter, defaultdict

import can
import numpy as np
import pytest

from hit import paths
from hit.errors import DataFormatError
from hit.schema import Tracks
from transports import make_source
from transports.replay import CanLogReplaySource, TracksReplaySource, open_replay


def test_us101_extract_one_frame_per_timestamp(us101_path):
    """Independent reference: the CSV read with the csv module, rows grouped by Global_Time."""
    by_t = defaultdict(set)
    with gzip.open(us101_path, "rt", newline="") as fh:
        for row in csv.DictReader(fh):
            by_t[int(row["Global_Time"])].add(int(row["Vehicle_ID"]))
    times = sorted(by_t)
    with open_replay(us101_path) as src:
        assert isinstance(src, TracksReplaySource)
        frames = list(src)
        assert src.exhausted and src.recv(timeout=0) is None
    assert len(frames) == len(times) == 7000
    assert [f.seq for f in frames] == list(range(len(frames)))
    for f, t_ms in zip(frames, times):
        assert f.t == pytest.approx(t_ms / 1000.0, abs=1e-6)
        assert set(f.tracks.track_id.tolist()) == by_t[t_ms]
    assert sum(len(f) for f in frames) == 112603
    assert np.all(np.diff([f.t for f in frames]) > 0)


def test_tracks_replay_groups_sources_and_drops_duplicates():
    tr = Tracks.from_columns(track_id=[1, 2, 1, 1, 3, 3], t=[0.0, 0.0, 0.0, 0.1, 0.1, 0.2],
                             x=[0, 1, 99, 2, 3, 4], y=[0, 0, 0, 0, 0, 0], source=[0, 0, 0, 0, 1, 1],
                             sources=("a", "b"))
    with TracksReplaySource(tracks=tr) as src:
        frames = list(src)
    assert [(f.source, f.t, f.seq, f.tracks.track_id.tolist()) for f in frames] == [
        ("a", 0.0, 0, [1, 2]), ("a", 0.1, 1, [1]), ("b", 0.1, 0, [3]), ("b", 0.2, 1, [3])]
    assert frames[0].tracks.x.tolist() == [0.0, 1.0]    # the first of the duplicated rows is kept
    assert src.dropped == {"duplicate track_id at one timestamp (later rows dropped)": 1}


def test_recorded_pace_and_bounded_recv():
    tr = Tracks.from_columns(track_id=[1, 1, 1], t=[0.0, 1.0, 2.0], x=[0, 1, 2], y=[0, 0, 0])
    # speed 4: frames 0.25 s apart, so "not due yet" survives a stall of the test thread
    # between two statements on a loaded host (at speed 10 it had 0.1 s); the other checks
    # are lower bounds, which load cannot break
    with TracksReplaySource(tracks=tr, realtime=True, speed=4.0) as src:
        t0 = time.monotonic()
        assert src.recv(timeout=1.0).seq == 0
        assert src.recv(timeout=0.0) is None          # frame 1 is due 0.25 s after frame 0
        got = src.recv(timeout=2.0)
        t1 = time.monotonic() - t0
        assert got.seq == 1 and t1 >= 0.245
        assert src.recv(timeout=2.0).seq == 2
        assert time.monotonic() - t0 >= 0.495
        assert src.recv(timeout=0.5) is None and src.exhausted


@pytest.fixture(scope="module")
def ars_log(ars408_log):
    return ars408_log


def _counts(src):
    with src:
        return [len(f) for f in src]


@pytest.mark.parametrize("suffix", [".asc", ".blf"])
def test_can_log_formats_decode_alike(ars_log, tmp_path, suffix):
    """The candump log converted by python-can's own writers replays to the same cycles."""
    out = tmp_path / f"ars{suffix}"
    with can.Logger(str(out)) as writer:
        for msg in can.LogReader(str(ars_log)):
            writer.on_message_received(msg)
    reference = _counts(open_replay(ars_log))
    assert len(reference) == 515
    assert _counts(make_source("replay", path=out)) == reference


def test_can_log_replay_frames(ars_log):
    with CanLogReplaySource(ars_log, max_frames=20) as src:
        frames = list(src)
    assert len(frames) == 20 and src.exhausted
    assert [f.seq for f in frames] == list(range(20))
    assert frames[0].t == 1782308579.163860 and frames[0].source == "ars408"
    assert len(frames[0]) == 3    # 0x60A#03...: three objects in the first cycle


def test_can_log_replay_at_recorded_pace(ars_log):
    """Cycles are ~74 ms apart in the log; at speed 4 three frames take >= ~2 x 18 ms."""
    with CanLogReplaySource(ars_log, realtime=True, speed=4.0, max_frames=3) as src:
        t0 = time.monotonic()
        frames = list(src)
        elapsed = time.monotonic() - t0
    gap = (frames[2].t - frames[0].t) / 4.0
    assert len(frames) == 3 and elapsed >= 0.9 * gap


def test_missing_files_raise_clear_errors(tmp_path):
    with pytest.raises(DataFormatError, match="no such CAN log"):
        CanLogReplaySource(tmp_path / "nothing.log").open()
    with pytest.raises(DataFormatError):
        TracksReplaySource(tmp_path / "nothing.csv").open()


def test_misspelt_option_is_a_config_error_naming_it():
    from hit.errors import ConfigError

    with pytest.raises(ConfigError, match=r"TracksReplaySource: unknown option \['realtme'\].*valid: "
                                          r"\['max_frames', 'realtime', 'speed', 'strict'\]"):
        TracksReplaySource("x.csv", realtme=True)
    with pytest.raises(ConfigError, match=r"CanLogReplaySource: unknown option \['sped'\]"):
        open_replay("x.log", sped=2.0)
    # a valid override still applies on top of a given config
    from transports.replay import ReplayConfig
    src = TracksReplaySource("x.csv", config=ReplayConfig(realtime=True, speed=3.0), max_frames=2)
    assert src.config == ReplayConfig(realtime=True, speed=3.0, max_frames=2)


def _is_malformed_for_python_can(line: str) -> bool:
    """python-can's candump parser raises on ``line`` (the test's own guard: a corrupted line
    must not parse as a valid but different frame)."""
    try:
        list(can.CanutilsLogReader(io.StringIO(line + "\n")))
    except Exception:
        return True
    return False


def _corrupt_candump(lines: list[str], fraction: float, seed: int):
    """``lines`` with ``fraction`` of them corrupted, in turn truncated before the ``#`` (no
    frame left), one hex digit garbled to a non-hex character, or a junk line inserted before
    them. Returns (new lines, 1-based numbers of the bad lines in the new file, indices of the
    original lines lost)."""
    rng = np.random.default_rng(seed)
    picked = set(rng.choice(len(lines), size=int(round(fraction * len(lines))), replace=False).tolist())
    junk = ["ERROR: buffer overrun", "~~~ candump restarted ~~~", "(nan-time) can1", "60B#0011223344556677"]
    out, bad_numbers, lost = [], [], set()
    for i, line in enumerate(lines):
        if i not in picked:
            out.append(line)
            continue
        kind = len(bad_numbers) % 3
        if kind == 2:                                       # a junk line before an intact one
            out.append(junk[int(rng.integers(len(junk)))])
            bad_numbers.append(len(out))
            out.append(line)
            continue
        hash_at = line.index("#")
        if kind == 0:                                       # truncated before the frame's '#'
            bad = line[: int(rng.integers(1, hash_at))]
        else:                                               # one id or data digit garbled
            ts_end = line.index(" ", line.index(" ") + 1) + 1
            pos = int(rng.integers(ts_end, len(line)))
            if pos == hash_at:
                pos += 1
            bad = line[:pos] + "GZ?%"[int(rng.integers(4))] + line[pos + 1:]
        out.append(bad)
        bad_numbers.append(len(out))
        lost.add(i)
    for number in bad_numbers:
        assert _is_malformed_for_python_can(out[number - 1]), out[number - 1]
    return out, bad_numbers, lost


def _frames_by_t(path, **options):
    with open_replay(path, **options) as src:
        return {f.t: f for f in src}, src


def test_malformed_candump_lines_are_skipped_counted_and_lose_only_their_cycles(ars_log, tmp_path):
    """1 % of the real ARS408 log's lines corrupted: the bad lines are counted exactly (with
    their line numbers), every cycle whose lines are all intact replays to the same tracks as
    from the clean log, no other frame appears, and strict mode stops at the first bad line."""
    lines = ars_log.read_text().splitlines()
    bad_lines, bad_numbers, lost = _corrupt_candump(lines, 0.01, seed=408)
    assert len(bad_numbers) == 96 and len(lost) == 64
    corrupted = tmp_path / "corrupted.log"
    corrupted.write_text("\n".join(bad_lines) + "\n")

    clean, clean_src = _frames_by_t(ars_log)
    assert len(clean) == 515 and not clean_src.dropped
    # the cycle of each original line: the last 0x60A at or before it; a lost 0x60A also
    # spoils the cycle before it (its objects join that one)
    cycle_starts = [i for i, line in enumerate(lines) if line.split()[2].startswith("60A#")]
    cycle_t = sorted(clean)
    assert len(cycle_starts) == len(cycle_t)
    spoilt = set()
    for i in lost:
        c = int(np.searchsorted(cycle_starts, i, side="right")) - 1
        spoilt.add(c)
        if cycle_starts[c] == i:
            spoilt.add(c - 1)
    intact = [t for c, t in enumerate(cycle_t) if c not in spoilt]
    assert len(intact) >= 515 - 2 * len(lost)

    got, src = _frames_by_t(corrupted)
    assert src.dropped[CanLogReplaySource.MALFORMED_LINE] == len(bad_numbers)
    assert [n for n, _ in src.malformed_lines] == bad_numbers[:CanLogReplaySource.MAX_MALFORMED_EXAMPLES]
    assert src.drop_examples[CanLogReplaySource.MALFORMED_LINE].startswith(f"line {bad_numbers[0]}: ValueError")
    for t in intact:
        assert t in got, f"intact cycle at t={t} lost"
        assert got[t].tracks == clean[t].tracks, f"intact cycle at t={t} differs"
    # a spoilt cycle still emitted lost only 0x60C / 0x60D (quality / extended) or non-object
    # lines: the decoder fills the missing fields (documented, counted in stats), so its
    # objects and their 0x60B positions are the clean ones; nothing else is invented
    lost_ids = {int(np.searchsorted(cycle_starts, i, side="right")) - 1: set() for i in lost}
    for i in lost:
        lost_ids[int(np.searchsorted(cycle_starts, i, side="right")) - 1].add(lines[i].split()[2][:3])
    for t, frame in got.items():
        c = cycle_t.index(t)
        if c in spoilt and frame.tracks != clean[t].tracks:
            assert lost_ids.get(c, set()) <= {"60C", "60D", "201", "700"}, (t, lost_ids.get(c))
            for col in ("track_id", "x", "y", "vx", "vy"):
                assert np.array_equal(getattr(frame.tracks, col), getattr(clean[t].tracks, col))
    assert len(got) < len(clean)

    with pytest.raises(DataFormatError, match=rf"corrupted\.log, line {bad_numbers[0]}: malformed CAN log line") as err:
        _frames_by_t(corrupted, strict=True)
    assert err.value.line == bad_numbers[0]


def test_text_formats_resume_after_a_bad_line_with_their_header(ars_log, tmp_path):
    """An .asc log (header: base, start time) with a garbled message line: the reader resumes
    with the header kept, so every other message is still replayed."""
    out = tmp_path / "ars.asc"
    with can.Logger(str(out)) as writer:
        for msg in can.LogReader(str(ars_log)):
            writer.on_message_received(msg)
    text = out.read_text().splitlines()
    k = next(i for i, line in enumerate(text) if " 60B " in line)   # first cycle's first object
    text[k] = text[k][:-2] + "ZZ"                    # its last data byte not hex: ValueError
    broken = tmp_path / "broken.asc"
    broken.write_text("\n".join(text) + "\n")
    reference = _counts(open_replay(out))
    with open_replay(broken) as src:
        counts = [len(f) for f in src]
    assert src.dropped[CanLogReplaySource.MALFORMED_LINE] == 1
    assert src.malformed_lines[0][0] == k + 1
    assert len(counts) == len(reference) - 1       # only the cycle of the garbled line is lost
    with pytest.raises(DataFormatError, match=rf"line {k + 1}"):
        _counts(open_replay(broken, strict=True))


def test_corrupt_blf_record_ends_the_replay_cleanly(ars_log, tmp_path):
    """A .blf with garbage over its second half: the messages before it replay, the corrupt
    record is counted once; strict raises naming the file."""
    out = tmp_path / "ars.blf"
    with can.Logger(str(out)) as writer:
        for msg in can.LogReader(str(ars_log)):
            writer.on_message_received(msg)
    data = bytearray(out.read_bytes())
    half = len(data) // 2
    data[half:half + 4096] = np.random.default_rng(1).integers(0, 256, 4096, dtype=np.uint8).tobytes()
    broken = tmp_path / "broken.blf"
    broken.write_bytes(bytes(data))
    with open_replay(broken) as src:
        frames = list(src)
    assert 100 < len(frames) < 515 and src.exhausted
    assert src.dropped[CanLogReplaySource.UNREADABLE_RECORD] == 1     # a zlib error in this container
    with pytest.raises(DataFormatError, match=r"broken\.blf: CAN log record unreadable"):
        _counts(open_replay(broken, strict=True))


# -- NGSIM and SUMO FCD recordings: malformed lines skipped, counted, strict stops ----------
def _corrupt_us101(lines: list[str], fraction: float, seed: int):
    """The US-101 extract's lines (``lines[0]`` the header) with ``fraction`` of the data lines
    corrupted, in turn: a field lost, a field added, the line cut before its last comma, text in
    local_x, NaN in local_y, inf in v_Vel, a negative Frame_ID, an empty Global_Time, a fraction
    in Vehicle_ID, a byte that is not UTF-8. Returns (new lines as bytes, {1-based line: expected
    reason}, indices of the data lines lost)."""
    from hit.data.loaders import _csv

    head = lines[0].split(",")
    col = {name: head.index(name) for name in head}
    kinds = [
        (_csv.FIELD_COUNT, lambda f: f[:4] + f[5:]),
        (_csv.FIELD_COUNT, lambda f: f + ["0"]),
        (_csv.FIELD_COUNT, lambda f: f[: len(f) // 2] + [f[len(f) // 2][:1]]),
        (_csv.NOT_A_NUMBER, lambda f: _set(f, col["local_x(m)"], "1a#62")),
        ("missing or NaN value in column 'local_y(m)'", lambda f: _set(f, col["local_y(m)"], "nan")),
        ("missing or NaN value in column 'v_Vel(m)'", lambda f: _set(f, col["v_Vel(m)"], "-inf")),
        ("negative value in column 'Frame_ID'", lambda f: _set(f, col["Frame_ID"], "-" + f[col["Frame_ID"]])),
        ("missing or NaN value in column 'Global_Time'", lambda f: _set(f, col["Global_Time"], "")),
        (_csv.NOT_AN_INTEGER, lambda f: _set(f, col["Vehicle_ID"], f[col["Vehicle_ID"]] + ".5")),
        (_csv.NOT_UTF8, None),
    ]
    rng = np.random.default_rng(seed)
    n = len(lines) - 1
    picked = sorted(rng.choice(n, size=int(round(fraction * n)), replace=False).tolist())
    out = [line.encode() for line in lines]
    expect = {}
    for k, i in enumerate(picked):
        reason, change = kinds[k % len(kinds)]
        if change is None:
            out[i + 1] = out[i + 1][:5] + b"\xff\xfe" + out[i + 1][7:]
        else:
            out[i + 1] = ",".join(change(lines[i + 1].split(","))).encode()
        expect[i + 2] = reason
    return out, expect, set(picked)


def _set(fields: list[str], j: int, value: str) -> list[str]:
    return fields[:j] + [value] + fields[j + 1:]


def _rows_by_key(path, **options):
    """{(vehicle id, t): (x, y)} over every frame a replay of ``path`` yields, and the source."""
    rows = {}
    with open_replay(path, **options) as src:
        for f in src:
            tr = f.tracks
            for tid, x, y in zip(tr.track_id.tolist(), tr.x.tolist(), tr.y.tolist()):
                rows[(tid % 1_000_000, round(f.t, 3))] = (x, y)
    return rows, src


@pytest.fixture(scope="module")
def us101_clean_rows(us101_path):
    rows, src = _rows_by_key(us101_path)
    assert not src.dropped and len(rows) == 112_603
    return rows


def test_malformed_ngsim_lines_are_skipped_counted_and_strict_stops(us101_path, us101_clean_rows, tmp_path, caplog):
    """1 % of the shipped US-101 extract's lines corrupted in ten ways: every intact
    vehicle-frame replays with its clean position, nothing else appears, each bad line is
    counted under its reason (exactly) with its line number, the first are logged; strict mode
    stops at the first bad line, naming it."""
    with gzip.open(us101_path, "rt") as fh:
        lines = fh.read().splitlines()
    bad_lines, expect, lost = _corrupt_us101(lines, 0.01, seed=101)
    assert len(expect) == 1126
    corrupted = tmp_path / "us101-corrupted.csv"
    corrupted.write_bytes(b"\n".join(bad_lines) + b"\n")

    lost_keys = set()
    for i in lost:
        f = lines[i + 1].split(",")
        lost_keys.add((int(f[0]), round(int(f[3]) / 1000.0, 3)))
    with caplog.at_level("WARNING", logger="hit_edge.source"):
        got, src = _rows_by_key(corrupted)
    assert set(got) == set(us101_clean_rows) - lost_keys
    assert all(got[k] == us101_clean_rows[k] for k in got)
    by_reason = Counter(expect.values())
    assert len(by_reason) == 8
    assert dict(src.dropped) == dict(by_reason)
    assert src.malformed_lines == [(n, src.malformed_lines[j][1]) for j, n in
                                   enumerate(sorted(expect)[:TracksReplaySource.MAX_MALFORMED_EXAMPLES])]
    assert src.load_report.malformed == [(n, expect[n], d) for n, _, d in src.load_report.malformed]
    first = min(expect)
    assert src.drop_examples[expect[first]].startswith(f"line {first}: ")
    logged = [r.getMessage() for r in caplog.records]
    assert any(f"line {first}: " in m and expect[first] in m for m in logged), logged[:3]
    assert len(logged) < len(expect)                  # rate-limited: not one line per bad line

    with pytest.raises(DataFormatError, match=rf"us101-corrupted\.csv, line {first}: ") as err:
        _rows_by_key(corrupted, strict=True)
    assert err.value.line == first and expect[first] in err.value.reason


def _fcd_lines(n_vehicles: int = 24, n_steps: int = 100) -> list[str]:
    """A small valid SUMO FCD file, one element per line: ``n_vehicles`` on a 3-lane road along
    SUMO +x, 10 Hz, every vehicle in every timestep."""
    lines = ['<?xml version="1.0" encoding="UTF-8"?>', "<fcd-export>"]
    for k in range(n_steps):
        t = 0.1 * k
        lines.append(f'    <timestep time="{t:.2f}">')
        for v in range(n_vehicles):
            speed = 20.0 + 0.25 * v
            lines.append(f'        <vehicle id="flow.{v}" x="{10.0 + 12.0 * v + speed * t:.2f}" '
                         f'y="{-1.6 - 3.2 * (v % 3):.2f}" angle="90.00" type="car" speed="{speed:.2f}" '
                         f'pos="0" lane="E0_{v % 3}" slope="0.00" acceleration="0.00"/>')
        lines.append("    </timestep>")
    lines.append("</fcd-export>")
    return lines


def _corrupt_fcd(lines: list[str], fraction: float, seed: int):
    """``lines`` with ``fraction`` of the ``<vehicle>`` lines corrupted, in turn: x not a number,
    angle missing, y NaN, speed empty, id missing, x inf. Returns (new lines, {1-based line:
    expected reason})."""
    import re

    from hit.data.loaders import sumo_fcd

    kinds = [
        (sumo_fcd.NOT_A_NUMBER, lambda s: re.sub(r' x="([\d.]+)"', r' x="\1,5"', s)),
        (sumo_fcd.lacks_attribute("angle"), lambda s: re.sub(r' angle="[^"]*"', "", s)),
        ("missing or NaN value in column 'y'", lambda s: re.sub(r' y="[^"]*"', ' y="nan"', s)),
        (sumo_fcd.NOT_A_NUMBER, lambda s: re.sub(r' speed="[^"]*"', ' speed=""', s)),
        (sumo_fcd.lacks_attribute("id"), lambda s: re.sub(r' id="[^"]*"', "", s)),
        ("missing or NaN value in column 'x'", lambda s: re.sub(r' x="[^"]*"', ' x="inf"', s)),
    ]
    veh = [i for i, s in enumerate(lines) if "<vehicle " in s]
    rng = np.random.default_rng(seed)
    picked = sorted(rng.choice(veh, size=int(round(fraction * len(veh))), replace=False).tolist())
    out, expect = list(lines), {}
    for k, i in enumerate(picked):
        reason, change = kinds[k % len(kinds)]
        out[i] = change(lines[i])
        assert out[i] != lines[i]
        expect[i + 1] = reason
    return out, expect


def _fcd_rows(path, **options):
    """{(track id, t): (x, y)} over every frame a replay of ``path`` yields, and the source."""
    rows = {}
    with open_replay(path, **options) as src:
        for f in src:
            for tid, x, y in zip(f.tracks.track_id.tolist(), f.tracks.x.tolist(), f.tracks.y.tolist()):
                rows[(tid, round(f.t, 3))] = (x, y)
    return rows, src


def _fcd_key(line: str) -> int:
    """The track id of a ``<vehicle id="flow.N" ...>`` line: N."""
    import re

    return int(re.search(r'id="flow\.(\d+)"', line).group(1))


def test_malformed_sumo_records_are_skipped_counted_and_strict_stops(tmp_path):
    """1 % of a small FCD file's ``<vehicle>`` records corrupted in six ways: every intact record
    replays with its clean position, each bad one is counted under its reason (exactly) with
    its line; strict mode stops at the first, naming its line."""
    lines = _fcd_lines()
    clean_path = tmp_path / "fcd.xml"
    clean_path.write_text("\n".join(lines) + "\n")
    clean, clean_src = _fcd_rows(clean_path)
    assert len(clean) == 2400 and not clean_src.dropped
    bad, expect = _corrupt_fcd(lines, 0.01, seed=7)
    assert len(expect) == 24
    corrupted = tmp_path / "fcd-corrupted.xml"
    corrupted.write_text("\n".join(bad) + "\n")
    time_of = {}
    t = None
    for i, s in enumerate(lines):
        if "<timestep " in s:
            t = round(float(s.split('"')[1]), 3)
        time_of[i + 1] = t
    lost = {(_fcd_key(lines[n - 1]), time_of[n]) for n in expect}
    got, src = _fcd_rows(corrupted)
    assert set(got) == set(clean) - lost
    assert all(got[k] == clean[k] for k in got)
    assert dict(src.dropped) == dict(Counter(expect.values()))
    assert [n for n, _, _ in src.load_report.malformed] == sorted(expect)
    assert [n for n, _ in src.malformed_lines] == sorted(expect)[:TracksReplaySource.MAX_MALFORMED_EXAMPLES]
    first = min(expect)
    with pytest.raises(DataFormatError, match=rf"fcd-corrupted\.xml, line {first}: ") as err:
        _fcd_rows(corrupted, strict=True)
    assert err.value.line == first and expect[first] in err.value.reason


@pytest.mark.parametrize("gz", [False, True])
def test_truncated_sumo_file_replays_up_to_the_break(tmp_path, gz):
    """An FCD file cut inside a ``<vehicle>`` element (plain), or a gzip stream cut in the
    middle: every record on a line before the break replays (as from the whole file), nothing
    else appears, the break is counted once with its line; strict raises there."""
    from hit.data.loaders import sumo_fcd

    lines = _fcd_lines()
    whole = tmp_path / "fcd.xml"
    whole.write_text("\n".join(lines) + "\n")
    clean, _ = _fcd_rows(whole)
    cut_line = next(i for i, s in enumerate(lines) if "<vehicle " in s and i > 0.6 * len(lines)) + 1
    cut = tmp_path / ("fcd-cut.xml.gz" if gz else "fcd-cut.xml")
    if gz:
        full = gzip.compress(("\n".join(lines) + "\n").encode())
        cut.write_bytes(full[: int(len(full) * 0.6)])
    else:
        cut.write_text("\n".join(lines[:cut_line - 1]) + "\n" + lines[cut_line - 1][:40])
    got, src = _fcd_rows(cut)
    reason = sumo_fcd.GZIP_BREAK if gz else sumo_fcd.XML_BREAK
    assert dict(src.dropped) == {reason: 1}
    (n, r, _), = src.load_report.malformed
    assert r == reason and (gz or n == cut_line)
    assert 0.3 * len(lines) < n < len(lines)
    t = None
    before = set()
    for s in lines[: n - 1]:
        if "<timestep " in s:
            t = round(float(s.split('"')[1]), 3)
        elif "<vehicle " in s:
            before.add((_fcd_key(s), t))
    assert set(got) == before
    assert all(got[k] == clean[k] for k in got)
    with pytest.raises(DataFormatError, match=r"fcd-cut\.xml") as err:
        _fcd_rows(cut, strict=True)
    assert err.value.line == n
    expected = "broken gzip stream (" if gz else "malformed XML: unclosed token (file truncated?)"
    assert err.value.reason.startswith(expected)


def test_hit_edge_run_prints_the_replay_counts_and_strict_input_stops(tmp_path, capsys):
    """``hit-edge run --source replay:PATH`` on an NGSIM file with bad lines prints each reason's
    count; ``--strict-input`` ends with the error naming the file and the first bad line."""
    from hit.cli import main

    p = tmp_path / "native.csv"
    good = [",".join([str(v), str(f), "100", str(1_118_846_980_000 + 100 * f), "10.0", str(3.0 * f), "0", "0",
                      "15.0", "6.0", "2", "30.0", "0.0", "2"] + ["0"] * 10 + ["test"])
            for v in (1, 2) for f in range(30)]
    header = ("Vehicle_ID,Frame_ID,Total_Frames,Global_Time,Local_X,Local_Y,Global_X,Global_Y,v_length,v_Width,"
              "v_Class,v_Vel,v_Acc,Lane_ID,O_Zone,D_Zone,Int_ID,Section_ID,Direction,Movement,Preceding,Following,"
              "Space_Headway,Time_Headway,Location")
    good[10] = good[10].replace(",10.0,", ",1O.0,", 1)          # letter O: line 12
    good[41] = good[41][:20]                                    # cut: line 43
    p.write_text(header + "\n" + "\n".join(good) + "\n")
    out = tmp_path / "out.jsonl"
    args = ["run", "--source", f"replay:{p}", "--sink", f"file:{out}", "--cv", "--no-diagnostics"]
    assert main(args) == 0
    err = capsys.readouterr().err
    assert "answered 30 of 30 frames" in err
    assert ("source dropped {'malformed line: not a number': 1, 'malformed line: wrong number of fields': 1}"
            in err), err
    assert main(args + ["--strict-input"]) == 1
    err = capsys.readouterr().err
    assert f"{p}, line 12: malformed line: not a number (column 'Local_X': expected a number, got '1O.0')" in err
