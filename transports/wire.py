"""The hit-edge wire format, version 1: how frames travel over Zenoh (and into files).

``docs/wire-format.md`` is the normative description; this module implements it. Two
encodings of the same three kinds of message (``TrackFrame``, ``PredictionFrame``,
``Diagnostics``):

- **binary** (default): little-endian, a 16-byte header (magic ``HITW``, version, kind,
  flags, body length, CRC-32 of the body) then the body. Compact and exact.
- **json**: one UTF-8 JSON object, readable by standard tools (``jq``, ``zenoh ...
  --decoder text``); floats are exact (shortest repr), non-finite ones are the strings
  ``"NaN"``, ``"Infinity"``, ``"-Infinity"``.

``decode(data)`` tells them apart by the first byte. Decoding is bounded: every length read
from the data is checked against the documented maxima and against the bytes actually
present before anything is allocated; every failure raises ``hit.errors.DecodeError``
naming the kind, the byte offset (binary) or JSON path and the reason -- no other exception
leaves the decoders (fuzzed: ``hit-edge fuzz``, ``tests/test_fuzz_decoders.py``). The one
allocation larger than the payload is a prediction frame's fixed-size, mode-padded arrays
(at most ``MAX_OBJECTS`` x 4.5 kB = 18.4 MB, the in-memory format of ``PredictionFrame``).

``repairs``: a track frame with a repeated ``track_id`` is a ``DecodeError`` by default; given
a Counter, the decoders keep the first row of each id, drop the later ones and count them in
``repairs[DUPLICATE_ROWS]`` (one bad row must not cost the other objects their frame).
"""
from __future__ import annotations

import json
import math
import struct
import zlib
from collections import Counter

import numpy as np

from hit.errors import DecodeError, HitEdgeError
from hit.schema import COLUMNS, Tracks

from .frames import (
    DT_S, HORIZON, MAX_MODES, N_FIELDS, POINT_FIELDS, WIRE_TRACK_COLUMNS, Diagnostics, FrameError,
    PredictionFrame, TrackFrame, hand_over,
)

Frame = TrackFrame | PredictionFrame | Diagnostics

VERSION = 1
MAGIC = b"HITW"
KIND_TRACK, KIND_PREDICTION, KIND_DIAGNOSTICS = 1, 2, 3
KIND_NAMES = {KIND_TRACK: "track_frame", KIND_PREDICTION: "prediction_frame", KIND_DIAGNOSTICS: "diagnostics"}
JSON_FORMAT = "hit-edge-wire"

# -- documented maxima (docs/wire-format.md, "Limits") -------------------------------------
MAX_STR_BYTES = 255          #: source id, node name, reason: UTF-8 bytes (u8 length prefix)
MAX_OBJECTS = 4096           #: rows of a track frame / objects of a prediction frame
MAX_REASONS = 64             #: entries of each diagnostics count map
MAX_BODY_BYTES = 32 << 20    #: binary body bytes (a full 4096 x 9-mode prediction is ~18.7 MB)
MAX_JSON_BYTES = 64 << 20    #: a JSON message, bytes

HEADER = struct.Struct("<4sBBHII")          # magic, version, kind, flags, body_len, crc32
COMMON = struct.Struct("<dQ")               # t, seq (after the source string)
PRED_HEAD = struct.Struct("<IBBH")           # n_objects, horizon, n_fields, dt_ms
OBJ_HEAD = struct.Struct("<qdBB")            # track_id, t_obj, flags, n_modes
DIAG_FIXED = struct.Struct("<ddBII")         # processing_ms, cyclic_ms, in_time, received, predicted
DT_MS = int(round(DT_S * 1000))

#: (column, numpy little-endian dtype) of a track frame's columns, in wire order
TRACK_WIRE_DTYPES = tuple((k, COLUMNS[k].newbyteorder("<")) for k in WIRE_TRACK_COLUMNS)
TRACK_ROW_BYTES = sum(d.itemsize for _, d in TRACK_WIRE_DTYPES)   # 84
_F32 = np.dtype("<f4")
_F32_MAX = float(np.finfo(np.float32).max)
#: the ``repairs`` reason of a repeated track_id's later rows (see the module docstring)
DUPLICATE_ROWS = "duplicate track_id in one frame (later rows dropped)"


