"""Zenoh transport on loopback through an embedded router: one process, and two processes.
Real zenoh sessions (no mocks); multicast scouting off; free ports picked by the test."""
from __future__ import annotations

import json
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from hit.errors import ConfigError, TransportUnavailable
from transports import wire
from transports.frames import Diagnostics, PredictionFrame
from transports.zenoh_io import (
    EmbeddedRouter, ZenohConfig, ZenohSink, ZenohSource, build_config, open_session, pick_free_port,
)

# The frames both processes build (the child gets this source text, the test execs it too).
MAKE_FRAMES = textwrap.dedent("""
    import numpy as np
    from transports.frames import TrackFrame

    def make_frame(k):
        rng = np.random.default_rng(k)
        n = 1 + k % 7
        return TrackFrame.from_rows("radar-front", 1000.0 + 0.075 * k, k, track_id=np.arange(n) * 3 + k,
                                    x=rng.normal(size=n), y=rng.uniform(0, 80, n), vx=rng.normal(size=n),
                                    vy=rng.normal(size=n), length=np.where(rng.random(n) < .5, np.nan, 4.5))
""")
_ns: dict = {}
exec(MAKE_FRAMES, _ns)
make_frame = _ns["make_frame"]


def test_config_builder_enforces_network_rules():
    cfg = ZenohConfig(mode="client", connect=("tcp/127.0.0.1:7999",))
    z = build_config(cfg)
    assert json.loads(z.get_json("scouting/multicast/enabled")) is False
    assert json.loads(z.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7999"]
    assert json.loads(z.get_json("listen/endpoints")) == []
    assert json.loads(z.get_json("mode")) == "client"
    peer = build_config(ZenohConfig(mode="peer", connect=(), listen=("tcp/[::1]:7998",)))
    assert json.loads(peer.get_json("scouting/multicast/enabled")) is False
    assert json.loads(peer.get_json("listen/endpoints")) == ["tcp/[::1]:7998"]
    # refusal test: ZenohConfig must reject these before any session exists (nothing is opened)
    for bad in ("tcp/0.0.0.0:7447", "tcp/192.168.1.4:7447", "udp/127.0.0.1:7447", "tcp/localhost:7447",
                "tcp/127.0.0.1"):
        with pytest.raises(ConfigError, match="only loopback"):
            ZenohConfig(connect=(bad,))
    with pytest.raises(ConfigError, match="needs at least one connect"):
        ZenohConfig(mode="client", connect=())
    with pytest.raises(ConfigError, match="peer' needs connect or listen"):
        ZenohConfig(mode="peer", connect=(), listen=())
    with pytest.raises(ConfigError, match=r"ZenohConfig\.mode='broker': must be one of"):
        ZenohConfig(mode="broker")


def test_client_without_router_fails_clearly():
    cfg = ZenohConfig(mode="client", connect=(f"tcp/127.0.0.1:{pick_free_port()}",), connect_timeout_ms=300)
    with pytest.raises(TransportUnavailable, match="failed to open"):
        open_session(cfg)


@pytest.fixture(scope="module")
def router():
    with EmbeddedRouter(pick_free_port()) as r:
        yield r


@pytest.mark.parametrize("wire_format", ["binary", "json"])
def test_pub_sub_through_embedded_router(router, wire_format):
    cfg = router.client_config(wire_format=wire_format, node="edge-test")
    sent = [make_frame(k) for k in range(25)]
    with ZenohSource(cfg) as source, ZenohSink(cfg) as sink:
        assert sink.wait_for_subscribers(sink.key_for(sent[0]), timeout=5.0)
        for f in sent:
            sink.send(f)
        got = []
        deadline = time.monotonic() + 10.0
        while len(got) < len(sent) and time.monotonic() < deadline:
            f = source.recv(timeout=0.5)
            if f is not None:
                got.append(f)
    assert got == sent
    assert sum(source.dropped.values()) == 0


def test_predictions_and_diagnostics_keys(router):
    """Predictions on hit/predictions/<source>, diagnostics on hit/diagnostics/<node>, read by a
    plain zenoh subscriber and decoded with the wire format."""
    cfg = router.client_config(node="edge-7")
    rng = np.random.default_rng(3)
    pred = PredictionFrame("radar-front", 1000.0, 12, track_id=[3, 4], t_obj=[1000.0, 999.9],
                           cv_fallback=[False, True], n_modes=[9, 1], probs=rng.random((2, 9)),
                           points=rng.random((2, 9, 25, 5)))
    diag = Diagnostics("edge-7", "radar-front", 12, 1000.0, 2.5, 75.0, True, 2, 2, {}, {"nan state": 1})
    got = []
    with open_session(cfg) as s:
        sub = s.declare_subscriber("hit/**", lambda smp: got.append((str(smp.key_expr), smp.payload.to_bytes())))
        with ZenohSink(cfg) as sink:
            for frame in (pred, diag):
                assert sink.wait_for_subscribers(sink.key_for(frame), timeout=5.0)
                sink.send(frame)
            deadline = time.monotonic() + 5.0
            while len(got) < 2 and time.monotonic() < deadline:
                time.sleep(0.01)
        sub.undeclare()
    keys = dict(got)
    assert set(keys) == {"hit/predictions/radar-front", "hit/diagnostics/edge-7"}
    assert wire.decode(keys["hit/predictions/radar-front"]) == pred
    assert wire.decode(keys["hit/diagnostics/edge-7"]) == diag


def test_undecodable_payloads_are_counted(router):
    cfg = router.client_config()
    with ZenohSource(cfg) as source, open_session(cfg) as s:
        pub = s.declare_publisher("hit/tracks/noise")
        deadline = time.monotonic() + 5.0
        while not pub.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.005)
        pub.put(b"HITW not a frame")
        pub.put(wire.encode(make_frame(1)))
        f = source.recv(timeout=5.0)
        pub.undeclare()
    assert f == make_frame(1)
    assert source.dropped == {"undecodable payload": 1}


