"""Zenoh transport (eclipse-zenoh 1.x): track frames in, predictions and diagnostics out.

Key expressions (configurable in ``ZenohConfig``):

- sources subscribe on ``tracks_key`` (default ``hit/tracks/**``);
- track publishers (replay) put on ``hit/tracks/<source>``;
- predictions go to ``hit/predictions/<source>``, diagnostics to ``hit/diagnostics/<node>``;
- shards (``ZenohConfig.shards``, docs/scale-out.md): tracks of shard S on
  ``hit/tracks/S/<source>``, its predictions on ``hit/predictions/S/<source>``.

Payloads are ``transports.wire`` messages (binary by default, JSON with
``wire_format="json"``; the Zenoh encoding is ``application/octet-stream`` resp.
``application/json``). Network rules (DEVELOPERS.md) are enforced by ``build_config``:
multicast scouting is always off, every endpoint must be ``tcp/127.0.0.1:PORT``,
``tcp/[::1]:PORT``, ``tls/127.0.0.1:PORT`` or ``tls/[::1]:PORT`` (anything else raises
``ConfigError``), and the listen / connect lists are always written explicitly (so a peer
never listens on all interfaces by default). Sessions routed through a router use
``mode="client"``.

TLS and mutual TLS (docs/security.md, "Links (TLS)"): ``tls/`` endpoints use zenoh's own TLS
link (rustls), configured from ``ZenohConfig.tls`` (a ``TlsFiles``: CA, certificate, key,
``mtls``) into zenoh's ``transport/link/tls`` section (``root_ca_certificate``,
``listen_certificate`` / ``listen_private_key`` for a listener, ``connect_certificate`` /
``connect_private_key`` for a dialler, ``enable_mtls``). With ``mtls`` a router accepts only
clients presenting a certificate of the CA, and refuses to mix in plain ``tcp/`` endpoints
(they would bypass it). ``access_control``: a router may carry Zenoh's access control (ACL)
section, e.g. the shipped policy of ``transports.acl``.

``EmbeddedRouter(port)`` is a Zenoh session in router mode listening on
``tcp/127.0.0.1:PORT`` (or ``tls/...`` with ``tls=``) inside this process (what the demo
starts); clients connect to ``router.endpoint``.

Publishing uses Zenoh's default congestion control for ``put`` (drop when the network
queue is congested, so a slow consumer never blocks the runtime); such drops happen inside
Zenoh and are not counted here. Receiving: a callback copies each payload into a bounded
queue (``queue_size``); when it is full the oldest payload is dropped and counted in
``dropped["receive queue full: oldest dropped"]``; payloads are decoded in ``recv``.

Router loss and reconnection
----------------------------
Zenoh itself reconnects a client whose router went away: the session stays open, the
client retries the ``connect`` endpoints with a backoff (``retry_period_init_ms``, times
``retry_increase_factor`` per failed try, at most ``retry_period_max_ms``; written into the
zenoh config as ``connect/retry``) and re-declares its subscribers and publishers on the new
router, so frames resume by themselves (tested with a router process killed and restarted,
tests/test_reliability_faults.py). What is lost while the router is down is reported, not
retried: ``put`` while disconnected does not raise and the sample is gone.

- ``LinkMonitor`` (every ``ZenohSource`` / ``ZenohSink`` has one, ``.link``) listens to the
  session's transport events: ``connected``; each loss of the last transport is a
  ``LinkOutage`` (monotonic times, ``duration_s``; ``outages``), counted in the endpoint's
  ``counts["link lost"]`` / ``counts["link restored"]`` and logged (logger ``hit_edge.zenoh``).
  A ``ZenohSink`` sending with no link counts the frame in ``dropped["sent with no zenoh
  link (router/peer down): lost"]`` (it is still handed to zenoh).
- ``ZenohSource`` checks each source's ``seq`` and arrival times: a frame whose ``seq`` is not
  the previous one + 1, or that arrives more than ``gap_report_s`` after the previous frame
  of its source, closes an ``InputGap`` (``gaps``; frames missed, frame-time and wall-time
  gap in s), counted in ``counts["input gaps"]``, ``counts["frames missed"]`` and
  ``counts["input gap ms"]`` (summed frame-time gaps, ms) and logged
  (at most one line per ``GAP_LOG_INTERVAL_S``, later ones summed). The frames after a gap
  are delivered as usual; the runtime's buffers see a time gap and restart those tracks.
"""
from __future__ import annotations

