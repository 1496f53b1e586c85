"""``hit-edge fuzz``: throw hostile input at a decoder and count what escapes.

Decoders (``--decoder``):

- ``wire-binary``: ``transports.wire.decode_binary`` (Zenoh / file payloads);
- ``wire-json``: ``transports.wire.decode_json``;
- ``ars408``: ``transports.can_ars408.Ars408Decoder`` (``feed`` / ``expire`` / ``close_cycle``);
- ``runtime``: bad tracked objects per category into ``EdgeRuntime.process`` against a
  defect-free twin runtime (``reliability.bad_objects``; ``--inputs`` injections per category,
  ``OUT/bad-objects.json``).

An *input* is one payload (wire) or one CAN message stream of 1-3 radar cycles (ars408; the
messages fed are reported too). Inputs come from a seeded generator:

- *structure-aware mutation* of valid messages (the default share, 1 - ``--random-share``):
  binary -- mutate the body (bit flips, interesting integers / floats written over length
  and count fields, truncation, insertion, deletion, duplication, splicing with another
  message), then usually re-seal the header (body length, CRC-32) so the mutation reaches
  the body decoder instead of dying at the CRC; JSON -- replace, delete or add nodes of the
  parsed document with values of the wrong type (huge integers, 5000-digit integers, deep
  nesting, NaN strings, empty / long strings, null, booleans, oversized arrays) or mutate
  its text; ars408 -- windows of the shipped candump log with messages deleted, repeated,
  reordered, interleaved with another window, truncated or extended (wrong DLC), with
  random data, unknown / extended ids, error / remote flags, a missing 0x60A or bad
  timestamps (NaN, inf, backwards);
- *random bytes* (``--random-share``): random payloads (some behind a valid header) or
  random message streams.

*Escape*: any exception other than ``hit.errors.DecodeError`` out of the decoder (ars408:
out of ``feed`` / ``expire`` / ``close_cycle``). *Oracle failure*: a decoded wire frame that
does not survive ``encode`` -> ``decode`` unchanged, or an emitted radar cycle that is not
a valid ``TrackFrame`` (non-finite time, duplicate ids, a row count other than announced,
non-finite positions). Both are counted by exception type, and up to ``--save`` such inputs
are written to ``OUT/escapes/`` for reproduction. The report (``OUT/fuzz-DECODER.json``)
also counts the rejections by normalised ``DecodeError`` reason (ars408: the decoder's
drop / stats reasons). Exit code 1 when anything escaped.

``--engine atheris`` runs the same targets under atheris (coverage-guided libFuzzer; from
the ``test`` extra) in a child process for ``--inputs`` runs, seeded with the same corpus.
"""
from __future__ import annotations

import argparse
import copy
import itertools
import json
import logging
import math
import random
import re
import struct
import subprocess
import sys
import tempfile
import time
import traceback
import zlib
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from hit.config_checks import check_fields, checked
from hit.errors import ConfigError, DecodeError, HitEdgeError

DECODERS = ("wire-binary", "wire-json", "ars408")
ENGINES = ("mutate", "atheris")

_INTS = (0, 1, 2, 3, 7, 8, 9, 15, 16, 24, 25, 31, 127, 128, 255, 256, 4095, 4096, 4097, 65535, 65536,
         2**31 - 1, 2**31, 2**32 - 1, 2**63 - 1, 2**63, 2**64 - 1)
_FLOATS = (0.0, -0.0, 1.0, -1.0, 0.2, 1e-300, 1e300, -1e300, 3.4e38, 2.0**63, math.nan, math.inf, -math.inf)


@dataclass(frozen=True)
class FuzzConfig:
    """decoder: one of ``DECODERS``; inputs: payloads / streams to try; seed: generator seed;
    random_share: share of pure random inputs (the rest mutate valid ones); save: most
    escaping inputs written out; engine: "mutate" (this module's generator) or "atheris"."""

    decoder: str = checked("wire-binary", choices=DECODERS)
    inputs: int = checked(100_000, integer=True, ge=1)
    seed: int = 0
    random_share: float = checked(0.15, ge=0, le=1)
    save: int = 20
    engine: str = checked("mutate", choices=ENGINES)

    def __post_init__(self) -> None:
        check_fields(self)