def test_peer_mode_on_loopback():
    """Two peers, no router: one listens on a loopback port, the other connects to it."""
    port = pick_free_port()
    listen = ZenohConfig(mode="peer", connect=(), listen=(f"tcp/127.0.0.1:{port}",))
    dial = ZenohConfig(mode="peer", connect=(f"tcp/127.0.0.1:{port}",), listen=())
    with ZenohSource(listen) as source, ZenohSink(dial) as sink:
        assert sink.wait_for_subscribers(sink.key_for(make_frame(0)), timeout=5.0)
        for k in range(5):
            sink.send(make_frame(k))
        got = [source.recv(timeout=5.0) for _ in range(5)]
    assert got == [make_frame(k) for k in range(5)]


def test_slow_consumer_sheds_oldest(router):
    cfg = router.client_config(queue_size=4)
    with ZenohSource(cfg) as source, ZenohSink(cfg) as sink:
        assert sink.wait_for_subscribers(sink.key_for(make_frame(0)), timeout=5.0)
        for k in range(12):
            sink.send(make_frame(k))
        deadline = time.monotonic() + 5.0
        while sum(source.dropped.values()) < 8 and time.monotonic() < deadline:
            time.sleep(0.01)
        got = [source.recv(timeout=0.2) for _ in range(5)]
    assert got[:4] == [make_frame(k) for k in range(8, 12)] and got[4] is None
    assert source.dropped == {"receive queue full: oldest dropped": 8}


CHILD = textwrap.dedent("""
    import sys
    from transports.zenoh_io import ZenohConfig, ZenohSink
    {make_frames}
    endpoint, n = sys.argv[1], int(sys.argv[2])
    cfg = ZenohConfig(mode="client", connect=(endpoint,))
    with ZenohSink(cfg) as sink:
        first = make_frame(0)
        if not sink.wait_for_subscribers(sink.key_for(first), timeout=10.0):
            sys.exit("no subscriber matched within 10 s")
        for k in range(n):
            sink.send(make_frame(k))
    print("sent", n)
""")


def test_two_processes_child_publishes(router):
    n = 40
    cfg = router.client_config()
    code = CHILD.format(make_frames=MAKE_FRAMES)
    with ZenohSource(cfg) as source:
        child = subprocess.Popen([sys.executable, "-c", code, router.endpoint, str(n)],
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            got = []
            deadline = time.monotonic() + 30.0
            while len(got) < n and time.monotonic() < deadline:
                f = source.recv(timeout=0.5)
                if f is not None:
                    got.append(f)
            out, err = child.communicate(timeout=20)
        finally:
            if child.poll() is None:
                child.kill()
    assert child.returncode == 0, err
    assert out.strip() == f"sent {n}"
    assert got == [make_frame(k) for k in range(n)]


def test_replay_publisher_process_sends_the_ars408_log(router, ars408_log):
    """`python -m transports.publish LOG` in a child process -> router -> this subscriber:
    every complete radar cycle arrives, in order, equal to a local replay of the same log."""
    from transports.replay import CanLogReplaySource

    log = ars408_log
    with CanLogReplaySource(log) as local:
        expected = list(local)
    assert len(expected) == 515
    cfg = router.client_config(queue_size=2048)
    with ZenohSource(cfg) as source:
        child = subprocess.Popen([sys.executable, "-m", "transports.publish", str(log), "--connect", router.endpoint,
                                  "--wait-subscriber", "10"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            got = []
            deadline = time.monotonic() + 30.0
            while len(got) < len(expected) and time.monotonic() < deadline:
                f = source.recv(timeout=0.5)
                if f is not None:
                    got.append(f)
            out, err = child.communicate(timeout=20)
        finally:
            if child.poll() is None:
                child.kill()
    assert child.returncode == 0, err
    assert "published 515 frames" in out
    assert got == expected


def test_publisher_shard_option_puts_on_the_shards_key(router, ars408_log):
    """`python -m transports.publish LOG --shard east`: the frames arrive on hit/tracks/east/<source>
    (a source subscribed to shard east gets them, one subscribed to shard west gets none)."""
    with ZenohSource(router.client_config(shards=("east",))) as east, \
            ZenohSource(router.client_config(shards=("west",))) as west:
        child = subprocess.Popen([sys.executable, "-m", "transports.publish", str(ars408_log), "--connect",
                                  router.endpoint, "--max-frames", "20", "--wait-subscriber", "10", "--shard", "east"],
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            got = []
            deadline = time.monotonic() + 30.0
            while len(got) < 20 and time.monotonic() < deadline:
                f = east.recv(timeout=0.5)
                if f is not None:
                    got.append(f)
            out, err = child.communicate(timeout=20)
        finally:
            if child.poll() is None:
                child.kill()
        assert child.returncode == 0, err
        assert len(got) == 20 and west.recv(timeout=0.5) is None
        assert {east.shard_of[f.source] for f in got} == {"east"}