import json
import logging
import re
import socket
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path

from hit.config_checks import bad, check_fields, checked
from hit.errors import ConfigError, TransportUnavailable

from . import wire
from .base import DropOldestQueue, OutFrame, Sink, Source, checked_replace
from .frames import Diagnostics, PredictionFrame, TrackFrame

log = logging.getLogger("hit_edge.zenoh")

MODES = ("peer", "client", "router")
#: seconds between two log lines about input gaps (the ones in between are summed)
GAP_LOG_INTERVAL_S = 5.0
_ENDPOINT = re.compile(r"^(tcp|tls)/(127\.0\.0\.1|\[::1\]):(\d{1,5})$")
_KEY_CHUNK = re.compile(r"^[^/*$?#\s]+$")


@dataclass(frozen=True)
class TlsFiles:
    """The PEM files of a TLS link (``hit-edge certs`` writes them).

    ca: the CA certificate every peer's certificate must chain to (zenoh's
    ``root_ca_certificate``); cert / key: this node's certificate and private key (a router
    listening on ``tls/`` needs them; a client needs them with ``mtls``; either both or
    neither); mtls: mutual TLS -- a router asks every client for a certificate of ``ca`` and
    refuses the link without one; a client offers its certificate.
    """

    ca: str
    cert: str | None = None
    key: str | None = None
    mtls: bool = checked(False, choices=(False, True))

    def __post_init__(self) -> None:
        for name in ("ca", "cert", "key"):
            value = getattr(self, name)
            if value is not None:
                object.__setattr__(self, name, str(value))
        check_fields(self)
        if not self.ca:
            bad(self, "ca", "must name the CA certificate file (PEM)")
        if (self.cert is None) != (self.key is None):
            bad(self, "cert" if self.cert is None else "key", "cert and key come together (both or neither)")