def _short(v) -> str:
    """repr of an untrusted value, cut to 40 characters (error messages stay small)."""
    s = repr(v) if not isinstance(v, (list, dict)) else f"<{type(v).__name__} of {len(v)}>"
    return s if len(s) <= 40 else s[:37] + "..."


# =========================================================================================
# public API
# =========================================================================================
def encode(frame: Frame, fmt: str = "binary") -> bytes:
    """Encode a frame as ``fmt`` ("binary" or "json") bytes."""
    if fmt == "binary":
        return encode_binary(frame)
    if fmt == "json":
        return encode_json(frame)
    raise HitEdgeError(f"wire: unknown format {fmt!r}; choose 'binary' or 'json'")


def decode(data: bytes, repairs: Counter | None = None) -> Frame:
    """Decode binary or JSON wire bytes (detected from the first byte) into a frame.
    ``repairs``: see the module docstring."""
    data = _as_bytes(data)
    if data[:1] == MAGIC[:1]:
        return decode_binary(data, repairs)
    if data[:64].lstrip()[:1] == b"{":
        return decode_json(data, repairs)
    raise DecodeError(f"wire: neither binary (magic {MAGIC!r}) nor JSON ('{{'): starts with {bytes(data[:8])!r}")


def _as_bytes(data) -> bytes:
    if isinstance(data, (bytes, bytearray, memoryview)):
        return bytes(data)
    raise DecodeError(f"wire: expected bytes, got {type(data).__name__}")


# =========================================================================================
# binary
# =========================================================================================
def _str8(s: str, what: str) -> bytes:
    b = s.encode("utf-8")
    if len(b) > MAX_STR_BYTES:
        raise HitEdgeError(f"wire: {what} {s[:40]!r}... is {len(b)} UTF-8 bytes, more than {MAX_STR_BYTES}")
    return bytes([len(b)]) + b


def _common(frame) -> bytes:
    return _str8(frame.source, "source id") + COMMON.pack(frame.t, frame.seq)


def encode_binary(frame: Frame) -> bytes:
    """Binary wire bytes of ``frame`` (header + body)."""
    if isinstance(frame, TrackFrame):
        kind, body = KIND_TRACK, _encode_track_body(frame)
    elif isinstance(frame, PredictionFrame):
        kind, body = KIND_PREDICTION, _encode_prediction_body(frame)
    elif isinstance(frame, Diagnostics):
        kind, body = KIND_DIAGNOSTICS, _encode_diagnostics_body(frame)
    else:
        raise HitEdgeError(f"wire: cannot encode {type(frame).__name__}")
    if len(body) > MAX_BODY_BYTES:
        raise HitEdgeError(f"wire: {KIND_NAMES[kind]} body of {len(body)} bytes exceeds {MAX_BODY_BYTES}")
    return HEADER.pack(MAGIC, VERSION, kind, 0, len(body), zlib.crc32(body)) + body


def _encode_track_body(f: TrackFrame) -> bytes:
    n = len(f.tracks)
    if n > MAX_OBJECTS:
        raise HitEdgeError(f"wire: track frame {f.source!r} seq {f.seq} has {n} rows, more than {MAX_OBJECTS}")
    parts = [_common(f), struct.pack("<I", n)]
    for name, dtype in TRACK_WIRE_DTYPES:
        parts.append(np.ascontiguousarray(getattr(f.tracks, name), dtype=dtype).tobytes())
    return b"".join(parts)


def _encode_prediction_body(f: PredictionFrame) -> bytes:
    n = len(f)
    if n > MAX_OBJECTS:
        raise HitEdgeError(f"wire: prediction frame {f.source!r} seq {f.seq} has {n} objects, more than {MAX_OBJECTS}")
    parts = [_common(f), PRED_HEAD.pack(n, HORIZON, N_FIELDS, DT_MS)]
    probs = f.probs.astype(_F32, copy=False)
    points = f.points.astype(_F32, copy=False)
    for i in range(n):
        m = int(f.n_modes[i])
        parts.append(OBJ_HEAD.pack(int(f.track_id[i]), float(f.t_obj[i]), 1 if f.cv_fallback[i] else 0, m))
        parts.append(probs[i, :m].tobytes())
        parts.append(points[i, :m].tobytes())
    return b"".join(parts)


