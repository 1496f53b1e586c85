"""Zenoh transport (eclipse-zenoh 1.x): track frames in, predictions and diagnostics out.

Key expressions (configurable in ``ZenohConfig``):

- sources subscribe on ``tracks_key`` (default ``hit/tracks/**``);
- track publishers (replay) put on ``hit/tracks/<source>``;
- predictions go to ``hit/predictions/<source>``, diagnostics to ``hit/diagnostics/<node>``.

Payloads are ``transports.wire`` messages (binary by default, JSON with
``wire_format="json"``; the Zenoh encoding is ``application/octet-stream`` resp.
``application/json``). Network rules (DEVELOPERS.md) are enforced by ``build_config``:
multicast scouting is always off, every endpoint must be ``tcp/127.0.0.1:PORT`` or
``tcp/[::1]:PORT`` (anything else raises ``ConfigError``), and the listen / connect lists
are always written explicitly (so a peer never listens on all interfaces by default).
Sessions routed through a router use ``mode="client"``.

``EmbeddedRouter(port)`` is a Zenoh session in router mode listening on
``tcp/127.0.0.1:PORT`` inside this process (what the demo starts); clients connect to
``router.endpoint``.

Publishing uses Zenoh's default congestion control for ``put`` (drop when the network
queue is congested, so a slow consumer never blocks the runtime); such drops happen inside
Zenoh and are not counted here. Receiving: a callback copies each payload into a bounded
queue (``queue_size``); when it is full the oldest payload is dropped and counted in
``dropped["receive queue full: oldest dropped"]``; payloads are decoded in ``recv``.
"""
from __future__ import annotations

import json
import re
import socket
import time
from dataclasses import dataclass

from hit.errors import ConfigError, TransportUnavailable

from . import wire
from .base import DropOldestQueue, OutFrame, Sink, Source, checked_replace
from .frames import Diagnostics, PredictionFrame, TrackFrame

MODES = ("peer", "client", "router")
_ENDPOINT = re.compile(r"^tcp/(127\.0\.0\.1|\[::1\]):(\d{1,5})$")
_KEY_CHUNK = re.compile(r"^[^/*$?#\s]+$")


@dataclass(frozen=True)
class ZenohConfig:
    """How to reach Zenoh and which keys to use.

    mode: "peer" | "client" | "router"; connect / listen: endpoints ``tcp/127.0.0.1:PORT``
    (client needs connect, router needs listen, peer needs at least one of them);
    connect_timeout_ms: how long ``open`` tries to reach ``connect`` endpoints;
    tracks_key: what a source subscribes to; *_prefix: where publishers put;
    node: this node's name (diagnostics key); wire_format: "binary" | "json";
    queue_size: received payloads buffered per source (oldest dropped past it).
    """

    mode: str = "client"
    connect: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    listen: tuple[str, ...] = ()
    connect_timeout_ms: int = 3000
    tracks_key: str = "hit/tracks/**"
    tracks_prefix: str = "hit/tracks"
    predictions_prefix: str = "hit/predictions"
    diagnostics_prefix: str = "hit/diagnostics"
    node: str = "hit-edge"
    wire_format: str = "binary"
    queue_size: int = 256

    def __post_init__(self) -> None:
        object.__setattr__(self, "connect", tuple(self.connect))
        object.__setattr__(self, "listen", tuple(self.listen))
        if self.mode not in MODES:
            raise ConfigError(f"ZenohConfig.mode must be one of {MODES}, got {self.mode!r}")
        for e in (*self.connect, *self.listen):
            check_endpoint(e)
        if self.mode == "client" and not self.connect:
            raise ConfigError("ZenohConfig: mode 'client' needs at least one connect endpoint (the router)")
        if self.mode == "router" and not self.listen:
            raise ConfigError("ZenohConfig: mode 'router' needs at least one listen endpoint")
        if self.mode == "peer" and not (self.connect or self.listen):
            raise ConfigError("ZenohConfig: mode 'peer' needs connect or listen endpoints "
                              "(multicast scouting is off, so a peer without endpoints finds nobody)")
        if self.wire_format not in ("binary", "json"):
            raise ConfigError(f"ZenohConfig.wire_format must be 'binary' or 'json', got {self.wire_format!r}")
        if self.queue_size < 1:
            raise ConfigError(f"ZenohConfig.queue_size must be >= 1, got {self.queue_size}")
        if self.connect_timeout_ms < 0:
            raise ConfigError(f"ZenohConfig.connect_timeout_ms must be >= 0, got {self.connect_timeout_ms}")
        if not _KEY_CHUNK.match(self.node):
            raise ConfigError(f"ZenohConfig.node {self.node!r} must be one key chunk (no '/', '*', '$', '?', '#')")