@dataclass(frozen=True)
class ZenohConfig:
    """How to reach Zenoh and which keys to use.

    mode: "peer" | "client" | "router"; connect / listen: endpoints ``tcp/127.0.0.1:PORT``
    (client needs connect, router needs listen, peer needs at least one of them);
    connect_timeout_ms: how long ``open`` tries to reach ``connect`` endpoints;
    tracks_key: what a source subscribes to; *_prefix: where publishers put;
    node: this node's name (diagnostics key); wire_format: "binary" | "json";
    queue_size: received payloads buffered per source (oldest dropped past it);
    retry_period_init_ms / retry_period_max_ms / retry_increase_factor: Zenoh's reconnect
    backoff towards the connect endpoints (first wait, longest wait, growth per try);
    gap_report_s: a source's frames arriving further apart than this (s) are reported as
    an input gap even when no ``seq`` is missing;
    tls: the TLS files (``TlsFiles``) of ``tls/`` endpoints (needed by them; None: plain TCP);
    access_control: a router's Zenoh ACL section (a dict as zenoh's ``access_control``
    config, e.g. ``transports.acl.load_policy()``; None: no ACL); router mode only;
    shards: shard names (each one key chunk, distinct); when given, a source subscribes to
    ``<tracks_prefix>/<shard>/**`` of each shard instead of ``tracks_key`` and records the
    shard of every source it hears (``ZenohSource.shard_of``; see ``shard_tracks_key``).
    """

    mode: str = checked("client", choices=MODES)
    connect: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    listen: tuple[str, ...] = ()
    connect_timeout_ms: int = checked(3000, ge=0, unit="ms")
    tracks_key: str = "hit/tracks/**"
    tracks_prefix: str = "hit/tracks"
    predictions_prefix: str = "hit/predictions"
    diagnostics_prefix: str = "hit/diagnostics"
    node: str = "hit-edge"
    wire_format: str = checked("binary", choices=("binary", "json"))
    queue_size: int = checked(256, ge=1)
    retry_period_init_ms: int = checked(250, ge=1, unit="ms")
    retry_period_max_ms: int = 2000
    retry_increase_factor: float = checked(2.0, ge=1)
    gap_report_s: float = checked(1.0, gt=0, unit="s")
    tls: TlsFiles | None = None
    access_control: dict | None = None
    shards: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "connect", tuple(self.connect))
        object.__setattr__(self, "listen", tuple(self.listen))
        object.__setattr__(self, "shards", tuple(self.shards))
        check_fields(self)
        for shard in self.shards:
            if not isinstance(shard, str) or not _KEY_CHUNK.match(shard):
                bad(self, "shards", f"shard {shard!r} must be one key chunk (no '/', '*', '$', '?', '#', spaces)")
        if len(set(self.shards)) != len(self.shards):
            bad(self, "shards", f"names a shard twice: {list(self.shards)}")
        for e in (*self.connect, *self.listen):
            check_endpoint(e)
        if self.mode == "client" and not self.connect:
            bad(self, "connect", "mode 'client' needs at least one connect endpoint (the router)")
        if self.mode == "router" and not self.listen:
            bad(self, "listen", "mode 'router' needs at least one listen endpoint")
        if self.mode == "peer" and not (self.connect or self.listen):
            bad(self, "connect", "mode 'peer' needs connect or listen endpoints "
                "(multicast scouting is off, so a peer without endpoints finds nobody)")
        if self.retry_period_init_ms > self.retry_period_max_ms:
            bad(self, "retry_period_init_ms", f"must be <= retry_period_max_ms={self.retry_period_max_ms}")
        if not _KEY_CHUNK.match(self.node):
            bad(self, "node", "must be one key chunk (no '/', '*', '$', '?', '#')")
        self._check_tls()
        if self.access_control is not None and self.mode != "router":
            bad(self, "access_control", f"is enforced by the router; mode {self.mode!r} cannot carry it")

    def _check_tls(self) -> None:
        tls_eps = [e for e in (*self.connect, *self.listen) if e.startswith("tls/")]
        if tls_eps and self.tls is None:
            bad(self, "tls", f"endpoints {tls_eps} need the TLS files (TlsFiles: ca, cert, key)")
        if self.tls is None:
            return
        if not tls_eps:
            bad(self, "tls", "is set but no endpoint is 'tls/...': the link would not be encrypted")
        plain = self.mtls_plain_endpoints()
        if plain:
            bad(self, "tls", f"mtls=True with plain endpoints {plain}: they would let clients in without a certificate")
        if any(e.startswith("tls/") for e in self.listen) and self.tls.cert is None:
            bad(self, "tls", "a 'tls/' listen endpoint needs this node's cert and key")
        if self.tls.mtls and any(e.startswith("tls/") for e in self.connect) and self.tls.cert is None:
            bad(self, "tls", "mtls=True with 'tls/' connect endpoints needs this node's cert and key")

    def mtls_plain_endpoints(self) -> list[str]:
        """The ``tcp/`` endpoints of a config with mutual TLS (which would bypass it)."""
        if self.tls is None or not self.tls.mtls:
            return []
        return [e for e in (*self.connect, *self.listen) if e.startswith("tcp/")]


def check_endpoint(endpoint: str) -> str:
    """Accept only loopback TCP / TLS endpoints ``tcp|tls/127.0.0.1:PORT``, ``tcp|tls/[::1]:PORT``."""
    m = _ENDPOINT.match(endpoint)
    if not m or not 0 <= int(m.group(3)) <= 65535:
        raise ConfigError(f"zenoh endpoint {endpoint!r} refused: only loopback endpoints "
                          "'tcp/127.0.0.1:PORT', 'tcp/[::1]:PORT', 'tls/127.0.0.1:PORT' or 'tls/[::1]:PORT' "
                          "are allowed (DEVELOPERS.md network rules)")
    return endpoint