def _encode_counts(counts: dict[str, int], what: str) -> bytes:
    if len(counts) > MAX_REASONS:
        raise HitEdgeError(f"wire: diagnostics {what} has {len(counts)} reasons, more than {MAX_REASONS}")
    return bytes([len(counts)]) + b"".join(_str8(k, f"{what} reason") + struct.pack("<I", v)
                                          for k, v in counts.items())


def _encode_diagnostics_body(d: Diagnostics) -> bytes:
    return b"".join([_common(d), _str8(d.node, "node name"),
                     DIAG_FIXED.pack(d.processing_time_ms, d.cyclic_time_ms, int(d.is_processing_in_time),
                                     d.received, d.predicted),
                     _encode_counts(d.shed, "shed"), _encode_counts(d.invalid, "invalid")])


class _Reader:
    """Bounded reader over one body: every read checks the bytes left first."""

    def __init__(self, data: bytes, start: int, kind: str):
        self.data, self.off, self.kind = data, start, kind

    def fail(self, reason: str) -> DecodeError:
        return DecodeError(f"wire: {self.kind}: {reason} (at byte {self.off} of {len(self.data)})")

    def left(self) -> int:
        return len(self.data) - self.off

    def need(self, n: int, what: str) -> None:
        if n > self.left():
            raise self.fail(f"truncated: {what} needs {n} bytes, {self.left()} left")

    def unpack(self, st: struct.Struct, what: str) -> tuple:
        self.need(st.size, what)
        out = st.unpack_from(self.data, self.off)
        self.off += st.size
        return out

    def str8(self, what: str) -> str:
        (n,) = self.unpack(_U8, f"{what} length")
        self.need(n, what)
        raw = self.data[self.off:self.off + n]
        self.off += n
        try:
            return raw.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise self.fail(f"{what} is not UTF-8: {exc}") from exc

    def array(self, dtype: np.dtype, count: int, what: str) -> np.ndarray:
        nbytes = count * dtype.itemsize
        self.need(nbytes, what)
        out = np.frombuffer(self.data, dtype=dtype, count=count, offset=self.off)
        self.off += nbytes
        return out


_U8 = struct.Struct("<B")
_U32 = struct.Struct("<I")


def read_header(data: bytes) -> tuple[int, int, int]:
    """Check the 16-byte header; return (kind, body_len, body offset). Raises DecodeError."""
    data = _as_bytes(data)
    if len(data) < HEADER.size:
        raise DecodeError(f"wire: truncated header: {len(data)} bytes, need {HEADER.size}")
    magic, version, kind, flags, body_len, crc = HEADER.unpack_from(data, 0)
    if magic != MAGIC:
        raise DecodeError(f"wire: bad magic {magic!r}, expected {MAGIC!r}")
    if version != VERSION:
        raise DecodeError(f"wire: unsupported version {version} (this decoder reads version {VERSION})")
    if kind not in KIND_NAMES:
        raise DecodeError(f"wire: unknown kind {kind} (known: {sorted(KIND_NAMES)})")
    if flags != 0:
        raise DecodeError(f"wire: {KIND_NAMES[kind]}: reserved flags {flags:#06x} must be 0 in version {VERSION}")
    if body_len > MAX_BODY_BYTES:
        raise DecodeError(f"wire: {KIND_NAMES[kind]}: body length {body_len} exceeds the maximum {MAX_BODY_BYTES}")
    if len(data) - HEADER.size != body_len:
        raise DecodeError(f"wire: {KIND_NAMES[kind]}: header says {body_len} body bytes, got {len(data) - HEADER.size}")
    if zlib.crc32(memoryview(data)[HEADER.size:]) != crc:
        raise DecodeError(f"wire: {KIND_NAMES[kind]}: CRC-32 mismatch (garbled payload)")
    return kind, body_len, HEADER.size


def decode_binary(data: bytes, repairs: Counter | None = None) -> Frame:
    """Decode binary wire bytes. Raises DecodeError with the reason on any defect.
    ``repairs``: see the module docstring."""
    data = _as_bytes(data)
    kind, _, start = read_header(data)
    r = _Reader(data, start, KIND_NAMES[kind])
    source = r.str8("source id")
    t, seq = r.unpack(COMMON, "t/seq")
    try:
        if kind == KIND_TRACK:
            frame = _decode_track(r, source, t, seq, repairs)
        elif kind == KIND_PREDICTION:
            frame = _decode_prediction(r, source, t, seq)
        else:
            frame = _decode_diagnostics(r, source, t, seq)
    except FrameError as exc:
        raise r.fail(f"inconsistent content: {exc}") from exc
    if r.left():
        raise r.fail(f"{r.left()} trailing bytes after the body")
    return frame


