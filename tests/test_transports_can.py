"""ARS408 over CAN with the real log: python-can's virtual bus in-process (issue 5 test (b)),
slcan over a socat pty pair across processes with ``python -m can.player`` (test (c)), and
the decoder's handling of incomplete / garbled cycles and ego-motion."""
from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import time
import uuid

import can
import cantools
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hit import paths
from transports.can_ars408 import (
    Ars408Config, Ars408Decoder, CanConfig, CanSource, default_dbc_path,
)

LOG_NAME = "candump-2026-06-24_154259.log"
LINE = re.compile(r"^\((\d+\.\d+)\)\s+(\S+)\s+([0-9A-Fa-f]+)#([0-9A-Fa-f]*)\s*$")


@pytest.fixture(scope="module")
def log_path(shared_data):
    p = paths.ars408_dir() / LOG_NAME
    if not p.is_file():
        pytest.fail(f"ARS408 log missing at {p}")
    return p


@pytest.fixture(scope="module")
def expected_cycles(log_path):
    """Independent count from the log text with cantools only (no python-can, no our code):
    per 0x60A, the announced count and the distinct object ids of the 0x60B up to the next
    0x60A; complete when they match. Returns [(t, meas_counter, sorted ids, DistLong by id)]."""
    db = cantools.database.load_file(str(default_dbc_path()), encoding="latin-1", strict=False)
    cycles, cur = [], None
    for line in log_path.read_text().splitlines():
        m = LINE.match(line)
        assert m, f"unexpected candump line {line!r}"
        t, fid, data = float(m.group(1)), int(m.group(3), 16), bytes.fromhex(m.group(4))
        if fid == 0x60A:
            d = db.decode_message(fid, data)
            cur = {"t": t, "n": d["Obj_NofObjects"], "mc": d["Obj_MeasCounter"], "ids": {}}
            cycles.append(cur)
        elif fid == 0x60B and cur is not None:
            d = db.decode_message(fid, data)
            cur["ids"][d["Obj_ID"]] = (d["Obj_DistLong"], d["Obj_DistLat"])
    complete = [c for c in cycles if len(c["ids"]) == c["n"]]
    return [(c["t"], c["mc"], sorted(c["ids"]), c["ids"]) for c in complete]


def test_log_facts(expected_cycles):
    """What the data README says: 515 cycles of 3-11 objects; all of them complete."""
    assert len(expected_cycles) == 515
    sizes = [len(ids) for _, _, ids, _ in expected_cycles]
    assert min(sizes) == 3 and max(sizes) == 11


def _check_frames_against_log(frames, expected, check_t: bool):
    assert len(frames) == len(expected), f"{len(frames)} frames for {len(expected)} complete cycles in the log"
    for k, (f, (t, mc, ids, by_id)) in enumerate(zip(frames, expected)):
        assert f.seq == k
        assert f.tracks.track_id.tolist() == ids, f"cycle {k} (meas counter {mc})"
        if check_t:
            assert f.t == t
        # axis mapping: x = -DistLat (right positive), y = DistLong (forward)
        np.testing.assert_allclose(f.tracks.y, [by_id[i][0] for i in ids], atol=1e-9)
        np.testing.assert_allclose(f.tracks.x, [-by_id[i][1] for i in ids], atol=1e-9)


def _drain(source, n_expected, overall_s):
    frames, deadline = [], time.monotonic() + overall_s
    while len(frames) < n_expected and time.monotonic() < deadline:
        f = source.recv(timeout=0.5)
        if f is not None:
            frames.append(f)
    return frames


# -- (b) virtual bus, in-process -----------------------------------------------------------
def test_virtual_bus_replay_matches_every_0x60A_count(log_path, expected_cycles):
    channel = f"ars408-{uuid.uuid4().hex}"
    # generous silence timeout: the sender runs ahead of the receiver, silence is not tested here
    cfg = CanConfig(interface="virtual", channel=channel, radar=Ars408Config(cycle_timeout_s=5.0),
                    max_ready_cycles=1024)
    with CanSource(cfg) as source:
        with can.Bus(interface="virtual", channel=channel, preserve_timestamps=True) as sender:
            n_sent = 0
            for msg in can.LogReader(str(log_path)):
                sender.send(msg)
                n_sent += 1
        frames = _drain(source, len(expected_cycles), 30.0)
        extra = source.recv(timeout=0.3)
    assert n_sent == 9579
    assert extra is None
    _check_frames_against_log(frames, expected_cycles, check_t=True)
    assert sum(source.dropped.values()) == 0, source.dropped
    assert source.decoder.stats["cycles complete"] == 515
    assert source.decoder.stats["cycles without ego-motion (no 0x300)"] == 515   # the log has no 0x300/0x301
    assert dict(source.decoder.ignored_ids) == {"0x700": 38}                   # VersionID; 0x201 is used
    assert source.decoder.meas_counter_steps == {2: 514}                        # this radar counts in 2s