def add_tls_arguments(parser) -> None:
    """``--tls-ca``, ``--tls-cert``, ``--tls-key``, ``--mtls``: the TLS options of a command
    whose ``--connect`` endpoint may be ``tls/127.0.0.1:PORT`` (``tls_from_args`` reads them)."""
    g = parser.add_argument_group("TLS (for tls/127.0.0.1:PORT endpoints; docs/security.md)")
    g.add_argument("--tls-ca", metavar="CA.pem", help="CA certificate the router's certificate must chain to")
    g.add_argument("--tls-cert", metavar="CERT.pem", help="this node's certificate (its common name is its identity "
                   "for the router's access control; `hit-edge certs --client NAME`)")
    g.add_argument("--tls-key", metavar="KEY.pem", help="this node's private key (with --tls-cert)")
    g.add_argument("--mtls", action="store_true", help="mutual TLS: offer --tls-cert to the router")


def tls_from_args(args) -> TlsFiles | None:
    """The ``TlsFiles`` of ``add_tls_arguments``' options (None when --tls-ca is not given;
    --tls-cert / --tls-key / --mtls without --tls-ca is a ConfigError)."""
    if args.tls_ca is None:
        if args.tls_cert or args.tls_key or args.mtls:
            raise ConfigError("--tls-cert / --tls-key / --mtls need --tls-ca (the CA certificate)")
        return None
    return TlsFiles(args.tls_ca, args.tls_cert, args.tls_key, mtls=bool(args.mtls))


def tls_arguments(tls: TlsFiles | None) -> list[str]:
    """The command-line options (``add_tls_arguments``) that give a child process ``tls``."""
    if tls is None:
        return []
    out = ["--tls-ca", tls.ca]
    if tls.cert is not None:
        out += ["--tls-cert", tls.cert, "--tls-key", tls.key]
    return out + (["--mtls"] if tls.mtls else [])


def tls_section(cfg: ZenohConfig) -> dict:
    """Zenoh's ``transport/link/tls`` section for ``cfg`` ({} without TLS): the CA, this node's
    certificate and key as listener (``listen_*``) and/or dialler (``connect_*``), ``enable_mtls``."""
    t = cfg.tls
    if t is None:
        return {}
    out: dict = {"root_ca_certificate": t.ca, "enable_mtls": bool(t.mtls)}
    if t.cert is not None:
        if any(e.startswith("tls/") for e in cfg.listen):
            out.update(listen_certificate=t.cert, listen_private_key=t.key)
        if any(e.startswith("tls/") for e in cfg.connect):
            out.update(connect_certificate=t.cert, connect_private_key=t.key)
    return out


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
    z.insert_json5("connect/retry", json.dumps({"period_init_ms": int(cfg.retry_period_init_ms),
                                                "period_max_ms": int(cfg.retry_period_max_ms),
                                                "period_increase_factor": float(cfg.retry_increase_factor)}))
    tls = tls_section(cfg)
    for name in ("root_ca_certificate", "listen_certificate", "listen_private_key", "connect_certificate",
                 "connect_private_key"):
        if name in tls and not Path(tls[name]).is_file():
            raise ConfigError(f"ZenohConfig.tls: {name} {tls[name]}: no such file (`hit-edge certs --out DIR` writes them)")
    if tls:
        z.insert_json5("transport/link/tls", json.dumps(tls))
    if cfg.access_control is not None:
        try:
            z.insert_json5("access_control", json.dumps(cfg.access_control))
        except (zenoh.ZError, TypeError, ValueError) as exc:
            raise ConfigError(f"ZenohConfig.access_control refused by zenoh: {exc}") from exc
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