@dataclass
class FuzzReport:
    """What one fuzz run found. ``rejected``: inputs answered with a DecodeError (wire) or
    streams with at least one counted drop (ars408); ``reasons``: rejections by normalised
    reason (the 40 most frequent); ``messages``: CAN messages fed (ars408)."""

    decoder: str
    engine: str
    seed: int
    inputs: int = 0
    decoded: int = 0
    rejected: int = 0
    escapes: int = 0
    oracle_failures: int = 0
    escape_types: dict = field(default_factory=dict)
    reasons: dict = field(default_factory=dict)
    messages: int = 0
    cycles_emitted: int = 0
    wall_s: float = 0.0
    saved: list = field(default_factory=list)

    def to_dict(self) -> dict:
        return asdict(self)

    def summary(self) -> str:
        extra = f", {self.messages} CAN messages, {self.cycles_emitted} cycles emitted" if self.messages else ""
        return (f"{self.decoder} [{self.engine}]: {self.inputs} inputs{extra} in {self.wall_s:.1f} s -- "
                f"{self.decoded} decoded, {self.rejected} rejected, {self.escapes} escapes, "
                f"{self.oracle_failures} oracle failures")


def decode_reason(exc: BaseException) -> str:
    """A DecodeError's message with the specifics (numbers, quoted values, offsets) removed,
    so rejections can be counted by kind of defect."""
    s = str(exc).split(" (at byte")[0]
    s = re.sub(r"b?'[^']*'|b?\"[^\"]*\"", "<v>", s)
    s = re.sub(r"\[\d+\]", "[i]", s)
    s = re.sub(r"(?<![A-Za-z-])-?\d+(\.\d+)?(e[+-]?\d+)?", "N", s)
    return s[:120]


# =========================================================================================
# seeds
# =========================================================================================
def wire_seed_frames(seed: int = 0) -> list:
    """Valid frames of every kind (track, prediction, diagnostics), small to mid-sized, some
    with NaN fields -- the corpus the wire mutators start from."""
    from hit.schema import Tracks
    from transports.frames import Diagnostics, PredictionFrame, TrackFrame

    rng = np.random.default_rng(seed)
    out = []
    for n in (0, 1, 3, 12):
        ids = rng.choice(1000, size=n, replace=False)
        f = TrackFrame.from_rows("radar", 12.5 + n, n, track_id=ids, x=rng.normal(0, 5, n), y=rng.normal(50, 20, n),
                                 vx=rng.normal(0, 1, n), vy=rng.normal(20, 3, n), length=np.full(n, 4.5))
        out.append(f)
    cols = out[-1].tracks.columns()
    cols["ax"] = np.where(np.arange(12) % 3 == 0, np.nan, 0.5)
    out.append(TrackFrame("radar", 12.5 + 12, 99, Tracks(**cols, sources=("radar",))))
    for n in (0, 1, 4):
        m = rng.integers(1, 10, size=n)
        probs = rng.random((n, 9)).astype(np.float32)
        out.append(PredictionFrame("hit-edge/radar", 40.0, 7, track_id=np.arange(n) * 3, t_obj=np.full(n, 39.8),
                                   cv_fallback=rng.random(n) < 0.5, n_modes=m, probs=probs,
                                   points=rng.normal(0, 10, (n, 9, 25, 5)).astype(np.float32)))
    out.append(PredictionFrame("hit-edge/radar", 40.2, 8, track_id=[5], t_obj=[40.0], cv_fallback=[True],
                               n_modes=[1], probs=np.eye(1, 9, dtype=np.float32),
                               points=rng.normal(0, 10, (1, 9, 25, 5)).astype(np.float32)))
    out.append(Diagnostics("hit-edge", "radar", 5, 12.5, 1.5, 99.0, True, 12, 10, {"target budget": 2},
                           {"non-finite state": 1}))
    out.append(Diagnostics("n", "s", 0, 0.0, 0.0, 0.0, False, 0, 0))
    return out


def can_log_messages() -> list:
    """The shipped ARS408 candump log as ``can.Message``s (``hit.paths.ars408_log()``)."""
    import can

    from hit import paths

    log = paths.ars408_log()
    if not log.is_file():
        raise ConfigError(f"the shipped ARS408 candump log is missing: {log}")
    return list(can.LogReader(str(log)))