def test_bus_silence_closes_a_cycle_without_extended_messages():
    """A cycle of only 0x60A + 0x60B (no quality/extended) is emitted after cycle_timeout_s of
    silence; its extended fields are the documented defaults."""
    db = cantools.database.load_file(str(default_dbc_path()), encoding="latin-1", strict=False)
    channel = f"ars408-{uuid.uuid4().hex}"
    with CanSource(interface="virtual", channel=channel, radar=Ars408Config(cycle_timeout_s=0.1)) as source:
        with can.Bus(interface="virtual", channel=channel) as sender:
            sender.send(_msg(db, 0x60A, Obj_NofObjects=2, Obj_MeasCounter=7, Obj_InterfaceVersion=0))
            for oid, dl in ((3, 10.0), (9, 30.2)):
                sender.send(_msg(db, 0x60B, Obj_ID=oid, Obj_DistLong=dl, Obj_DistLat=-1.0, Obj_VrelLong=0.0,
                                 Obj_VrelLat=0.0, Obj_DynProp=1, Obj_RCS=0.0))
            f = source.recv(timeout=2.0)
    assert f is not None and f.tracks.track_id.tolist() == [3, 9]
    np.testing.assert_allclose(f.tracks.y, [10.0, 30.2])
    np.testing.assert_allclose(f.tracks.x, [1.0, 1.0])
    assert np.isnan(f.tracks.length).all() and np.isnan(f.tracks.width).all()
    assert source.decoder.stats["cycles missing some 0x60D"] == 1


# -- decoder: incomplete / garbled cycles, ego motion --------------------------------------
def _msg(db, fid, ts=0.0, **signals):
    m = db.get_message_by_frame_id(fid)
    return can.Message(arbitration_id=fid, data=m.encode(signals), is_extended_id=False, timestamp=ts)


@pytest.fixture(scope="module")
def log_messages(log_path):
    return list(can.LogReader(str(log_path)))


def _cycle_starts(msgs):
    return [i for i, m in enumerate(msgs) if m.arbitration_id == 0x60A]


def _decode_all(msgs, config=Ars408Config()):
    dec = Ars408Decoder(config)
    out = []
    for m in msgs:
        out += dec.feed(m)
    out += dec.close_cycle("end of log")
    return dec, out


def test_incomplete_and_garbled_cycles_are_dropped_and_counted(log_messages):
    db = cantools.database.load_file(str(default_dbc_path()), encoding="latin-1", strict=False)
    msgs = list(log_messages)
    starts = _cycle_starts(msgs)
    # cycle 10: lose every message of its first object -> incomplete
    first = db.decode_message(0x60B, msgs[starts[10] + 1].data)["Obj_ID"]
    lost = {k for k in range(starts[10] + 1, starts[11]) if msgs[k].data[0] == first}
    assert len(lost) == 3
    # cycle 20: a 0x60C with 3 data bytes -> garbled (DLC)
    j = next(k for k in range(starts[20], starts[21]) if msgs[k].arbitration_id == 0x60C)
    short = can.Message(arbitration_id=0x60C, data=msgs[j].data[:3], is_extended_id=False, timestamp=msgs[j].timestamp)
    # cycle 30: a 0x60B repeated -> garbled (repeated id)
    r = starts[30] + 1
    new = []
    for k, m in enumerate(msgs):
        if k in lost:
            continue
        new.append(short if k == j else m)
        if k == r:
            new.append(m)
    orphan = msgs[1]  # a 0x60B before any 0x60A
    dec, cycles = _decode_all([orphan] + new)
    assert len(cycles) == 515 - 3
    assert dec.dropped == {
        "cycle dropped: incomplete (fewer 0x60B than announced by 0x60A)": 1,
        "cycle dropped: garbled (undecodable 0x60c)": 1,
        "cycle dropped: garbled (object id repeated in 0x60b)": 1,
        "message dropped: 0x60b with no open cycle (no 0x60A before it)": 1,
    }
    assert "3 data bytes, the DBC says 7" in dec.drop_examples["cycle dropped: garbled (undecodable 0x60c)"]
    # every emitted cycle still has exactly its announced number of objects
    assert all(len(c.tracks) == c.n_announced for c in cycles)
    dropped_mc = {db.decode_message(0x60A, msgs[starts[k]].data)["Obj_MeasCounter"] for k in (10, 20, 30)}
    assert not any(c.meas_counter in dropped_mc for c in cycles)