def _dedupe(cols: dict[str, np.ndarray], repairs: Counter | None) -> dict[str, np.ndarray]:
    """``cols`` without the later rows of a repeated track_id, counted in ``repairs``
    (unchanged when ``repairs`` is None: the frame then refuses the duplicates)."""
    ids = cols["track_id"]
    if repairs is None or len(ids) < 2:
        return cols
    _, first = np.unique(ids, return_index=True)
    if len(first) == len(ids):
        return cols
    keep = np.sort(first)
    repairs[DUPLICATE_ROWS] += len(ids) - len(keep)
    return {k: v[keep] for k, v in cols.items()}


def _decode_track(r: _Reader, source: str, t: float, seq: int, repairs: Counter | None = None) -> TrackFrame:
    (n,) = r.unpack(_U32, "row count")
    if n > MAX_OBJECTS:
        raise r.fail(f"row count {n} exceeds the maximum {MAX_OBJECTS}")
    r.need(n * TRACK_ROW_BYTES, f"{n} rows of {TRACK_ROW_BYTES} bytes")
    cols = _dedupe({name: r.array(dtype, n, f"column {name}").copy() for name, dtype in TRACK_WIRE_DTYPES}, repairs)
    n = len(cols["track_id"])
    cols["t"] = np.full(n, t)
    cols["source"] = np.zeros(n, np.int16)
    return TrackFrame(source, t, seq, Tracks(**cols, sources=(source,)))


def _decode_prediction(r: _Reader, source: str, t: float, seq: int) -> PredictionFrame:
    n, horizon, n_fields, dt_ms = r.unpack(PRED_HEAD, "prediction head")
    if n > MAX_OBJECTS:
        raise r.fail(f"object count {n} exceeds the maximum {MAX_OBJECTS}")
    if (horizon, n_fields, dt_ms) != (HORIZON, N_FIELDS, DT_MS):
        raise r.fail(f"horizon/fields/dt_ms = {horizon}/{n_fields}/{dt_ms}, version {VERSION} requires "
                     f"{HORIZON}/{N_FIELDS}/{DT_MS}")
    r.need(n * OBJ_HEAD.size, f"{n} object records")  # bounds the allocation below by the payload
    track_id = np.zeros(n, np.int64)
    t_obj = np.zeros(n, np.float64)
    cv = np.zeros(n, np.bool_)
    n_modes = np.zeros(n, np.int64)
    probs = np.zeros((n, MAX_MODES), np.float32)
    points = np.zeros((n, MAX_MODES, HORIZON, N_FIELDS), np.float32)
    per_mode = HORIZON * N_FIELDS
    for i in range(n):
        tid, to, flags, m = r.unpack(OBJ_HEAD, f"object {i} head")
        if flags & ~1:
            raise r.fail(f"object {i}: reserved flag bits {flags:#04x} must be 0")
        if m > MAX_MODES:
            raise r.fail(f"object {i}: {m} modes, more than {MAX_MODES}")
        track_id[i], t_obj[i], cv[i], n_modes[i] = tid, to, bool(flags & 1), m
        probs[i, :m] = r.array(_F32, m, f"object {i} probabilities")
        points[i, :m] = r.array(_F32, m * per_mode, f"object {i} points").reshape(m, HORIZON, N_FIELDS)
    return PredictionFrame(source, t, seq, n_modes=n_modes, **hand_over(
        track_id=track_id, t_obj=t_obj, cv_fallback=cv, probs=probs, points=points))


def _decode_counts(r: _Reader, what: str) -> dict[str, int]:
    (k,) = r.unpack(_U8, f"{what} count")
    if k > MAX_REASONS:
        raise r.fail(f"{what}: {k} reasons, more than {MAX_REASONS}")
    out = {}
    for _ in range(k):
        reason = r.str8(f"{what} reason")
        (v,) = r.unpack(_U32, f"{what} count")
        if reason in out:
            raise r.fail(f"{what}: reason {reason!r} repeated")
        out[reason] = v
    return out


