"""Shards and failover of runtimes over Zenoh: which runtime publishes a shard, decided with
Zenoh's own liveliness tokens (docs/scale-out.md).

A *shard* is one key chunk S (a sensor, a road segment): its track frames are published on
``hit/tracks/S/<source>``, its predictions go to ``hit/predictions/S/<source>``
(``transports.zenoh_io.shard_tracks_key`` / ``shard_predictions_prefix``). A runtime serves
the shards of ``FailoverConfig.shards`` (``hit-edge run --shard S [--shard T ...]``): its
``ZenohSource`` subscribes to each shard's tracks and its ``FailoverSink`` publishes a
shard's answers only while it is that shard's *active* runtime.

Roles, per shard
----------------
- The active runtime of shard S holds the liveliness token
  ``<token_prefix>/S/active/<zid>`` (default prefix ``hit/runtime``; zid: the runtime's
  Zenoh session id, hex). A Zenoh token lives as long as the session that declared it and
  its link: it goes (a DELETE sample at every liveliness subscriber) when the process dies,
  its session closes, or its link to the router drops.
- A standby subscribes to the same tracks (its track buffers stay warm, so it answers with
  the model from its first published frame) and runs every frame through the runtime, but
  publishes neither predictions nor diagnostics of S (counted in the sink's
  ``counts["PredictionFrame withheld (standby)"]``).
- Takeover: a standby that sees the last active token of S go (DELETE) declares the token
  itself and publishes from its next answer on. It also publishes, once, the newest answer
  it withheld for each source of S if that is younger than ``republish_s`` (0.5 s): the
  frame the dead active had received but not yet published is otherwise lost; if the active
  did publish it, the consumer sees that (source, seq) twice and keeps one. Older withheld
  answers are dropped.
- Start (``role``): after ``settle_s`` (the liveliness subscriber's history arrives) and a
  liveliness query, ``"active"`` claims S unless S already has an active token (then
  it stays standby: a restarted runtime never takes a shard back); ``"standby"`` starts as
  standby and claims an S without active token only after ``standby_claim_delay_s`` (so the
  runtime meant to be active, started at the same time, wins), or at once when it sees an
  active token go.
- Hand-back rule: none. The runtime that took over stays active; a restarted runtime comes
  back as standby. Roles change only when the active token goes, on a link loss, or when
  two tokens meet (below).
- Two active tokens for S (two standbys claimed at once, or two partitions healed): the
  runtime with the smaller zid (as a hex integer) stays active, the other returns to standby
  (``tie_break``). Until it has seen the other token both publish: a consumer dedupes by
  (source, seq).
- Link loss: a runtime whose session has no router / peer left returns to standby at once
  (its token would otherwise come back on reconnection next to its successor's). After the
  link returns it waits ``settle_s`` (``+ standby_claim_delay_s`` for ``role="standby"``),
  re-reads the tokens of S with a liveliness query and claims S only if none is there.
  Zenoh does not always replay to a liveliness subscriber the tokens that come back with a
  reconnection, so the tokens are also re-read with a query every ``resync_s``: a token it
  finds is added; a token is taken as gone without its DELETE only when two complete queries
  in a row miss it (a query right after a subscriber's declaration can miss a live token;
  a query that runs into its timeout is ignored).

No membership of its own: who is active is exactly which liveliness tokens Zenoh routes.
Role changes are counted (``counts["role changes"]``, ``counts["takeovers"]``), kept as
``RoleChange`` records (``ShardRoles.changes``, with wall and monotonic times) and logged on
logger ``hit_edge.failover`` at WARNING, e.g. ``role: standby -> active (active token of
shard S gone)``.
"""
from __future__ import annotations

import logging
import queue
import re
import threading
import time
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass, field

from hit.config_checks import bad, check_fields, checked
from hit.errors import ConfigError, HitEdgeError
from transports.frames import Diagnostics, PredictionFrame
from transports.zenoh_io import ZenohConfig, ZenohSink, ZenohSource, shard_predictions_prefix