def test_cycles_with_only_general_messages_are_complete(log_messages):
    """0x60C / 0x60D are optional: without them every cycle is still complete (closed by the
    next 0x60A), with NaN size and velocity-derived heading."""
    only_b = [m for m in log_messages if m.arbitration_id not in (0x60C, 0x60D)]
    dec, cycles = _decode_all(only_b)
    _, full = _decode_all(log_messages)
    assert [c.tracks.track_id.tolist() for c in cycles] == [c.tracks.track_id.tolist() for c in full]
    assert sum(dec.dropped.values()) == 0
    assert all(np.isnan(c.tracks.length).all() for c in cycles)
    assert dec.stats["cycles missing some 0x60D"] == 515


def test_ego_motion_compensation_makes_stationary_objects_still():
    db = cantools.database.load_file(str(default_dbc_path()), encoding="latin-1", strict=False)
    v_ego, yaw_deg = 5.0, 2.86  # m/s forward, deg/s (left turn)
    omega = np.radians(yaw_deg)
    L, W = 20.0, 4.0            # DistLong, DistLat (left) of a stationary object
    vrel_long, vrel_lat = -v_ego + omega * W, -omega * L   # what the radar measures for it
    q = lambda v: round(v * 4) / 4
    msgs = [_msg(db, 0x300, 0.0, RadarDevice_Speed=v_ego, RadarDevice_SpeedDirection=1),
            _msg(db, 0x301, 0.0, RadarDevice_YawRate=yaw_deg),
            _msg(db, 0x60A, 0.01, Obj_NofObjects=1, Obj_MeasCounter=1, Obj_InterfaceVersion=0),
            _msg(db, 0x60B, 0.01, Obj_ID=5, Obj_DistLong=L, Obj_DistLat=W, Obj_VrelLong=q(vrel_long),
                 Obj_VrelLat=q(vrel_lat), Obj_DynProp=1, Obj_RCS=0.0)]
    _, (cyc,) = _decode_all(msgs, Ars408Config(require_quality=False, require_extended=False))
    assert cyc.ego_compensated
    # over ground ~ 0 up to the CAN quantisation of the relative velocity
    assert abs(cyc.tracks.vy[0]) <= 0.13 and abs(cyc.tracks.vx[0]) <= 0.13
    assert cyc.tracks.x[0] == pytest.approx(-W) and cyc.tracks.y[0] == pytest.approx(L)
    # without ego messages the velocity stays relative
    dec, (rel,) = _decode_all(msgs[2:], Ars408Config(require_quality=False, require_extended=False))
    assert not rel.ego_compensated and rel.tracks.vy[0] == pytest.approx(q(vrel_long))
    assert dec.stats["cycles without ego-motion (no 0x300)"] == 1
    # stale ego data (older than ego_max_age_s) is not used
    stale = [msgs[0], msgs[1]] + [m for m in msgs[2:]]
    for m in stale[2:]:
        m.timestamp = 10.0
    _, (st,) = _decode_all(stale, Ars408Config(require_quality=False, require_extended=False))
    assert not st.ego_compensated


@pytest.fixture(scope="module")
def first_40_cycles(log_messages):
    msgs = log_messages[:_cycle_starts(log_messages)[40]]
    _, clean = _decode_all(msgs)
    return msgs, {c.meas_counter: c for c in clean}


@settings(max_examples=40, deadline=None)
@given(data=st.data())
def test_mangled_streams_never_emit_a_wrong_cycle(first_40_cycles, data):
    """Delete, repeat or truncate random messages of the first 40 cycles: the decoder raises
    nothing, and every cycle it emits has exactly its announced number of distinct objects
    whose positions equal the untouched decode of that cycle."""
    msgs, by_mc = first_40_cycles
    n = len(msgs)
    deleted = set(data.draw(st.lists(st.integers(0, n - 1), max_size=6)))
    repeated = set(data.draw(st.lists(st.integers(0, n - 1), max_size=3)))
    truncated = set(data.draw(st.lists(st.integers(0, n - 1), max_size=3)))
    stream = []
    for k, m in enumerate(msgs):
        if k in deleted:
            continue
        if k in truncated:
            m = can.Message(arbitration_id=m.arbitration_id, data=m.data[:2], is_extended_id=False,
                            timestamp=m.timestamp)
        stream.append(m)
        if k in repeated:
            stream.append(m)
    dec, cycles = _decode_all(stream)
    for c in cycles:
        assert len(c.tracks) == c.n_announced == len(np.unique(c.tracks.track_id))
        ref = by_mc[c.meas_counter]
        assert c.tracks.track_id.tolist() == ref.tracks.track_id.tolist()
        np.testing.assert_array_equal(c.tracks.x, ref.tracks.x)
        np.testing.assert_array_equal(c.tracks.y, ref.tracks.y)
    touched = deleted | repeated | truncated
    if not touched:
        assert len(cycles) == 40
    # every cycle is accounted for, emitted or dropped with a reason: a deleted 0x60A makes its
    # cycle vanish into the previous one, a repeated 0x60A opens one more (empty) cycle
    status = {k for k, m in enumerate(msgs) if m.arbitration_id == 0x60A}
    n_cycle_drops = sum(v for r, v in dec.dropped.items() if r.startswith("cycle dropped"))
    assert len(cycles) + n_cycle_drops == 40 - len(deleted & status) + len((repeated - deleted) & status)