# =========================================================================================
# byte-level mutation
# =========================================================================================
def mutate_bytes(data: bytes, r: random.Random, pool: list[bytes], n_ops: int | None = None) -> bytes:
    """``data`` with 1-4 random byte-level mutations (see the module docstring)."""
    b = bytearray(data)
    for _ in range(n_ops or r.randint(1, 4)):
        op = r.randrange(11)
        n = len(b)
        if op == 0 and n:                                   # bit flip
            i = r.randrange(n)
            b[i] ^= 1 << r.randrange(8)
        elif op == 1 and n:                                 # interesting byte
            b[r.randrange(n)] = r.choice((0, 1, 0x7F, 0x80, 0xFF, 0x7B, 0x22))
        elif op == 2 and n:                                 # interesting integer over a field
            w = r.choice((1, 2, 4, 8))
            v = r.choice(_INTS) & ((1 << (8 * w)) - 1)
            i = r.randrange(max(1, n - w + 1))
            b[i:i + w] = v.to_bytes(w, "little")
        elif op == 3 and n >= 8:                            # interesting float over a field
            i = r.randrange(n - 7)
            b[i:i + 8] = struct.pack("<d", r.choice(_FLOATS))
        elif op == 4 and n:                                 # truncate
            del b[r.randrange(n):]
        elif op == 5:                                       # append random
            b += r.randbytes(r.randint(1, 32))
        elif op == 6:                                       # insert random chunk
            i = r.randint(0, n)
            b[i:i] = r.randbytes(r.randint(1, 16))
        elif op == 7 and n:                                 # delete chunk
            i = r.randrange(n)
            del b[i:i + r.randint(1, 16)]
        elif op == 8 and n:                                 # duplicate chunk
            i = r.randrange(n)
            b[i:i] = b[i:i + r.randint(1, 32)]
        elif op == 9 and pool:                              # splice with another message
            o = r.choice(pool)
            i, j = r.randint(0, n), r.randint(0, len(o))
            b = b[:i] + o[j:]
        elif op == 10 and n:                                # random overwrite
            i = r.randrange(n)
            k = r.randint(1, 8)
            b[i:i + k] = r.randbytes(k)
    return bytes(b)


# =========================================================================================
# wire targets
# =========================================================================================
def _seal(kind_version_flags: bytes, body: bytes) -> bytes:
    """A binary wire message with a correct length and CRC around ``body``."""
    magic, version, kind, flags = struct.unpack("<4sBBH", kind_version_flags)
    return struct.pack("<4sBBHII", magic, version, kind, flags, len(body), zlib.crc32(body)) + body


def binary_inputs(cfg: FuzzConfig) -> Iterator[bytes]:
    from transports import wire

    r = random.Random(cfg.seed)
    seeds = [wire.encode_binary(f) for f in wire_seed_frames(cfg.seed)]
    bodies = [s[16:] for s in seeds]
    while True:
        u = r.random()
        if u < cfg.random_share / 2:
            yield r.randbytes(r.randint(0, 400))
        elif u < cfg.random_share:
            head = struct.pack("<4sBBH", b"HITW", 1, r.randint(1, 3), 0)
            yield _seal(head, r.randbytes(r.randint(0, 400)))
        else:
            s = r.choice(seeds)
            head = s[:8]
            if r.random() < 0.85:                         # reach the body decoder
                yield _seal(head, mutate_bytes(s[16:], r, bodies))
            else:                                         # header defects too
                yield mutate_bytes(s, r, seeds)


_BIG = "__HIT_FUZZ_BIGINT__"
_HUGE = "__HIT_FUZZ_HUGEINT__"
_DEEP = "__HIT_FUZZ_DEEP__"


def _random_value(r: random.Random, doc):
    c = r.randrange(16)
    if c == 0:
        return None
    if c == 1:
        return r.choice((True, False))
    if c == 2:
        return r.choice(_INTS) * r.choice((1, -1))
    if c == 3:
        return r.choice((0.5, -1e308, 1e308, 2.5e-324, 1e-5))
    if c == 4:
        return r.choice(("NaN", "Infinity", "-Infinity", "nan", "1.0"))
    if c == 5:
        return r.choice(("", "x", "é" * 200, "a" * 300, "\u0000"))
    if c == 6:
        return []
    if c == 7:
        return {}
    if c == 8:
        return _BIG
    if c == 9:
        return _HUGE
    if c == 10:
        return _DEEP
    if c == 11:
        return [r.random() for _ in range(r.choice((1, 4, 5, 6, 24, 25, 26)))]
    if c == 12:
        return {"x": 1.0, "kind": "track_frame"}
    if c == 13:
        return [0] * r.choice((4097, 70))
    return copy.deepcopy(_random_node(r, doc)[2]) if isinstance(doc, (dict, list)) else 0


def _random_node(r: random.Random, doc):
    """(parent, key, value) of a random node of ``doc`` (parent None for the root)."""
    nodes = [(None, None, doc)]
    stack = [doc]
    while stack and len(nodes) < 5000:
        v = stack.pop()
        items = v.items() if isinstance(v, dict) else enumerate(v) if isinstance(v, list) else ()
        for k, c in items:
            nodes.append((v, k, c))
            if isinstance(c, (dict, list)):
                stack.append(c)
    return r.choice(nodes)