log = logging.getLogger("hit_edge.failover")

ROLES = ("active", "standby")
_CHUNK = re.compile(r"^[^/*$?#\s]+$")
_PREFIX = re.compile(r"^[^*$?#\s]+$")


@dataclass(frozen=True)
class FailoverConfig:
    """Which shards a runtime serves and how it takes a shard over.

    shards: shard names (one key chunk each, distinct, at least one); role: "active" (claim a
    shard without active token at start) | "standby" (wait for one to go, or claim an
    unheld shard after ``standby_claim_delay_s``); token_prefix: liveliness tokens are
    ``<token_prefix>/<shard>/active/<zid>``; standby_claim_delay_s: how long a standby waits
    at start / after a link loss before claiming a shard nobody holds, s; settle_s: wait
    after the link returns before re-reading the tokens, s (other runtimes reconnect and
    re-declare theirs meanwhile); resync_s: period of the liveliness query that re-reads the
    tokens, s; query_timeout_s: timeout of that query, s; tick_s: how often link state and
    timers are checked, s (token changes are handled as they arrive); republish_s: at a
    takeover, the newest withheld answer of each source of the shard is published if it was
    withheld less than this long ago, s (0: never; the frame the dead active received but had
    not published yet is the one most likely lost; it may also have been published: then the
    consumer sees that (source, seq) twice).
    """

    shards: tuple[str, ...]
    role: str = checked("active", choices=ROLES)
    token_prefix: str = "hit/runtime"
    standby_claim_delay_s: float = checked(1.0, ge=0, unit="s")
    settle_s: float = checked(0.3, ge=0, unit="s")
    resync_s: float = checked(1.0, gt=0, unit="s")
    query_timeout_s: float = checked(0.5, gt=0, unit="s")
    tick_s: float = checked(0.05, gt=0, le=1, unit="s")
    republish_s: float = checked(0.5, ge=0, unit="s")

    def __post_init__(self) -> None:
        object.__setattr__(self, "shards", tuple(self.shards))
        check_fields(self)
        if not self.shards:
            bad(self, "shards", "needs at least one shard")
        for s in self.shards:
            if not isinstance(s, str) or not _CHUNK.match(s):
                bad(self, "shards", f"shard {s!r} must be one key chunk (no '/', '*', '$', '?', '#', spaces)")
        if len(set(self.shards)) != len(self.shards):
            bad(self, "shards", f"names a shard twice: {list(self.shards)}")
        if not _PREFIX.match(self.token_prefix) or self.token_prefix.startswith("/") or self.token_prefix.endswith("/"):
            bad(self, "token_prefix", "must be a key expression without wildcards or a leading / trailing '/'")

    def token_key(self, shard: str, zid: str) -> str:
        """The active token of ``shard`` held by session ``zid``."""
        return f"{self.token_prefix}/{shard}/active/{zid}"

    def tokens_of(self, shard: str) -> str:
        """The key expression of every active token of ``shard``."""
        return f"{self.token_prefix}/{shard}/active/*"


@dataclass(frozen=True)
class RoleChange:
    """Shard ``shard`` went from role ``old`` ("none" at start) to ``new`` because of
    ``reason``, at ``unix_s`` (time.time(), s) / ``monotonic_s`` (time.monotonic(), s)."""

    shard: str
    old: str
    new: str
    reason: str
    unix_s: float
    monotonic_s: float


def zid_rank(zid: str) -> int:
    """The order of ``tie_break``: a Zenoh id (hex string) as an integer."""
    try:
        return int(zid, 16)
    except ValueError as exc:
        raise HitEdgeError(f"zenoh id {zid!r} is not hexadecimal") from exc


def tie_break(zids) -> str:
    """Of several active tokens of one shard, the zid that stays active: the smallest."""
    return min(zids, key=zid_rank)