def _decode_diagnostics(r: _Reader, source: str, t: float, seq: int) -> Diagnostics:
    node = r.str8("node name")
    proc, cyc, in_time, received, predicted = r.unpack(DIAG_FIXED, "diagnostics fields")
    if in_time not in (0, 1):
        raise r.fail(f"is_processing_in_time must be 0 or 1, got {in_time}")
    shed = _decode_counts(r, "shed")
    invalid = _decode_counts(r, "invalid")
    return Diagnostics(node=node, source=source, seq=seq, t=t, processing_time_ms=proc, cyclic_time_ms=cyc,
                       is_processing_in_time=bool(in_time), received=received, predicted=predicted,
                       shed=shed, invalid=invalid)


# =========================================================================================
# JSON
# =========================================================================================
_NONFINITE = {"NaN": math.nan, "Infinity": math.inf, "-Infinity": -math.inf}


def _jf(x: float):
    """A float for JSON: itself when finite, else "NaN" / "Infinity" / "-Infinity"."""
    x = float(x)
    if math.isfinite(x):
        return x
    return "NaN" if math.isnan(x) else ("Infinity" if x > 0 else "-Infinity")


def _jf_list(arr: np.ndarray):
    """Nested lists of an array; float32 values become the float64 equal to them (exact)."""
    a = np.asarray(arr, dtype=np.float64)
    if np.isfinite(a).all():
        return a.tolist()
    return np.vectorize(_jf, otypes=[object])(a).tolist()


def encode_json(frame: Frame) -> bytes:
    """JSON wire bytes (UTF-8, one object) of ``frame``."""
    head = {"format": JSON_FORMAT, "version": VERSION}
    if isinstance(frame, TrackFrame):
        tr = frame.tracks
        cols = {name: (getattr(tr, name).tolist() if COLUMNS[name].kind in "iu" else _jf_list(getattr(tr, name)))
                for name in WIRE_TRACK_COLUMNS}
        objs = [{name: cols[name][i] for name in WIRE_TRACK_COLUMNS} for i in range(len(tr))]
        doc = {**head, "kind": "track_frame", "source": frame.source, "t": _jf(frame.t), "seq": frame.seq,
               "objects": objs}
    elif isinstance(frame, PredictionFrame):
        objs = []
        for i in range(len(frame)):
            m = int(frame.n_modes[i])
            probs, points = _jf_list(frame.probs[i, :m]), _jf_list(frame.points[i, :m])
            objs.append({"track_id": int(frame.track_id[i]), "t": _jf(frame.t_obj[i]),
                         "cv_fallback": bool(frame.cv_fallback[i]),
                         "modes": [{"prob": probs[k], "points": points[k]} for k in range(m)]})
        doc = {**head, "kind": "prediction_frame", "source": frame.source, "t": _jf(frame.t), "seq": frame.seq,
               "horizon": HORIZON, "dt_s": DT_S, "fields": list(POINT_FIELDS), "objects": objs}
    elif isinstance(frame, Diagnostics):
        d = frame
        doc = {**head, "kind": "diagnostics", "node": d.node, "source": d.source, "t": _jf(d.t), "seq": d.seq,
               "processing_time_ms": _jf(d.processing_time_ms), "cyclic_time_ms": _jf(d.cyclic_time_ms),
               "is_processing_in_time": d.is_processing_in_time, "received": d.received,
               "predicted": d.predicted, "shed": dict(d.shed), "invalid": dict(d.invalid)}
    else:
        raise HitEdgeError(f"wire: cannot encode {type(frame).__name__}")
    return json.dumps(doc, allow_nan=False, separators=(",", ":")).encode("utf-8")