def _dump(doc, r: random.Random) -> bytes:
    s = json.dumps(doc, separators=(",", ":"), ensure_ascii=r.random() < 0.5, allow_nan=True)
    s = s.replace(f'"{_BIG}"', str(10**r.choice((20, 40, 310, 400))))
    s = s.replace(f'"{_HUGE}"', "9" * r.choice((4301, 5000)))
    d = r.choice((50, 900, 3000))
    s = s.replace(f'"{_DEEP}"', "[" * d + "]" * d)
    return s.encode("utf-8", "surrogatepass")


def json_inputs(cfg: FuzzConfig) -> Iterator[bytes]:
    from transports import wire

    r = random.Random(cfg.seed)
    seeds = [wire.encode_json(f) for f in wire_seed_frames(cfg.seed)]
    docs = [json.loads(s) for s in seeds]
    printable = b'{}[]":,0123456789.eE+-truefalsnNaIiy \\abcdxyz'
    while True:
        u = r.random()
        if u < cfg.random_share / 2:
            yield r.randbytes(r.randint(0, 300))
        elif u < cfg.random_share:
            yield b"{" + bytes(r.choice(printable) for _ in range(r.randint(0, 200)))
        elif u < 0.65:
            doc = copy.deepcopy(r.choice(docs))
            for _ in range(r.randint(1, 3)):
                parent, key, _ = _random_node(r, doc)
                op = r.randrange(4)
                if parent is None:
                    if op == 0:
                        doc = _random_value(r, doc)
                    continue
                if op in (0, 1):
                    parent[key] = _random_value(r, doc)
                elif op == 2:
                    del parent[key]
                elif isinstance(parent, dict):
                    parent[r.choice(("extra", "version", "kind", "format", "objects", "t"))] = _random_value(r, doc)
                else:
                    parent.insert(key, copy.deepcopy(parent[key]))
            yield _dump(doc, r)
        else:
            yield mutate_bytes(r.choice(seeds), r, seeds)


def _wire_target(decoder: str) -> Callable[[bytes], tuple[str, object]]:
    """The wire decoder under test as ``f(data) -> (outcome, detail)``: outcome "decoded",
    "rejected" (detail: the reason), "oracle" (a decoded frame that does not round-trip)."""
    from transports import wire

    dec = wire.decode_binary if decoder == "wire-binary" else wire.decode_json
    fmt = "binary" if decoder == "wire-binary" else "json"

    def target(data: bytes):
        try:
            frame = dec(data)
        except DecodeError as exc:
            return "rejected", decode_reason(exc)
        try:
            again = dec(wire.encode(frame, fmt))
        except DecodeError as exc:  # a frame this decoder made but cannot read back
            return "oracle", f"re-decode: {exc}"
        if again != frame:
            return "oracle", "round trip changed the frame"
        return "decoded", None

    return target


# =========================================================================================
# ars408 target
# =========================================================================================
@dataclass
class _Msg:
    """A CAN message as plain fields (built into ``can.Message`` when fed)."""

    fid: int
    data: bytes
    ts: float
    ext: bool = False
    dlc: int | None = None
    err: bool = False
    rtr: bool = False