def shard_tracks_key(shard: str, tracks_prefix: str = "hit/tracks") -> str:
    """The key expression of a shard's track frames, ``<tracks_prefix>/<shard>/**`` (a shard's
    publishers put on ``<tracks_prefix>/<shard>/<source>``: a ``ZenohSink`` with
    ``tracks_prefix=shard_tracks_prefix(shard)``)."""
    return f"{shard_tracks_prefix(shard, tracks_prefix)}/**"


def shard_tracks_prefix(shard: str, tracks_prefix: str = "hit/tracks") -> str:
    """Where a shard's track publishers put: ``<tracks_prefix>/<shard>``."""
    return f"{tracks_prefix}/{_key_chunk(shard, 'shard name')}"


def shard_predictions_prefix(shard: str, predictions_prefix: str = "hit/predictions") -> str:
    """Where the predictions of a shard go: ``<predictions_prefix>/<shard>`` (then ``/<source>``)."""
    return f"{predictions_prefix}/{_key_chunk(shard, 'shard name')}"


def _key_chunk(name: str, what: str) -> str:
    if not _KEY_CHUNK.match(name):
        raise ConfigError(f"{what} {name!r} cannot be a zenoh key chunk (no '/', '*', '$', '?', '#', spaces)")
    return name


class EmbeddedRouter:
    """A Zenoh router inside this process, listening on ``tcp/127.0.0.1:port`` (port 0:
    a free one is picked), or ``tls/127.0.0.1:port`` when ``tls`` (a ``TlsFiles`` with the
    router's cert and key; ``mtls=True``: clients must present a certificate of the CA) is
    given. ``access_control``: Zenoh's ACL section the router enforces (e.g.
    ``transports.acl.load_policy()``). Use as a context manager; ``endpoint`` is what clients
    connect to."""

    def __init__(self, port: int = 0, host: str = "127.0.0.1", *, tls: TlsFiles | None = None,
                 access_control: dict | None = None):
        self.port = int(port) or pick_free_port(host)
        host_part = f"[{host}]" if ":" in host else host
        scheme = "tls" if tls is not None else "tcp"
        self.endpoint = check_endpoint(f"{scheme}/{host_part}:{self.port}")
        self.config = ZenohConfig(mode="router", connect=(), listen=(self.endpoint,), tls=tls,
                                  access_control=access_control)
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
        """A client ``ZenohConfig`` connected to this router (other fields as given; a TLS
        client passes ``tls=TlsFiles(ca, its cert, its key, mtls=...)``)."""
        return ZenohConfig(mode="client", connect=(self.endpoint,), listen=(), **fields_)

    def __enter__(self) -> EmbeddedRouter:
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()


@dataclass(frozen=True)
class LinkOutage:
    """The session had no transport (router / peer) from ``lost_at`` to ``restored_at``
    (``time.monotonic()`` s; ``restored_at`` None while still down)."""

    lost_at: float
    restored_at: float | None = None

    @property
    def duration_s(self) -> float:
        """Seconds without a link (so far, if still down)."""
        end = time.monotonic() if self.restored_at is None else self.restored_at
        return end - self.lost_at