class _J:
    """Typed access to a parsed JSON document, with the JSON path in every error."""

    def __init__(self, kind: str):
        self.kind = kind

    def fail(self, path: str, reason: str) -> DecodeError:
        return DecodeError(f"wire json: {self.kind}: {path}: {reason}")

    def get(self, obj, key: str, path: str):
        if not isinstance(obj, dict):
            raise self.fail(path, f"expected an object, got {type(obj).__name__}")
        if key not in obj:
            raise self.fail(f"{path}.{key}", "missing")
        return obj[key]

    def num(self, v, path: str) -> float:
        if isinstance(v, bool) or not isinstance(v, (int, float, str)):
            raise self.fail(path, f"expected a number, got {type(v).__name__}")
        if isinstance(v, str):
            if v not in _NONFINITE:
                raise self.fail(path, f"string {v[:20]!r} is not a number (only NaN, Infinity, -Infinity)")
            return _NONFINITE[v]
        try:
            return float(v)
        except OverflowError as exc:
            raise self.fail(path, "integer out of the float64 range") from exc

    def f32(self, v, path: str) -> float:
        """A number that fits a float32 (non-finite allowed; a finite value past its range is
        refused rather than silently turned into inf)."""
        x = self.num(v, path)
        if math.isfinite(x) and abs(x) > _F32_MAX:
            raise self.fail(path, f"{x!r} is outside the float32 range")
        return x

    def int_(self, v, path: str, lo: int, hi: int) -> int:
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.fail(path, f"expected an integer, got {type(v).__name__}")
        if not lo <= v <= hi:
            raise self.fail(path, f"{v} outside [{lo}, {hi}]")
        return v

    def bool_(self, v, path: str) -> bool:
        if not isinstance(v, bool):
            raise self.fail(path, f"expected true/false, got {type(v).__name__}")
        return v

    def str_(self, v, path: str) -> str:
        if not isinstance(v, str) or not v:
            raise self.fail(path, f"expected a non-empty string, got {type(v).__name__}")
        if len(v.encode("utf-8")) > MAX_STR_BYTES:
            raise self.fail(path, f"longer than {MAX_STR_BYTES} UTF-8 bytes")
        return v

    def list_(self, v, path: str, max_len: int) -> list:
        if not isinstance(v, list):
            raise self.fail(path, f"expected an array, got {type(v).__name__}")
        if len(v) > max_len:
            raise self.fail(path, f"{len(v)} entries, more than {max_len}")
        return v

    def counts(self, v, path: str) -> dict[str, int]:
        if not isinstance(v, dict):
            raise self.fail(path, f"expected an object of counts, got {type(v).__name__}")
        if len(v) > MAX_REASONS:
            raise self.fail(path, f"{len(v)} reasons, more than {MAX_REASONS}")
        return {self.str_(k, f"{path} key"): self.int_(c, f"{path}.{k}", 0, 2**32 - 1) for k, c in v.items()}


def decode_json(data: bytes, repairs: Counter | None = None) -> Frame:
    """Decode JSON wire bytes. Raises DecodeError (with the JSON path) on any defect.
    ``repairs``: see the module docstring."""
    data = _as_bytes(data)
    if len(data) > MAX_JSON_BYTES:
        raise DecodeError(f"wire json: {len(data)} bytes exceeds the maximum {MAX_JSON_BYTES}")
    try:
        doc = json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        # ValueError: json.JSONDecodeError, and an integer of more than
        # sys.get_int_max_str_digits() digits
        raise DecodeError(f"wire json: not valid UTF-8 JSON: {str(exc)[:200]}") from exc
    j = _J("?")
    if j.get(doc, "format", "$") != JSON_FORMAT:
        raise j.fail("$.format", f"expected {JSON_FORMAT!r}, got {_short(doc['format'])}")
    version = j.get(doc, "version", "$")
    if type(version) is not int or version != VERSION:
        raise j.fail("$.version", f"unsupported version {_short(version)} (this decoder reads {VERSION})")
    kind = j.get(doc, "kind", "$")
    if not isinstance(kind, str) or kind not in KIND_NAMES.values():
        raise j.fail("$.kind", f"unknown kind {_short(kind)}")
    j.kind = kind
    source = j.str_(j.get(doc, "source", "$"), "$.source")
    t = j.num(j.get(doc, "t", "$"), "$.t")
    seq = j.int_(j.get(doc, "seq", "$"), "$.seq", 0, 2**64 - 1)
    try:
        if kind == "track_frame":
            return _json_track(j, doc, source, t, seq, repairs)
        if kind == "prediction_frame":
            return _json_prediction(j, doc, source, t, seq)
        return _json_diagnostics(j, doc, source, t, seq)
    except FrameError as exc:
        raise j.fail("$", f"inconsistent content: {exc}") from exc