def check_endpoint(endpoint: str) -> str:
    """Accept only loopback TCP endpoints ``tcp/127.0.0.1:PORT`` / ``tcp/[::1]:PORT``."""
    m = _ENDPOINT.match(endpoint)
    if not m or not 0 <= int(m.group(2)) <= 65535:
        raise ConfigError(f"zenoh endpoint {endpoint!r} refused: only loopback TCP endpoints "
                          "'tcp/127.0.0.1:PORT' or 'tcp/[::1]:PORT' are allowed (DEVELOPERS.md network rules)")
    return endpoint


def build_config(cfg: ZenohConfig):
    """A ``zenoh.Config`` from ``cfg``: mode, explicit listen/connect endpoints, multicast
    scouting off, connect timeout. Raises TransportUnavailable if zenoh is missing."""
    zenoh = _zenoh()
    z = zenoh.Config()
    z.insert_json5("mode", json.dumps(cfg.mode))
    z.insert_json5("scouting/multicast/enabled", "false")
    z.insert_json5("connect/endpoints", json.dumps(list(cfg.connect)))
    z.insert_json5("listen/endpoints", json.dumps(list(cfg.listen)))
    z.insert_json5("connect/timeout_ms", str(int(cfg.connect_timeout_ms)))
    return z


def _zenoh():
    try:
        import zenoh
    except ImportError as exc:
        raise TransportUnavailable(f"the zenoh transport needs eclipse-zenoh: {exc}") from exc
    return zenoh


def open_session(cfg: ZenohConfig):
    """An open ``zenoh.Session`` for ``cfg``; failures raise TransportUnavailable naming the
    mode and endpoints."""
    zenoh = _zenoh()
    try:
        return zenoh.open(build_config(cfg))
    except zenoh.ZError as exc:
        raise TransportUnavailable(f"zenoh session (mode {cfg.mode}, connect {list(cfg.connect)}, "
                                   f"listen {list(cfg.listen)}) failed to open: {exc}") from exc