class CanStreams:
    """Seeded generator of ARS408 message streams (windows of the log, mutated)."""

    KNOWN = (0x60A, 0x60B, 0x60C, 0x60D, 0x201, 0x300, 0x301, 0x700)

    def __init__(self, cfg: FuzzConfig, msgs: list | None = None):
        import can  # noqa: F401  (fail early without python-can)

        from transports.can_ars408 import load_dbc

        self.cfg = cfg
        self.r = random.Random(cfg.seed)
        raw = msgs if msgs is not None else can_log_messages()
        self.log = [_Msg(m.arbitration_id, bytes(m.data), float(m.timestamp)) for m in raw]
        self.starts = [i for i, m in enumerate(self.log) if m.fid == 0x60A]
        db = load_dbc()
        self.db = db
        self.ego = [_Msg(0x300, db.get_message_by_frame_id(0x300).encode(
                        {"RadarDevice_Speed": 12.0, "RadarDevice_SpeedDirection": 1}), 0.0),
                    _Msg(0x301, db.get_message_by_frame_id(0x301).encode({"RadarDevice_YawRate": 3.0}), 0.0)]

    def window(self) -> list[_Msg]:
        r = self.r
        c = r.randrange(len(self.starts) - 4)
        k = r.randint(1, 3)
        out = [copy.copy(m) for m in self.log[self.starts[c]:self.starts[c + k]]]
        if r.random() < 0.3:
            t0 = out[0].ts
            out = [_Msg(e.fid, e.data, t0 - 0.001) for e in self.ego] + out
        return out

    def random_stream(self) -> list[_Msg]:
        r = self.r
        t = r.uniform(0, 1e4)
        out = []
        for _ in range(r.randint(1, 60)):
            t += r.uniform(0, 0.02)
            fid = r.choice(self.KNOWN) if r.random() < 0.8 else r.randrange(0x800)
            out.append(_Msg(fid, r.randbytes(r.randint(0, 8)), t))
        return out

    def mutate(self, s: list[_Msg]) -> list[_Msg]:
        r = self.r
        for _ in range(r.randint(1, 6)):
            n = len(s)
            if n == 0:
                break
            i = r.randrange(n)
            m = s[i]
            op = r.randrange(15)
            if op == 0:
                del s[i]
            elif op == 1:
                s.insert(i, copy.copy(m))
            elif op == 2 and i + 1 < n:
                s[i], s[i + 1] = s[i + 1], s[i]
            elif op == 3:
                m.data = m.data[:r.randrange(len(m.data) + 1)]
            elif op == 4:
                m.data = m.data + r.randbytes(r.randint(1, 8 - min(7, len(m.data))))
            elif op == 5:
                m.data = r.randbytes(len(m.data))
            elif op == 6 and m.data:
                b = bytearray(m.data)
                b[r.randrange(len(b))] ^= 1 << r.randrange(8)
                m.data = bytes(b)
            elif op == 7:
                m.fid = r.choice((r.randrange(0x800), r.choice(self.KNOWN)))
            elif op == 8:
                m.ext, m.fid = True, r.randrange(1 << 29)
            elif op == 9:
                m.err, m.rtr = r.random() < 0.5, r.random() < 0.5
            elif op == 10:
                m.dlc = r.randint(0, 15)
            elif op == 11:
                m.ts = r.choice((math.nan, math.inf, -math.inf, -1.0, 0.0, 1e300, m.ts - 1.0, m.ts + 100.0))
            elif op == 12:                               # interleave another window
                o = self.window()
                j = r.randrange(n)
                s = s[:j] + [x for pair in itertools.zip_longest(s[j:], o) for x in pair if x is not None]
            elif op == 13:                               # lose every 0x60A
                s = [x for x in s if x.fid != 0x60A]
            elif op == 14:                               # repeat a whole stretch (a cycle twice)
                j = r.randrange(n)
                s = s[:j] + [copy.copy(x) for x in s[j:j + r.randint(1, 40)]] + s[j:]
        return s

    def __iter__(self) -> Iterator[list[_Msg]]:
        while True:
            if self.r.random() < self.cfg.random_share:
                yield self.random_stream()
            else:
                yield self.mutate(self.window())


def _can_message(m: _Msg):
    import can

    return can.Message(arbitration_id=m.fid, data=m.data, timestamp=m.ts, is_extended_id=m.ext,
                       dlc=len(m.data) if m.dlc is None else m.dlc, is_error_frame=m.err, is_remote_frame=m.rtr,
                       check=False)


def _ars408_target(db) -> Callable[[list], tuple[str, object]]:
    """Feed one stream into a fresh decoder: outcome "decoded" (no drop), "rejected" (some
    drop; detail: the reasons Counter) or "oracle" (an emitted cycle is not a valid frame)."""
    from transports.can_ars408 import Ars408Config, Ars408Decoder
    from transports.frames import TrackFrame

    configs = [Ars408Config(), Ars408Config(require_quality=False, require_extended=False),
               Ars408Config(require_quality=True, require_extended=True), Ars408Config(ego_compensation=False)]
    k = [0]

    def target(stream: list):
        k[0] += 1
        dec = Ars408Decoder(configs[k[0] % len(configs)], db=db)
        cycles = []
        for i, m in enumerate(stream):
            msg = m if not isinstance(m, _Msg) else _can_message(m)
            try:
                cycles += dec.feed(msg)
                if i % 7 == 6:
                    cycles += dec.expire(float(msg.timestamp) + 0.05 * (i % 3))
            except DecodeError as exc:
                dec.dropped[f"DecodeError: {decode_reason(exc)}"] += 1
        cycles += dec.close_cycle("end of stream")
        for c in cycles:
            try:
                f = TrackFrame("ars408", c.t, 0, c.tracks)
            except HitEdgeError as exc:
                return "oracle", f"emitted cycle is not a valid TrackFrame: {decode_reason(exc)}"
            if len(f) != c.n_announced or not (np.isfinite(f.tracks.x).all() and np.isfinite(f.tracks.y).all()):
                return "oracle", f"cycle {c.meas_counter}: {len(f)} rows of {c.n_announced}, or non-finite x/y"
        reasons = Counter(dec.dropped) + Counter({f"stats: {k_}": v for k_, v in dec.stats.items()
                                                  if "complete" not in k_ and "ego" not in k_})
        reasons += Counter({"ignored id" if not k_.startswith("error") else k_: v
                            for k_, v in dec.ignored_ids.items()})
        return ("rejected" if dec.dropped else "decoded"), (reasons, len(cycles))

    return target