def _json_track(j: _J, doc, source, t, seq, repairs: Counter | None = None) -> TrackFrame:
    objs = j.list_(j.get(doc, "objects", "$"), "$.objects", MAX_OBJECTS)
    n = len(objs)
    cols = {name: np.zeros(n, COLUMNS[name]) for name in WIRE_TRACK_COLUMNS}
    for i, o in enumerate(objs):
        p = f"$.objects[{i}]"
        for name in WIRE_TRACK_COLUMNS:
            v = j.get(o, name, p)
            dt = COLUMNS[name]
            if dt.kind in "iu":
                info = np.iinfo(dt)
                cols[name][i] = j.int_(v, f"{p}.{name}", int(info.min), int(info.max))
            else:
                cols[name][i] = j.num(v, f"{p}.{name}")
    cols = _dedupe(cols, repairs)
    n = len(cols["track_id"])
    cols["t"] = np.full(n, t)
    cols["source"] = np.zeros(n, np.int16)
    return TrackFrame(source, t, seq, Tracks(**cols, sources=(source,)))


def _json_prediction(j: _J, doc, source, t, seq) -> PredictionFrame:
    horizon = j.get(doc, "horizon", "$")
    fields_ = j.get(doc, "fields", "$")
    if horizon != HORIZON or fields_ != list(POINT_FIELDS):
        raise j.fail("$.horizon/$.fields", f"version {VERSION} requires horizon {HORIZON} and fields "
                                           f"{list(POINT_FIELDS)}, got {horizon!r} / {fields_!r}")
    dt = j.num(j.get(doc, "dt_s", "$"), "$.dt_s")
    if not abs(dt - DT_S) <= 1e-9:
        raise j.fail("$.dt_s", f"version {VERSION} requires {DT_S}, got {dt}")
    objs = j.list_(j.get(doc, "objects", "$"), "$.objects", MAX_OBJECTS)
    n = len(objs)
    track_id = np.zeros(n, np.int64)
    t_obj = np.zeros(n, np.float64)
    cv = np.zeros(n, np.bool_)
    n_modes = np.zeros(n, np.int64)
    probs = np.zeros((n, MAX_MODES), np.float32)
    points = np.zeros((n, MAX_MODES, HORIZON, N_FIELDS), np.float32)
    for i, o in enumerate(objs):
        p = f"$.objects[{i}]"
        track_id[i] = j.int_(j.get(o, "track_id", p), f"{p}.track_id", -2**63, 2**63 - 1)
        t_obj[i] = j.num(j.get(o, "t", p), f"{p}.t")
        cv[i] = j.bool_(j.get(o, "cv_fallback", p), f"{p}.cv_fallback")
        modes = j.list_(j.get(o, "modes", p), f"{p}.modes", MAX_MODES)
        n_modes[i] = len(modes)
        for k, mode in enumerate(modes):
            pm = f"{p}.modes[{k}]"
            probs[i, k] = j.f32(j.get(mode, "prob", pm), f"{pm}.prob")
            pts = j.list_(j.get(mode, "points", pm), f"{pm}.points", HORIZON)
            if len(pts) != HORIZON:
                raise j.fail(f"{pm}.points", f"{len(pts)} points, expected {HORIZON}")
            for s, pt in enumerate(pts):
                pp = f"{pm}.points[{s}]"
                pt = j.list_(pt, pp, N_FIELDS)
                if len(pt) != N_FIELDS:
                    raise j.fail(pp, f"{len(pt)} values, expected {N_FIELDS} {POINT_FIELDS}")
                points[i, k, s] = [j.f32(v, f"{pp}[{q}]") for q, v in enumerate(pt)]
    return PredictionFrame(source, t, seq, n_modes=n_modes, **hand_over(
        track_id=track_id, t_obj=t_obj, cv_fallback=cv, probs=probs, points=points))


def _json_diagnostics(j: _J, doc, source, t, seq) -> Diagnostics:
    g = lambda k: j.get(doc, k, "$")
    return Diagnostics(node=j.str_(g("node"), "$.node"), source=source, seq=seq, t=t,
                       processing_time_ms=j.num(g("processing_time_ms"), "$.processing_time_ms"),
                       cyclic_time_ms=j.num(g("cyclic_time_ms"), "$.cyclic_time_ms"),
                       is_processing_in_time=j.bool_(g("is_processing_in_time"), "$.is_processing_in_time"),
                       received=j.int_(g("received"), "$.received", 0, 2**32 - 1),
                       predicted=j.int_(g("predicted"), "$.predicted", 0, 2**32 - 1),
                       shed=j.counts(g("shed"), "$.shed"), invalid=j.counts(g("invalid"), "$.invalid"))