class LinkMonitor:
    """Follows a zenoh session's transports through its transport-events listener (called on
    a zenoh thread; state behind a lock). ``counts``: the owner's Counter, where "link lost" /
    "link restored" are counted; ``name``: for log lines."""

    def __init__(self, session, counts, name: str):
        self.name, self._counts = name, counts
        self._lock = threading.Lock()
        self._transports: set[str] = set()
        self._seen_link = False
        self.outages: list[LinkOutage] = []
        self._listener = None
        try:
            self._listener = session.info.declare_transport_events_listener(self._on_event, history=True)
        except Exception as exc:  # an older zenoh without transport events: poll instead
            log.info("%s: no zenoh transport events (%s); polling the router list", name, exc)
            self._session = session
        else:
            self._session = None

    def _on_event(self, event) -> None:
        zid = str(event.transport.zid)
        up = str(event.kind).endswith("PUT")
        with self._lock:
            self._update(zid, up)

    def _update(self, zid: str, up: bool) -> None:
        was = bool(self._transports)
        (self._transports.add if up else self._transports.discard)(zid)
        now_up = bool(self._transports)
        if was and not now_up:
            self.outages.append(LinkOutage(time.monotonic()))
            self._counts["link lost"] += 1
            log.warning("%s: zenoh link lost (no router/peer); zenoh retries the connect endpoints", self.name)
        elif now_up and not was and self._seen_link:
            last = self.outages[-1] if self.outages else None
            if last is not None and last.restored_at is None:
                self.outages[-1] = LinkOutage(last.lost_at, time.monotonic())
                self._counts["link restored"] += 1
                log.warning("%s: zenoh link restored after %.2f s", self.name, self.outages[-1].duration_s)
        self._seen_link = self._seen_link or now_up

    def _poll(self) -> None:
        if self._session is None:
            return
        try:
            zids = {str(z) for z in self._session.info.routers_zid()} | {str(z) for z in self._session.info.peers_zid()}
        except Exception:  # a closed session
            return
        with self._lock:
            for z in zids - self._transports:
                self._update(z, True)
            for z in self._transports - zids:
                self._update(z, False)

    @property
    def connected(self) -> bool:
        """At least one transport (a router, or a peer) is up."""
        self._poll()
        with self._lock:
            return bool(self._transports)

    def close(self) -> None:
        if self._listener is not None:
            try:
                self._listener.undeclare()
            except Exception:  # the session may already be closed
                pass
            self._listener = None


@dataclass(frozen=True)
class InputGap:
    """Frames of ``source`` stopped and resumed: the last frame before had ``last_seq`` at
    ``last_t``, the first after has ``seq`` at ``t`` (source clock, s). ``missed``: frames
    never received (``seq - last_seq - 1``; 0 when ``seq`` went back -- a restarted
    publisher, ``seq_restarted``); ``frame_time_gap_s`` = t - last_t; ``arrival_gap_s``:
    wall time between the two arrivals (s)."""

    source: str
    last_seq: int
    seq: int
    last_t: float
    t: float
    missed: int
    arrival_gap_s: float
    seq_restarted: bool = False

    @property
    def frame_time_gap_s(self) -> float:
        return self.t - self.last_t