# -- (c) slcan over a socat pty pair, across processes ---------------------------------------
@pytest.fixture
def pty_pair(tmp_path):
    if shutil.which("socat") is None:
        pytest.skip("socat is not installed (`make test` installs it: apt-get install socat); "
                    "the cross-process slcan test needs a pty pair")
    a, b = tmp_path / "ptyA", tmp_path / "ptyB"
    proc = subprocess.Popen(["socat", "-d", "-d", f"pty,raw,echo=0,link={a}", f"pty,raw,echo=0,link={b}"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 5.0
    while not (a.exists() and b.exists()):
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            pytest.fail(f"socat did not create the pty pair: {proc.stderr.read().decode(errors='replace')}")
        time.sleep(0.02)
    yield a, b
    proc.terminate()
    try:
        proc.wait(timeout=5)
    except subprocess.TimeoutExpired:
        proc.kill()


def test_slcan_across_processes_with_can_player(pty_pair, log_path, expected_cycles):
    a, b = pty_pair
    cfg = CanConfig(interface="slcan", channel=str(b), bus_kwargs=(("sleep_after_open", 0),),
                    radar=Ars408Config(cycle_timeout_s=5.0), max_ready_cycles=1024)
    with CanSource(cfg) as source:
        env = dict(os.environ)
        player = subprocess.Popen(
            [sys.executable, "-m", "can.player", "--bus-kwargs", "sleep_after_open=0", "-i", "slcan", "-c", str(a),
             "--ignore-timestamps", str(log_path)],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)
        try:
            frames = _drain(source, len(expected_cycles), 60.0)
            out, err = player.communicate(timeout=30)
        finally:
            if player.poll() is None:
                player.kill()
    assert player.returncode == 0, err.decode(errors="replace")
    # slcan carries no timestamps: frame times are receive times, so t is not compared
    _check_frames_against_log(frames, expected_cycles, check_t=False)
    assert sum(source.dropped.values()) == 0, source.dropped


def test_source_counts_decoder_and_queue_drops_in_one_counter():
    """The decoder counts into the source's ``dropped``; a full cycle queue drops the oldest
    cycle, counted there too. One 0x60A with 0 objects closes the open cycle and emits an empty
    one in the same feed: with max_ready_cycles=1 the first is dropped."""
    from transports.can_ars408 import CycleQueue

    db = cantools.database.load_file(str(default_dbc_path()), encoding="latin-1", strict=False)
    channel = f"ars408-{uuid.uuid4().hex}"
    radar = Ars408Config(cycle_timeout_s=5.0, require_quality=True, require_extended=True)
    with CanSource(interface="virtual", channel=channel, radar=radar, max_ready_cycles=1) as source:
        assert source.decoder.dropped is source.dropped
        with can.Bus(interface="virtual", channel=channel) as sender:
            general = dict(Obj_ID=3, Obj_DistLong=10.0, Obj_DistLat=-1.0, Obj_VrelLong=0.0, Obj_VrelLat=0.0,
                           Obj_DynProp=1, Obj_RCS=0.0)
            sender.send(_msg(db, 0x60B, **general))                       # no open cycle: dropped
            sender.send(_msg(db, 0x60A, Obj_NofObjects=1, Obj_MeasCounter=7, Obj_InterfaceVersion=0))
            sender.send(_msg(db, 0x60B, **general))                       # waits for 0x60C/0x60D
            sender.send(_msg(db, 0x60A, Obj_NofObjects=0, Obj_MeasCounter=8, Obj_InterfaceVersion=0))
            f = source.recv(timeout=2.0)
    assert f is not None and len(f) == 0 and f.seq == 0                  # the empty cycle survived
    assert source.dropped == {"message dropped: 0x60b with no open cycle (no 0x60A before it)": 1,
                              CycleQueue.FULL: 1}


def test_can_source_misspelt_option():
    from hit.errors import ConfigError

    with pytest.raises(ConfigError, match=r"CanSource: unknown option \['max_ready_cycle'\].*'max_ready_cycles'"):
        CanSource(max_ready_cycle=3)