# =========================================================================================
# the engines
# =========================================================================================
def _save(out_dir: Path | None, report: FuzzReport, i: int, item, exc_text: str, cfg: FuzzConfig) -> None:
    if out_dir is None or len(report.saved) >= cfg.save:
        return
    d = out_dir / "escapes"
    d.mkdir(parents=True, exist_ok=True)
    p = d / f"{cfg.decoder}-{i}"
    if isinstance(item, (bytes, bytearray)):
        p = p.with_suffix(".bin")
        p.write_bytes(bytes(item))
    else:
        p = p.with_suffix(".json")
        p.write_text(json.dumps([{**asdict(m), "data": m.data.hex()} for m in item], allow_nan=True))
    p.with_suffix(".txt").write_text(exc_text)
    report.saved.append(str(p))


def fuzz(cfg: FuzzConfig, out_dir: Path | None = None, progress: bool = True) -> FuzzReport:
    """Run ``cfg.inputs`` inputs through ``cfg.decoder`` (see the module docstring)."""
    if cfg.engine == "atheris":
        return fuzz_atheris(cfg, out_dir)
    with _quiet():
        return _fuzz(cfg, out_dir, progress)


class _quiet:
    """Silence the ``hit_edge`` warnings (rate-limited per decoder, but every input gets a
    fresh decoder) while fuzzing; the report counts everything."""

    def __enter__(self):
        self.logger = logging.getLogger("hit_edge")
        self.level = self.logger.level
        self.logger.setLevel(logging.ERROR)

    def __exit__(self, *exc):
        self.logger.setLevel(self.level)


def _fuzz(cfg: FuzzConfig, out_dir: Path | None, progress: bool) -> FuzzReport:
    from tqdm import tqdm

    report = FuzzReport(cfg.decoder, cfg.engine, cfg.seed)
    reasons: Counter = Counter()
    escape_types: Counter = Counter()
    if cfg.decoder == "ars408":
        gen = CanStreams(cfg)
        items: Iterator = iter(gen)
        target = _ars408_target(gen.db)
    else:
        items = binary_inputs(cfg) if cfg.decoder == "wire-binary" else json_inputs(cfg)
        target = _wire_target(cfg.decoder)
    t0 = time.perf_counter()
    bar = tqdm(total=cfg.inputs, desc=f"fuzz {cfg.decoder}", unit="in", disable=not progress, mininterval=1.0)
    for i in range(cfg.inputs):
        item = next(items)
        if cfg.decoder == "ars408":
            report.messages += len(item)
        try:
            outcome, detail = target(item)
        except Exception as exc:  # an escape: exactly what this tool looks for
            report.escapes += 1
            escape_types[f"{type(exc).__name__}: {decode_reason(exc)}"] += 1
            _save(out_dir, report, i, item, traceback.format_exc(), cfg)
            outcome, detail = "escape", None
        if outcome == "oracle":
            report.oracle_failures += 1
            escape_types[f"oracle: {detail}"] += 1
            _save(out_dir, report, i, item, str(detail), cfg)
        elif outcome == "rejected":
            report.rejected += 1
        elif outcome == "decoded":
            report.decoded += 1
        if cfg.decoder == "ars408" and isinstance(detail, tuple):
            reasons.update(detail[0])
            report.cycles_emitted += detail[1]
        elif outcome == "rejected":
            reasons[detail] += 1
        bar.update(1)
    bar.close()
    report.inputs = cfg.inputs
    report.wall_s = round(time.perf_counter() - t0, 2)
    report.reasons = dict(reasons.most_common(40))
    report.escape_types = dict(escape_types.most_common())
    return report