def pick_free_port(host: str = "127.0.0.1") -> int:
    """A TCP port free on loopback right now (the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def _key_chunk(name: str, what: str) -> str:
    if not _KEY_CHUNK.match(name):
        raise ConfigError(f"{what} {name!r} cannot be a zenoh key chunk (no '/', '*', '$', '?', '#', spaces)")
    return name


class EmbeddedRouter:
    """A Zenoh router inside this process, listening on ``tcp/127.0.0.1:port`` (port 0:
    a free one is picked). Use as a context manager; ``endpoint`` is what clients connect to."""

    def __init__(self, port: int = 0, host: str = "127.0.0.1"):
        self.port = int(port) or pick_free_port(host)
        host_part = f"[{host}]" if ":" in host else host
        self.endpoint = check_endpoint(f"tcp/{host_part}:{self.port}")
        self.config = ZenohConfig(mode="router", connect=(), listen=(self.endpoint,))
        self.session = None

    def open(self) -> EmbeddedRouter:
        if self.session is None:
            self.session = open_session(self.config)
        return self

    def close(self) -> None:
        if self.session is not None:
            self.session.close()
            self.session = None

    def client_config(self, **fields_) -> ZenohConfig:
        """A client ``ZenohConfig`` connected to this router (other fields as given)."""
        return ZenohConfig(mode="client", connect=(self.endpoint,), listen=(), **fields_)

    def __enter__(self) -> EmbeddedRouter:
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()


class ZenohSource(Source):
    """Track frames from ``tracks_key``. ``session``: share an open session (not closed
    here); otherwise one is opened from the config. Payloads that do not decode or are not
    track frames are dropped and counted by reason."""

    def __init__(self, config: ZenohConfig | None = None, *, session=None, **overrides):
        self.config = checked_replace(config or ZenohConfig(), overrides, "ZenohSource")
        super().__init__(f"zenoh:{self.config.tracks_key}")
        self._session, self._own = session, session is None
        self._sub = None
        self._queue = DropOldestQueue(self.config.queue_size, what="ZenohConfig.queue_size")

    def _on_sample(self, sample) -> None:  # runs on a zenoh thread: copy and queue only
        if not self._queue.put(sample.payload.to_bytes()):
            self.drop("receive queue full: oldest dropped")

    def _open(self) -> None:
        if self._session is None:
            self._session = open_session(self.config)
        self._sub = self._session.declare_subscriber(self.config.tracks_key, self._on_sample)

    def _close(self) -> None:
        if self._sub is not None:
            self._sub.undeclare()
        if self._own and self._session is not None:
            self._session.close()

    def _recv(self, timeout: float | None) -> TrackFrame | None:
        return self._recv_from(self._queue, timeout)


class ZenohSink(Sink):
    """Publishes predictions on ``<predictions_prefix>/<source>``, diagnostics on
    ``<diagnostics_prefix>/<node>`` and track frames on ``<tracks_prefix>/<source>``.
    Publishers are declared once per key and kept."""

    def __init__(self, config: ZenohConfig | None = None, *, session=None, **overrides):
        self.config = checked_replace(config or ZenohConfig(), overrides, "ZenohSink")
        super().__init__(f"zenoh:{self.config.node}")
        self._session, self._own = session, session is None
        self._pubs: dict[str, object] = {}
        self._encoding = None

    def key_for(self, frame: OutFrame) -> str:
        """The key expression ``frame`` is published on."""
        c = self.config
        if isinstance(frame, PredictionFrame):
            return f"{c.predictions_prefix}/{_key_chunk(frame.source, 'source id')}"
        if isinstance(frame, Diagnostics):
            return f"{c.diagnostics_prefix}/{_key_chunk(frame.node, 'node name')}"
        return f"{c.tracks_prefix}/{_key_chunk(frame.source, 'source id')}"

    def _open(self) -> None:
        zenoh = _zenoh()
        if self._session is None:
            self._session = open_session(self.config)
        self._encoding = (zenoh.Encoding.APPLICATION_JSON if self.config.wire_format == "json"
                          else zenoh.Encoding.APPLICATION_OCTET_STREAM)

    def publisher(self, key: str):
        """The (cached) zenoh publisher of ``key``."""
        pub = self._pubs.get(key)
        if pub is None:
            pub = self._session.declare_publisher(key, encoding=self._encoding)
            self._pubs[key] = pub
        return pub

    def wait_for_subscribers(self, key: str, timeout: float) -> bool:
        """Block until a subscriber matches ``key`` (True) or ``timeout`` s pass (False)."""
        pub = self.publisher(key)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if pub.matching_status.matching:
                return True
            time.sleep(0.005)
        return bool(pub.matching_status.matching)

    def _send(self, frame: OutFrame) -> None:
        self.publisher(self.key_for(frame)).put(wire.encode(frame, self.config.wire_format))

    def _close(self) -> None:
        for pub in self._pubs.values():
            pub.undeclare()
        self._pubs.clear()
        if self._own and self._session is not None:
            self._session.close()