class ZenohSource(Source):
    """Track frames from ``tracks_key`` (or, with ``config.shards``, from each shard's
    ``shard_tracks_key``). ``session``: share an open session (not closed here); otherwise
    one is opened from the config. Payloads that do not decode or are not track frames are
    dropped and counted by reason. With shards, ``shard_of`` maps each source id to the shard
    its first frame came on; a later frame of that source on another shard is dropped
    (``dropped["source on a second shard"]``: one source's frames are one track history)."""

    def __init__(self, config: ZenohConfig | None = None, *, session=None, **overrides):
        self.config = checked_replace(config or ZenohConfig(), overrides, "ZenohSource")
        super().__init__(f"zenoh:{self.config.tracks_key}")
        self._session, self._own = session, session is None
        self._subs: list = []
        self.shard_of: dict[str, str] = {}                    # source id -> shard (with config.shards)
        self._queue = DropOldestQueue(self.config.queue_size, what="ZenohConfig.queue_size")
        self.link: LinkMonitor | None = None
        self.gaps: deque[InputGap] = deque(maxlen=1000)      # the newest 1000; counts keep the totals
        self._last: dict[str, tuple[int, float, float]] = {}  # source -> (seq, t, arrival)
        self._gap_log_at: float | None = None
        self._gap_log_pending = 0

    def _on_sample(self, sample, shard: str | None = None) -> None:  # a zenoh thread: copy and queue only
        if not self._queue.put((sample.payload.to_bytes(), time.monotonic(), shard)):
            self.drop("receive queue full: oldest dropped")

    def _subscriptions(self) -> list[tuple[str, str | None]]:
        """(key expression, shard or None) of each subscriber this source declares."""
        c = self.config
        if not c.shards:
            return [(c.tracks_key, None)]
        return [(shard_tracks_key(s, c.tracks_prefix), s) for s in c.shards]

    def _open(self) -> None:
        if self._session is None:
            self._session = open_session(self.config)
        self.link = LinkMonitor(self._session, self.counts, self.name)
        for key, shard in self._subscriptions():
            on_sample = self._on_sample if shard is None else (lambda s, _shard=shard: self._on_sample(s, _shard))
            self._subs.append(self._session.declare_subscriber(key, on_sample))

    def _close(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        if self.link is not None:
            self.link.close()
        if self._own and self._session is not None:
            self._session.close()

    def _recv(self, timeout: float | None) -> TrackFrame | None:
        return self._queue.first_accepted(timeout, self._accept_item)

    def _accept_item(self, item) -> TrackFrame | None:
        """A queued (payload, arrival, shard) as a frame, or None (undecodable, or its source
        already seen on another shard: counted)."""
        payload, arrival, shard = item
        frame = self._accept(payload)
        if frame is not None and shard is not None and self.shard_of.setdefault(frame.source, shard) != shard:
            self.drop("source on a second shard", detail=f"source {frame.source!r} of shard "
                      f"{self.shard_of[frame.source]!r} also published on shard {shard!r}")
            return None
        if frame is not None:
            self._check_continuity(frame, arrival)
        return frame

    def _check_continuity(self, frame: TrackFrame, arrival: float) -> None:
        last = self._last.get(frame.source)
        self._last[frame.source] = (frame.seq, frame.t, arrival)
        if last is None:
            return
        seq, t, at = last
        wall = arrival - at
        if frame.seq == seq + 1 and wall <= self.config.gap_report_s:
            return
        restarted = frame.seq <= seq
        gap = InputGap(frame.source, seq, frame.seq, t, frame.t, 0 if restarted else frame.seq - seq - 1,
                       wall, restarted)
        self.gaps.append(gap)
        self.counts["input gaps"] += 1
        self.counts["frames missed"] += gap.missed
        self.counts["input gap ms"] += max(0, round(gap.frame_time_gap_s * 1000))
        self._log_gap(gap)

    def _log_gap(self, gap: InputGap) -> None:
        now = time.monotonic()
        self._gap_log_pending += 1
        if self._gap_log_at is not None and now - self._gap_log_at < GAP_LOG_INTERVAL_S:
            return
        more = f" ({self._gap_log_pending - 1} more gaps since the last line)" if self._gap_log_pending > 1 else ""
        what = "seq restarted" if gap.seq_restarted else f"{gap.missed} frames missed"
        log.warning("%s: input gap on source %r: seq %d -> %d (%s), %.2f s by frame time, %.2f s wall%s; "
                    "totals: %d gaps, %d frames missed", self.name, gap.source, gap.last_seq, gap.seq, what,
                    gap.frame_time_gap_s, gap.arrival_gap_s, more, self.counts["input gaps"],
                    self.counts["frames missed"])
        self._gap_log_at, self._gap_log_pending = now, 0


def wait_matching(publisher, timeout: float) -> bool:
    """Block until a subscriber matches the zenoh ``publisher`` (True) or ``timeout`` s pass (False)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if publisher.matching_status.matching:
            return True
        time.sleep(0.005)
    return bool(publisher.matching_status.matching)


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
        self.link: LinkMonitor | None = None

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
        self.link = LinkMonitor(self._session, self.counts, self.name)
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
        return wait_matching(self.publisher(key), timeout)

    def _send(self, frame: OutFrame) -> None:
        if self.link is not None and not self.link.connected:
            self.drop("sent with no zenoh link (router/peer down): lost")
        self.publisher(self.key_for(frame)).put(wire.encode(frame, self.config.wire_format))

    def _close(self) -> None:
        for pub in self._pubs.values():
            pub.undeclare()
        self._pubs.clear()
        if self.link is not None:
            self.link.close()
        if self._own and self._session is not None:
            self._session.close()