# -- atheris ------------------------------------------------------------------------------
_ATHERIS_CHILD = r"""
import json, sys, atheris
with atheris.instrument_imports():
    import transports.wire, transports.can_ars408, hit.schema, transports.frames
from reliability.fuzz import atheris_harness
import logging
logging.getLogger("hit_edge").setLevel(logging.ERROR)
target, counts = atheris_harness(sys.argv[1], sys.argv[2])
atheris.Setup([sys.argv[0], *sys.argv[3:]], target)
atheris.Fuzz()
"""


def atheris_harness(decoder: str, counts_path: str):
    """(TestOneInput, counts) for atheris: every input goes through the same target as the
    mutation engine; escapes are counted (not raised, so the run goes on) into
    ``counts_path`` (JSON, rewritten every 500 inputs and on every escape: the count may miss
    the last < 500). wire-binary: the first byte picks raw bytes (bit 7) or a kind whose
    header is sealed around the rest (so coverage guidance reaches the body decoder)."""
    from transports.can_ars408 import load_dbc

    counts: Counter = Counter()
    escapes: Counter = Counter()
    if decoder == "ars408":
        db = load_dbc()
        inner = _ars408_target(db)

        def target(data: bytes):
            # 12 bytes per message: id u16 (bit 15: extended), dlc u8, flags u8, 8 data bytes
            stream, t = [], 0.0
            for k in range(0, len(data) - 11, 12):
                fid, dlc, flags = struct.unpack_from("<HBB", data, k)
                t += (flags >> 4) * 0.005
                stream.append(_Msg(fid & 0x7FF, data[k + 4:k + 4 + min(8, dlc & 0xF)], t, ext=bool(fid >> 15),
                                   err=bool(flags & 1), rtr=bool(flags & 2)))
            counts["messages"] += len(stream)
            return inner(stream)
    elif decoder == "wire-binary":
        inner_w = _wire_target(decoder)

        def target(data: bytes):
            # first byte: bit 7 set -> the rest as raw bytes; else kind = its low 2 bits and the
            # rest is a body behind a sealed header (length, CRC), so the body decoder is reached
            if not data or data[0] & 0x80:
                return inner_w(data[1:])
            return inner_w(_seal(struct.pack("<4sBBH", b"HITW", 1, data[0] & 3, 0), data[1:]))
    else:
        target = _wire_target(decoder)

    def one(data: bytes) -> None:
        counts["inputs"] += 1
        try:
            outcome, detail = target(data)
        except Exception as exc:
            outcome, detail = "escape", None
            escapes[f"{type(exc).__name__}: {decode_reason(exc)}"] += 1
        counts[outcome] += 1
        if decoder == "ars408" and outcome in ("decoded", "rejected"):
            counts["cycles"] += detail[1]
        if outcome in ("escape", "oracle") or counts["inputs"] % 500 == 0:
            Path(counts_path).write_text(json.dumps({"counts": counts, "escapes": escapes}))

    return one, counts


def _atheris_corpus(decoder: str, d: Path, seed: int) -> None:
    from transports import wire

    d.mkdir(parents=True, exist_ok=True)
    if decoder == "ars408":
        log = can_log_messages()
        starts = [i for i, m in enumerate(log) if m.arbitration_id == 0x60A]
        for c in range(0, 40, 4):
            blob = b""
            for m in log[starts[c]:starts[c + 1]]:
                data = bytes(m.data)[:8]
                blob += struct.pack("<HBB", m.arbitration_id, len(data), 1 << 4) + data.ljust(8, b"\0")
            (d / f"cycle{c}").write_bytes(blob)
        return
    for k, f in enumerate(wire_seed_frames(seed)):
        if decoder == "wire-binary":
            b = wire.encode_binary(f)
            (d / f"seed{k}").write_bytes(bytes([b[5]]) + b[16:])     # kind byte + body (see the harness)
        else:
            (d / f"seed{k}").write_bytes(wire.encode_json(f))