@dataclass
class _Shard:
    name: str
    active: bool = False
    token: object = None
    others: set[str] = field(default_factory=set)   # zids of the other active tokens seen
    missed: dict[str, int] = field(default_factory=dict)  # zid -> complete queries in a row without it
    not_before: float = 0.0                          # no claim of an unheld shard before (monotonic s)
    why_free: str = ""                               # the reason a claim will give


class ShardRoles:
    """The role of each shard of ``config`` for one open zenoh ``session`` (see the module
    docstring). ``start()`` reads the current tokens (a liveliness query), takes the start
    roles and runs a thread (``hit-edge-failover``) that follows token changes and the
    session's link; ``is_active(shard)`` is what the sink asks per frame; ``close()``
    undeclares the tokens (a standby elsewhere then takes over). ``counts``: where role
    changes are counted; ``name``: for log lines."""

    def __init__(self, session, config: FailoverConfig, counts: Counter | None = None, name: str = "hit-edge",
                 clock=time.monotonic, on_change=None):
        self.session, self.config, self.name, self.clock = session, config, name, clock
        self.on_change = on_change                     # called with each RoleChange, on the failover thread
        self.roles_at_close: dict[str, str] | None = None
        self.counts = counts if counts is not None else Counter()
        self.zid = str(session.zid())
        self.shards = {s: _Shard(s) for s in config.shards}
        self.changes: list[RoleChange] = []
        self._events: queue.SimpleQueue = queue.SimpleQueue()
        self._subs: list = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._linked = True
        self._resync_at = 0.0
        self._lock = threading.Lock()

    # ---- queries -----------------------------------------------------------------------------
    def is_active(self, shard: str) -> bool:
        """Whether this runtime publishes ``shard`` now (False for a shard it does not serve)."""
        s = self.shards.get(shard)
        return s is not None and s.active

    def roles(self) -> dict[str, str]:
        """shard -> "active" | "standby"."""
        return {n: ("active" if s.active else "standby") for n, s in self.shards.items()}

    def _has_link(self) -> bool:
        try:
            return bool(self.session.info.routers_zid()) or bool(self.session.info.peers_zid())
        except Exception:  # a closed session has no link
            return False

    def _query(self, shard: str) -> set[str] | None:
        """The zids of the active tokens of ``shard`` other than ours (a liveliness query);
        None if the query failed or ran into its timeout (an incomplete answer)."""
        t0 = time.monotonic()
        try:
            replies = self.session.liveliness().get(self.config.tokens_of(shard),
                                                    timeout=self.config.query_timeout_s)
            keys = [str(r.ok.key_expr) for r in replies if r.ok is not None]
        except Exception as exc:  # zenoh errors while the session closes
            log.info("%s: liveliness query of shard %s failed: %s", self.name, shard, exc)
            return None
        took = time.monotonic() - t0
        if took >= 0.8 * self.config.query_timeout_s:
            log.info("%s: liveliness query of shard %s timed out (%.3f s): ignored", self.name, shard, took)
            return None
        return {k.rsplit("/", 1)[-1] for k in keys} - {self.zid}

    def _resync(self, s: _Shard, now: float) -> None:
        """Merge a liveliness query into ``s.others``: tokens it finds are added (a subscriber is
        not always told of tokens that come back with a reconnection); a token is dropped only
        when two complete queries in a row miss it (one query right after a declaration can
        miss a token that exists; the DELETE sample is the normal way a token goes)."""
        got = self._query(s.name)
        if got is None:
            return
        s.others |= got
        for zid in list(s.others):
            if zid in got:
                s.missed.pop(zid, None)
                continue
            s.missed[zid] = s.missed.get(zid, 0) + 1
            if s.missed[zid] >= 2:
                s.others.discard(zid)
                del s.missed[zid]
                if not s.others and not s.active:
                    s.not_before = max(s.not_before, now)
                    s.why_free = f"active token of shard {s.name} gone (two liveliness queries without it)"

    # ---- control -----------------------------------------------------------------------------
    def start(self) -> ShardRoles:
        """Subscribe to the shards' tokens, take the start roles, start the thread."""
        lv = self.session.liveliness()
        for name in self.shards:
            self._subs.append(lv.declare_subscriber(self.config.tokens_of(name),
                                                    lambda sample, _n=name: self._events.put((_n, sample)),
                                                    history=True))
        time.sleep(self.config.settle_s)          # the subscribers' history (existing tokens) arrives
        self._drain()
        now = self.clock()
        self._linked = self._has_link()
        delay = self.config.standby_claim_delay_s if self.config.role == "standby" else 0.0
        for s in self.shards.values():
            got = self._query(s.name)
            s.others |= got or set()
            s.not_before = now + delay
            s.why_free = f"shard {s.name} has no active runtime"
            if self.config.role == "active" and self._linked and not s.others:
                self._change(s, True, f"shard {s.name} has no active runtime", initial=True)
            else:
                why = (f"shard {s.name} is held by zid {tie_break(s.others)}" if s.others else
                       "no zenoh link" if not self._linked else
                       f"role standby: claims shard {s.name} if nobody holds it after {delay:g} s")
                self._change(s, False, why, initial=True)
        self._resync_at = now + self.config.resync_s
        self._thread = threading.Thread(target=self._run, name="hit-edge-failover", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        """Stop the thread, undeclare the tokens and subscribers."""
        self._stop.set()
        self._events.put(None)
        if self._thread is not None:
            self._thread.join(5.0)
        with self._lock:
            if self.roles_at_close is None:
                self.roles_at_close = self.roles()
            for s in self.shards.values():
                if s.token is not None:
                    _undeclare(s.token)
                    s.token, s.active = None, False
            for sub in self._subs:
                _undeclare(sub)
            self._subs.clear()

    # ---- the thread --------------------------------------------------------------------------
    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                item = self._events.get(timeout=self.config.tick_s)
            except queue.Empty:
                item = None
            with self._lock:
                if self._stop.is_set():
                    return
                if item is not None:
                    self._on_token(*item)
                self._drain()
                self._step()

    def _drain(self) -> None:
        """Apply the token changes that have arrived."""
        while True:
            try:
                item = self._events.get_nowait()
            except queue.Empty:
                return
            if item is not None:
                self._on_token(*item)

    def _on_token(self, shard: str, sample) -> None:
        s = self.shards[shard]
        zid = str(sample.key_expr).rsplit("/", 1)[-1]
        if zid == self.zid:
            return
        if str(sample.kind).endswith("PUT"):
            s.others.add(zid)
            s.missed.pop(zid, None)
        elif zid in s.others:
            s.others.discard(zid)
            s.missed.pop(zid, None)
            if not s.others:
                s.not_before = self.clock()
                s.why_free = f"active token of shard {shard} gone"

    def _step(self) -> None:
        now = self.clock()
        linked = self._has_link()
        if not linked:
            if self._linked:
                self._linked = False
                for s in self.shards.values():
                    if s.active:
                        self._change(s, False, "zenoh link lost (router / peer gone)")
            return
        if not self._linked:                   # the link is back: wait, then re-read the tokens
            self._linked = True
            delay = self.config.settle_s + (self.config.standby_claim_delay_s if self.config.role == "standby" else 0)
            for s in self.shards.values():
                s.others.clear()
                s.missed.clear()
                s.not_before = now + delay
                s.why_free = f"no active token of shard {s.name} after the zenoh link came back"
            self._resync_at = now + self.config.settle_s
        if now >= self._resync_at:
            self._resync_at = now + self.config.resync_s
            for s in self.shards.values():
                self._resync(s, now)
        for s in self.shards.values():
            if s.active and s.others:
                winner = tie_break(s.others | {self.zid})
                if winner != self.zid:
                    self._change(s, False, f"shard {s.name} also held by zid {winner}: the smaller zid stays active")
            elif not s.active and not s.others and now >= s.not_before:
                self._change(s, True, s.why_free)

    def _change(self, s: _Shard, active: bool, reason: str, initial: bool = False) -> None:
        old = "none" if initial else ("active" if s.active else "standby")
        new = "active" if active else "standby"
        if active and s.token is None:
            s.token = self.session.liveliness().declare_token(self.config.token_key(s.name, self.zid))
        elif not active and s.token is not None:
            _undeclare(s.token)
            s.token = None
        s.active = active
        if old == new:
            return
        change = RoleChange(s.name, old, new, reason, time.time(), time.monotonic())
        self.changes.append(change)
        if not initial:
            self.counts["role changes"] += 1
            if old == "standby" and new == "active":
                self.counts["takeovers"] += 1
        log.warning("%s: role: %s -> %s (%s); shard %s, zid %s, unix time %.3f", self.name, old, new, reason,
                    s.name, self.zid, change.unix_s)
        if self.on_change is not None:
            self.on_change(change)


def _undeclare(entity) -> None:
    try:
        entity.undeclare()
    except Exception:  # the session may be closed already
        pass


class FailoverSink(ZenohSink):
    """A ``ZenohSink`` for sharded runtimes: a prediction frame (and its diagnostics) of a
    source of shard S (``shard_of``: source id -> shard, filled by the ``ZenohSource`` that
    subscribes to the shards) goes to ``hit/predictions/S/<source>`` while this runtime is
    S's active runtime (``roles``, a ``ShardRoles`` started on the sink's session at
    ``open``), and is withheld otherwise (``counts["PredictionFrame withheld (standby)"]``,
    ``counts["Diagnostics withheld (standby)"]``). At a takeover of S the newest withheld
    answer of each source of S younger than ``failover.republish_s`` is published
    (``counts["answers republished at takeover"]``). Track frames are sent as by
    ``ZenohSink``. ``send`` is called from one thread (the loop's publisher); the takeover
    republishes from the failover thread, under the same lock."""

    def __init__(self, config: ZenohConfig, failover: FailoverConfig, shard_of: Mapping[str, str], *,
                 session=None):
        super().__init__(config, session=session)
        self.failover, self.shard_of = failover, shard_of
        self.roles: ShardRoles | None = None
        self._send_lock = threading.Lock()
        self._withheld: dict[str, tuple[float, list]] = {}   # source -> (monotonic s, [prediction, diagnostics])

    def shard(self, frame) -> str:
        """The shard of a prediction frame / diagnostics (its source's shard)."""
        shard = self.shard_of.get(frame.source)
        if shard is None:
            raise HitEdgeError(f"sink {self.name!r}: no shard known for source {frame.source!r} "
                               f"(serving shards {list(self.failover.shards)})")
        return shard

    def key_for(self, frame) -> str:
        if isinstance(frame, PredictionFrame):
            prefix = shard_predictions_prefix(self.shard(frame), self.config.predictions_prefix)
            return f"{prefix}/{frame.source}"
        return super().key_for(frame)

    def _open(self) -> None:
        super()._open()
        self.roles = ShardRoles(self._session, self.failover, self.counts, self.name,
                                on_change=self._on_role_change).start()

    def send(self, frame) -> None:
        with self._send_lock:
            if isinstance(frame, (PredictionFrame, Diagnostics)) and self.is_open \
                    and not self.roles.is_active(self.shard(frame)):
                self.counts[f"{type(frame).__name__} withheld (standby)"] += 1
                if isinstance(frame, PredictionFrame):
                    self._withheld[frame.source] = (time.monotonic(), [frame])
                else:
                    kept = self._withheld.get(frame.source)
                    if kept is not None and kept[1][0].seq == frame.seq:
                        kept[1].append(frame)
                return
            super().send(frame)

    def _on_role_change(self, change: RoleChange) -> None:
        """A takeover (standby -> active) of a shard: publish its sources' newest withheld
        answers younger than ``republish_s``."""
        if (change.old, change.new) != ("standby", "active") or self.failover.republish_s <= 0:
            return
        with self._send_lock:
            now = time.monotonic()
            for source, (at, frames) in list(self._withheld.items()):
                if self.shard_of.get(source) != change.shard:
                    continue
                del self._withheld[source]
                if now - at <= self.failover.republish_s:
                    for f in frames:
                        super().send(f)
                    self.counts["answers republished at takeover"] += 1

    def _close(self) -> None:
        if self.roles is not None:
            self.roles.close()
        super()._close()


class ShardRuntimes:
    """One ``EdgeRuntime`` per shard, behind the runtime interface ``StreamingLoop`` drives
    (``cfg``, ``warmed``, ``warmup``, ``admit``, ``ingest``, ``process``, ``stats``,
    ``buffers.restarts``): a frame goes to the runtime of its source's shard (``shard_of``,
    filled by the ``ZenohSource``), so shards never share track buffers, featurizer state or
    a scene graph (each shard is its own scene, and two shards may reuse track ids). One
    process serving k shards holds k ONNX Runtime sessions and k sets of buffers; the frames
    are still answered one at a time on the loop's thread. ``make``: the runtime factory
    (``EdgeRuntime``)."""

    def __init__(self, cfg, shards: tuple[str, ...], shard_of: Mapping[str, str], make=None):
        from .runtime import EdgeRuntime

        make = EdgeRuntime if make is None else make
        self.cfg, self.shard_of = cfg, shard_of
        self.by_shard = {s: make(cfg) for s in shards}

    def of(self, frame):
        """The runtime of ``frame``'s shard."""
        shard = self.shard_of.get(frame.source)
        if shard not in self.by_shard:
            raise HitEdgeError(f"frame of source {frame.source!r}: shard {shard!r} is not served here "
                               f"(shards {list(self.by_shard)})")
        return self.by_shard[shard]

    @property
    def warmed(self) -> bool:
        return all(r.warmed for r in self.by_shard.values())

    def warmup(self) -> None:
        for r in self.by_shard.values():
            if not r.warmed:
                r.warmup()

    def admit(self, frame, now: float) -> str | None:
        return self.of(frame).admit(frame, now)

    def ingest(self, frame, now: float | None = None) -> None:
        self.of(frame).ingest(frame, now)

    def process(self, frame, t_start: float | None = None, now: float | None = None):
        return self.of(frame).process(frame, t_start, now)

    @property
    def stats(self) -> Counter:
        """The shards' ``stats`` summed."""
        return sum((r.stats for r in self.by_shard.values()), Counter())

    @property
    def buffers(self):
        """An object whose ``restarts`` are the shards' buffer restarts summed (for the summary)."""
        from types import SimpleNamespace

        return SimpleNamespace(restarts=sum((r.buffers.restarts for r in self.by_shard.values()), Counter()))


def failover_sink(sink, source, failover: FailoverConfig) -> FailoverSink:
    """The ``FailoverSink`` replacing a (not opened) ``ZenohSink`` ``sink`` for a runtime
    whose ``ZenohSource`` ``source`` subscribes to ``failover.shards``; anything else is a
    ConfigError (shards exist on Zenoh only)."""
    if not isinstance(sink, ZenohSink) or not isinstance(source, ZenohSource):
        raise ConfigError("--shard needs --source zenoh and --sink zenoh (shards are Zenoh key expressions)")
    if tuple(source.config.shards) != failover.shards:
        raise ConfigError(f"the source subscribes to shards {list(source.config.shards)}, the failover serves "
                          f"{list(failover.shards)}: they must be the same")
    return FailoverSink(sink.config, failover, source.shard_of)


def report(roles: ShardRoles | None) -> list[str]:
    """Lines for the end-of-run summary: the roles at exit and every role change."""
    if roles is None:
        return []
    lines = [f"shard roles at exit {roles.roles_at_close or roles.roles()} (zid {roles.zid}); role changes "
             f"{roles.counts['role changes']}, takeovers {roles.counts['takeovers']}"]
    for c in roles.changes:
        lines.append(f"role change: shard {c.shard} {c.old} -> {c.new} at unix {c.unix_s:.3f} ({c.reason})")
    return lines
