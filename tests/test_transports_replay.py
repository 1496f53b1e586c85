"""Replay sources: loader files grouped into frames, CAN logs in three formats, pacing."""
from __future__ import annotations

import csv
import gzip
import io
import time
from collections import defaultdict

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