def fuzz_atheris(cfg: FuzzConfig, out_dir: Path | None = None) -> FuzzReport:
    """``cfg.inputs`` atheris runs of ``cfg.decoder`` in a child process."""
    try:
        import atheris  # noqa: F401
    except ImportError as exc:
        raise ConfigError("--engine atheris needs the atheris package (pip install -e '.[test]')") from exc
    report = FuzzReport(cfg.decoder, "atheris", cfg.seed)
    with tempfile.TemporaryDirectory(prefix="hit-fuzz-") as tmp:
        tmp = Path(tmp)
        corpus = tmp / "corpus"
        _atheris_corpus(cfg.decoder, corpus, cfg.seed)
        counts_path = tmp / "counts.json"
        max_len = 4096 if cfg.decoder != "ars408" else 12 * 120
        cmd = [sys.executable, "-c", _ATHERIS_CHILD, cfg.decoder, str(counts_path), f"-runs={cfg.inputs}",
               f"-seed={cfg.seed + 1}", f"-max_len={max_len}", "-print_final_stats=1", str(corpus)]
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True, cwd=Path(__file__).resolve().parents[1])
        report.wall_s = round(time.perf_counter() - t0, 2)
        if not counts_path.exists():
            raise ConfigError(f"atheris child failed (exit {proc.returncode}): {proc.stderr[-2000:]}")
        res = json.loads(counts_path.read_text())
    c, esc = Counter(res["counts"]), Counter(res["escapes"])
    report.inputs, report.decoded, report.rejected = c["inputs"], c["decoded"], c["rejected"]
    report.escapes, report.oracle_failures, report.messages = c["escape"], c["oracle"], c["messages"]
    report.cycles_emitted = c["cycles"]
    report.escape_types = dict(esc)
    if out_dir is not None and (report.escapes or report.oracle_failures):
        (out_dir / f"atheris-{cfg.decoder}.log").write_text(proc.stderr[-20000:])
    return report


# =========================================================================================
# CLI
# =========================================================================================
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--decoder", choices=(*DECODERS, "runtime", "all"), default="all",
                   help="decoder under test; 'runtime': bad tracked objects per category against a twin runtime "
                        "(reliability.bad_objects, --inputs injections per category, default 50); "
                        "default: all, one after another")
    p.add_argument("--inputs", type=int, default=100_000, help="payloads / CAN streams per decoder (default 100000)")
    p.add_argument("--seed", type=int, default=0, help="generator seed (default 0): a run is reproducible")
    p.add_argument("--random-share", type=float, default=FuzzConfig.random_share,
                   help="share of pure random inputs; the rest mutate valid messages (default 0.15)")
    p.add_argument("--engine", choices=ENGINES, default="mutate",
                   help="mutate: this module's structure-aware generator; atheris: coverage-guided (needs atheris)")
    p.add_argument("--out", type=Path, default=Path("runs/fuzz"),
                   help="directory for fuzz-DECODER[-ENGINE].json reports and escaping inputs (default runs/fuzz)")
    p.add_argument("--save", type=int, default=20, help="most escaping inputs to save per decoder (default 20)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    decoders = (*DECODERS, "runtime") if args.decoder == "all" else (args.decoder,)
    args.out.mkdir(parents=True, exist_ok=True)
    bad = 0
    for d in decoders:
        if d == "runtime":
            bad += _run_bad_objects(args)
            continue
        cfg = FuzzConfig(decoder=d, inputs=args.inputs, seed=args.seed, random_share=args.random_share,
                         save=args.save, engine=args.engine)
        rep = fuzz(cfg, args.out, progress=not args.no_progress)
        suffix = "" if cfg.engine == "mutate" else f"-{cfg.engine}"
        path = args.out / f"fuzz-{d}{suffix}.json"
        path.write_text(json.dumps(rep.to_dict(), indent=1, allow_nan=True) + "\n")
        print(rep.summary())
        for k, v in rep.escape_types.items():
            print(f"  ESCAPE x{v}: {k}")
        print(f"  report: {path}")
        bad += rep.escapes + rep.oracle_failures
    return 1 if bad else 0


def _run_bad_objects(args: argparse.Namespace) -> int:
    """``--decoder runtime``: ``reliability.bad_objects`` -> ``OUT/bad-objects.json``; returns
    the frames lost plus the undetected injections (0 is a pass)."""
    from hit.paths import RUNTIME_ONNX
    from reliability import bad_objects

    n = args.inputs if args.decoder == "runtime" else 50
    t0 = time.perf_counter()
    with _quiet():
        cats = bad_objects.run_categories(n_inject=n, seed=args.seed, progress=not args.no_progress)
    doc = bad_objects.report(cats, args.seed, f"hit/weights/{RUNTIME_ONNX.name} (scene-level static int8, "
                                              "the runtime default, 1 thread)", model_path=RUNTIME_ONNX)
    doc["wall_s"] = round(time.perf_counter() - t0, 1)
    path = args.out / "bad-objects.json"
    path.write_text(json.dumps(doc, indent=1) + "\n")
    bad = 0
    for c in cats:
        print(f"{c.category}: {c.inputs} injections, {c.detected} detected, {c.frames_lost} frames lost, "
              f"{c.changed} with changed answers")
        bad += c.frames_lost + (c.inputs - c.detected)
    print(f"  report: {path}")
    return bad
