"""Bad tracked objects, counted per category (``hit-edge fuzz --decoder runtime``): the
figures behind the "bad tracked objects" rows of ``docs/reliability.md``.

Method: a twin-runtime differential test on a steady scene (``n_objects`` vehicles in lanes
3.5 m apart at 18-24 m/s, 10 Hz). Runtime A sees the stream with a defect injected every
``every`` frames (a random object / frame, seeded); twin B sees the same stream with the
defect removed (the bad rows deleted, the bad frame not sent). Both run the same predictor
(by default the runtime's default model ``hit.paths.RUNTIME_ONNX``, the scene-level static
int8 HiT (S), 1 thread). Per injection:

- *detected*: A counted the defect under its reason (``Diagnostics.invalid`` /
  ``shed`` / ``runtime.stats`` / ``buffers.restarts`` / the source's ``dropped``);
- *lost*: a good object of the injected frame, or of the frame after it, that B answers and
  A does not, or that A answers by constant velocity where B used the model. "Frames lost"
  counts injections with any such object; it must be 0.
- *changed*: any bit of a good object's answer (points, probabilities, modes, fallback flag)
  differs between A and B -- the strong claim (bit-identical) holds where it is 0.
  ``compared`` counts the good objects' model answers (B used the model) the claim covers, so
  a 0 is not the trivial one of constant-velocity answers only.

Scene-level model. Every target's answer of the shipped model sees its neighbours' histories,
so a defect that reached the scene would legitimately move the neighbours' answers. It does
not reach it: the sanitizer rejects a bad row before the track buffers, so at the injected
frame A's buffers hold what B's hold (the defect object absent for that frame, its earlier
history kept in both, still a neighbour agent of the scene in both) and the bit-identical
comparison stays the claim, with no tolerance. The one category where the runtimes' inputs
differ is the crowd of far objects: A keeps them up to the object capacity (the rest are shed)
in its buffers and featurizer, B never saw them; its *changed* count and note say so.

Categories where no defect-free twin exists -- an impossible jump, an id reused by another
object after a gap -- compare the *other* objects instead: each must still get a model
answer (``cv_fallback`` False) and the affected one must be answered at all.
"""
from __future__ import annotations

import random
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from hit.schema import Tracks
from transports import wire
from transports.frames import TrackFrame

TITLE = "Bad tracked objects (runtime entry, every source)"


@dataclass
class Category:
    """One category's tally."""

    category: str
    inputs: int = 0
    detected: int = 0
    frames_lost: int = 0
    changed: int = 0
    compared: int = 0
    max_point_diff_m: float = 0.0
    note: str = ""
    reasons: Counter = field(default_factory=Counter)

    def to_dict(self) -> dict:
        return {"category": self.category, "inputs": self.inputs, "detected": self.detected,
                "frames_lost": self.frames_lost, "answers_changed": self.changed,
                "model_answers_compared": self.compared, "max_point_diff_m": self.max_point_diff_m,
                "note": self.note,
                "reasons": dict(self.reasons)}


class Scene:
    """The steady scene: frame k at t0 + 0.1 k; object i in lane i at its own speed."""

    def __init__(self, n_objects: int = 8, t0: float = 1000.0):
        self.n, self.t0 = n_objects, t0
        self.v = 18.0 + 6.0 * (np.arange(n_objects) % 4) / 3.0

    def cols(self, k: int) -> dict[str, np.ndarray]:
        n, t = self.n, 0.1 * k
        return dict(track_id=np.arange(n) + 100, x=3.5 * np.arange(n, dtype=float),
                    y=-40.0 + 9.0 * np.arange(n) + self.v * t,
                    vx=np.zeros(n), vy=self.v.copy(), ax=np.zeros(n), ay=np.zeros(n))

    def frame(self, k: int, cols: dict | None = None, t: float | None = None) -> TrackFrame:
        c = self.cols(k) if cols is None else cols
        return TrackFrame.from_rows("scene", self.t0 + 0.1 * k if t is None else t, k, **c)


def _without(cols: dict, rows) -> dict:
    keep = np.setdiff1d(np.arange(len(cols["track_id"])), np.asarray(rows, int))
    return {k: v[keep] for k, v in cols.items()}


def _frame_from(source: str, t: float, seq: int, cols: dict) -> TrackFrame:
    n = len(cols["track_id"])
    return TrackFrame(source, t, seq, Tracks.from_columns(t=np.full(n, t), sources=(source,), **cols))


def _compare(pa, pb, skip: set) -> tuple[bool, bool, int, float]:
    """(lost, changed, compared, diff) over the good objects (ids not in ``skip``) B answers:
    *lost* -- A does not answer one, or answers it by constant velocity where B used the model;
    *changed* -- an answer differs from B's in any bit (points, probabilities, modes, fallback
    flag); *compared* -- how many of B's answers compared were model answers; *diff* -- the
    largest |difference| of a point's x or y (m) between two answers with the same modes."""
    ia = {int(t): i for i, t in enumerate(pa.track_id.tolist())}
    lost = changed = False
    compared = 0
    diff = 0.0
    for j, tid in enumerate(pb.track_id.tolist()):
        if tid in skip:
            continue
        compared += int(not pb.cv_fallback[j])
        i = ia.get(tid)
        if i is None or (pa.cv_fallback[i] and not pb.cv_fallback[j]):
            lost = changed = True
            continue
        same_modes = pa.cv_fallback[i] == pb.cv_fallback[j] and pa.n_modes[i] == pb.n_modes[j]
        if (not same_modes or not np.array_equal(pa.points[i], pb.points[j])
                or not np.array_equal(pa.probs[i], pb.probs[j])):
            changed = True
            if same_modes:
                m = int(pa.n_modes[i])
                d = np.abs(pa.points[i][:m, :, :2].astype(np.float64) - pb.points[j][:m, :, :2])
                diff = max(diff, float(np.nanmax(d)) if d.size else 0.0)
    return lost, changed, compared, diff


def _runtime(predictor_factory, **budget):
    from edge.config import BudgetConfig, EdgeConfig, LoopConfig
    from edge.runtime import EdgeRuntime

    cfg = EdgeConfig(budget=BudgetConfig(**budget), loop=LoopConfig(warmup=False))
    return EdgeRuntime(cfg, predictor=predictor_factory())


def _counted(rt, diag) -> Counter:
    c = Counter(diag.invalid)
    c.update({f"shed: {k}": v for k, v in diag.shed.items()})
    return c


#: the categories checked against a defect-free twin runtime: name -> ``_inject`` kind
TWIN_KINDS = {
    "NaN / inf field": "nonfinite", "extreme value (position, speed, acceleration)": "extreme",
    "duplicate id in one frame (wire)": "dup", "timestamp duplicated": "t_dup",
    "timestamp out of order (late frame)": "t_late", "timestamp jumps forward by minutes (one frame)": "t_fwd",
    "timestamp goes backwards by minutes (one frame)": "t_back", "timestamp extreme (1e20 s)": "t_extreme",
    "empty frame": "empty", "frame of only invalid objects": "all_bad",
    "more objects than the budget (crowd of far objects)": "crowd",
}
#: the categories where the object must restart as a new track: name -> kind
RESTART_KINDS = {"impossible jump (one frame, 400 m)": "jump", "id reused by another object after a gap": "reuse"}


def run_categories(n_inject: int = 50, every: int = 12, n_objects: int = 8, seed: int = 0,
                   predictor_factory=None, progress: bool = True) -> list[Category]:
    """Every category, ``n_inject`` injections each (see the module docstring)."""
    from tqdm import tqdm

    if predictor_factory is None:
        predictor_factory = shipped_onnx_predictor
    r = random.Random(seed)
    scene = Scene(n_objects)
    bar = tqdm(total=(len(TWIN_KINDS) + len(RESTART_KINDS)) * n_inject, desc="bad objects", unit="inj",
               disable=not progress)
    out = [_twin_category(name, kind, scene, r, n_inject, every, predictor_factory, bar)
           for name, kind in TWIN_KINDS.items()]
    out += [_restart_category(name, kind, scene, r, n_inject, every, predictor_factory, bar)
            for name, kind in RESTART_KINDS.items()]
    bar.close()
    return out


def _twin_category(name: str, kind: str, scene: Scene, r: random.Random, n_inject: int, every: int,
                   predictor_factory, bar) -> Category:
    """One ``TWIN_KINDS`` category: runtime A sees the defect every ``every`` frames, its twin B
    the same stream without it; counts detections, reasons and frames lost (``_compare``)."""
    n_objects = scene.n
    cat = Category(name)
    a, b = _runtime(predictor_factory), _runtime(predictor_factory)
    k = 0
    for _ in range(40):                                   # 4 s of history first
        a.process(scene.frame(k))
        b.process(scene.frame(k))
        k += 1
    for _ in range(n_inject):
        for _ in range(every - 2):
            a.process(scene.frame(k))
            b.process(scene.frame(k))
            k += 1
        detected, bad_ids, fa, fb = _inject(kind, scene, k, r, a)
        if fa is not None:
            pa, da = a.process(fa)
            pb = b.process(fb)[0] if fb is not None else None
            got = _counted(a, da)
            cat.reasons.update(got)
            hit = detected(got, a)
        else:
            pa = pb = None
            hit = detected(Counter(), a)
        lost, changed, compared, diff = _compare(pa, pb, bad_ids) if pb is not None else (False, False, 0, 0.0)
        if kind in ("t_fwd", "t_back"):                   # no twin frame: every object must be answered
            lost = pa is None or len(pa) != n_objects
        if not (kind.startswith("t_") or kind == "empty"):
            k += 1                                    # the injected frame took index k
        nxt = scene.frame(k)
        pa2, _ = a.process(nxt)
        pb2, _ = b.process(nxt)
        lost2, changed2, compared2, diff2 = _compare(pa2, pb2, set())
        lost, changed = lost or lost2, changed or changed2
        cat.changed += int(changed)
        cat.compared += compared + compared2
        cat.max_point_diff_m = max(cat.max_point_diff_m, diff, diff2)
        k += 1
        cat.inputs += 1
        cat.detected += int(hit)
        cat.frames_lost += int(lost)
        bar.update(1)
    cat.note = (f"every good object answered bit-identically to the defect-free twin ({cat.compared} model "
                "answers compared)" if not cat.changed else
                f"good objects' answers differed from the twin after {cat.changed} of {cat.inputs} injections "
                f"(largest point difference {cat.max_point_diff_m:.3g} m over {cat.compared} model answers compared)"
                + (f" (featurizer restarted {a.stats['featurizer reset: capacity']} times: more track "
                   "instances within T ticks than max_objects)" if a.stats["featurizer reset: capacity"] else ""))
    return cat


def _restart_category(name: str, kind: str, scene: Scene, r: random.Random, n_inject: int, every: int,
                      predictor_factory, bar) -> Category:
    """One ``RESTART_KINDS`` category (``jump``: one object 400 m off for a frame; ``reuse``: its id
    gone 0.8 s, then carried by another object 150 m on): detected = the track restarted; lost =
    the object unanswered or another object not answered by the model."""
    n_objects = scene.n
    cat = Category(name)
    a = _runtime(predictor_factory)
    k = 0
    for _ in range(40):
        a.process(scene.frame(k))
        k += 1
    for _ in range(n_inject):
        for _ in range(every - 2):
            a.process(scene.frame(k))
            k += 1
        i = r.randrange(n_objects)
        tid = 100 + i
        before = Counter(a.buffers.restarts)
        if kind == "jump":
            c = scene.cols(k)
            c["x"][i] += 400.0                        # 400 m in 0.1 s, for one frame
            pa, _ = a.process(scene.frame(k, c))
            hit = a.buffers.restarts["jump"] > before["jump"]
        else:
            for _ in range(8):                        # id gone 0.8 s (> max_gap_s) ...
                a.process(scene.frame(k, _without(scene.cols(k), [i])))
                k += 1
            c = scene.cols(k)                         # ... then another object, 150 m on, has it
            c["y"][i] += 150.0
            pa, _ = a.process(scene.frame(k, c))
            hit = bool(pa.cv_fallback[pa.track_id.tolist().index(tid)])   # started fresh
        others = [j for j, t in enumerate(pa.track_id.tolist()) if t != tid]
        lost = tid not in pa.track_id.tolist() or bool(pa.cv_fallback[others].any())
        k += 1
        if kind == "reuse":                           # that object leaves; the lane's own one returns later
            for _ in range(8):
                a.process(scene.frame(k, _without(scene.cols(k), [i])))
                k += 1
        for _ in range(40):                           # history rebuilt before the next injection
            a.process(scene.frame(k))
            k += 1
        cat.inputs += 1
        cat.detected += int(hit)
        cat.frames_lost += int(lost)
        bar.update(1)
    cat.reasons.update({f"restarts: {k_}": v for k_, v in a.buffers.restarts.items()})
    cat.note = ("the object restarts as a new track (constant velocity until its history is rebuilt); "
                "every other object keeps its model answer")
    return cat


def _inject(kind: str, scene: Scene, k: int, r: random.Random, a):
    """(detected(counter, runtime) -> bool, bad ids, frame for A, frame for B or None)."""
    c = scene.cols(k)
    n = len(c["track_id"])
    i = r.randrange(n)
    t = scene.t0 + 0.1 * k
    clean = scene.frame(k)
    if kind == "nonfinite":
        col = r.choice(("x", "y", "vx", "vy"))
        c[col][i] = r.choice((np.nan, np.inf, -np.inf))
        return (lambda g, rt: g["non-finite state"] == 1), {int(c["track_id"][i])}, scene.frame(k, c), \
            scene.frame(k, _without(scene.cols(k), [i]))
    if kind == "extreme":
        col, val, reason = r.choice((("x", 5e5, "extreme position"), ("y", -1e8, "extreme position"),
                                     ("vy", 400.0, "extreme speed"), ("vx", -150.0, "extreme speed"),
                                     ("ax", 1e3, "extreme acceleration"), ("ay", -80.0, "extreme acceleration")))
        c[col][i] = val
        return (lambda g, rt: g[reason] == 1), {int(c["track_id"][i])}, scene.frame(k, c), \
            scene.frame(k, _without(scene.cols(k), [i]))
    if kind == "dup":
        j = (i + 1 + r.randrange(n - 1)) % n                 # row j repeats row i's id
        first, later = min(i, j), max(i, j)
        c["track_id"][later] = c["track_id"][first]
        cols = {**c, "t": np.full(n, t)}
        cols.update(heading=np.zeros(n), length=np.full(n, np.nan), width=np.full(n, np.nan),
                    cls=np.zeros(n, np.int16), lane=np.full(n, -1, np.int16), source=np.zeros(n, np.int16))
        body = _raw_track_bytes("scene", t, k, cols, fmt=r.choice(("binary", "json")))
        repairs: Counter = Counter()
        fa = wire.decode(body, repairs=repairs)
        ok = repairs[wire.DUPLICATE_ROWS] == 1
        gone = {int(scene.cols(k)["track_id"][later])}
        return (lambda g, rt: ok), gone, fa, \
            scene.frame(k, _without(scene.cols(k), [later]))
    if kind == "t_dup":                                       # exactly the previous frame's time
        return (lambda g, rt: g["time duplicated"] == n), set(), scene.frame(k, t=scene.t0 + 0.1 * (k - 1)), None
    if kind == "t_late":
        late = scene.frame(k, t=t - 0.1 - r.uniform(0.01, 3.0))
        return (lambda g, rt: g["time not increasing"] == n), set(), late, None
    if kind in ("t_fwd", "t_back"):                          # answered by CV, not ingested
        key = f"time jump {'forward' if kind == 't_fwd' else 'backward'} (answered by CV, not ingested)"
        before = a.stats[key]
        shift = r.uniform(61, 3600) if kind == "t_fwd" else -r.uniform(6, 3600)
        return (lambda g, rt: rt.stats[key] == before + 1 and not g), set(), scene.frame(k, t=t + shift), None
    if kind == "t_extreme":
        return (lambda g, rt: g["time extreme"] == n), set(), scene.frame(k, t=r.choice((1e20, -1e20, 3e12))), None
    if kind == "empty":
        before = a.stats["empty frames (not ingested)"]
        e = _frame_from("scene", t - 0.05, k, _without(c, list(range(n))))
        return (lambda g, rt: rt.stats["empty frames (not ingested)"] == before + 1), set(), e, None
    if kind == "all_bad":
        c["vy"][:] = np.nan
        return (lambda g, rt: g["non-finite state"] == n), set(), scene.frame(k, c), None
    if kind == "crowd":
        m = 200
        far = {"track_id": np.arange(m) + 10_000, "x": np.linspace(-500, 500, m), "y": np.full(m, 3000.0),
               "vx": np.zeros(m), "vy": np.full(m, 20.0), "ax": np.zeros(m), "ay": np.zeros(m)}
        big = {key: np.concatenate([c[key], far[key]]) for key in c}
        expect = n + m - 160
        return (lambda g, rt: g["shed: object capacity"] == expect), set(far["track_id"].tolist()), \
            scene.frame(k, big), clean
    raise ValueError(kind)


def _raw_track_bytes(source: str, t: float, seq: int, cols: dict, fmt: str) -> bytes:
    """Wire bytes of a track frame that may repeat an id (``TrackFrame`` would refuse it):
    a valid frame's bytes with the id column / objects rewritten."""
    import json
    import struct
    import zlib

    ids = cols["track_id"]
    tmp = {k: v for k, v in cols.items() if k not in ("t", "source")}
    tmp["track_id"] = np.arange(len(ids))
    f = _frame_from(source, t, seq, tmp)
    if fmt == "json":
        doc = json.loads(wire.encode_json(f))
        for o, tid in zip(doc["objects"], ids.tolist()):
            o["track_id"] = tid
        return json.dumps(doc).encode()
    data = bytearray(wire.encode_binary(f))
    off = 16 + 1 + len(source.encode()) + 16 + 4
    data[off:off + 8 * len(ids)] = np.asarray(ids, "<i8").tobytes()
    data[12:16] = struct.pack("<I", zlib.crc32(bytes(data[16:])))
    return bytes(data)


def shipped_onnx_predictor():
    """The runtime's default model (``hit.paths.RUNTIME_ONNX``: the scene-level static int8
    HiT (S)), 1 thread."""
    from edge.predictor import OnnxPredictor
    from hit.paths import RUNTIME_ONNX

    return OnnxPredictor(RUNTIME_ONNX, 1, 1)


def model_identity(path) -> dict:
    """``{"model_file": file name, "model_sha256": hex sha256}`` of the ONNX model at ``path``."""
    from pathlib import Path

    from hit.paths import file_sha256

    return {"model_file": Path(path).name, "model_sha256": file_sha256(path)}


def report(cats: list[Category], seed: int, predictor: str, model_path=None) -> dict:
    """The ``{"kind": "inputs", ...}`` document ``reliability.table`` reads; ``model_path``: the
    ONNX file the categories ran with (its name and sha256 go into the document)."""
    doc = {"kind": "inputs", "title": TITLE, "seed": seed, "predictor": predictor}
    if model_path is not None:
        doc.update(model_identity(model_path))
    doc["note"] = (
        "Twin-runtime differential test (`hit-edge fuzz --decoder runtime`, `reliability.bad_objects`): "
        "one runtime sees the defect, its twin the same stream without it; *frames lost* counts injections "
        "after which a good object was not answered, or answered by constant velocity where the twin used "
        "the model; the note says whether every answer was bit-identical to the twin's (and over how many "
        "model answers). The model is scene-level (every target's answer sees its neighbours): a defect "
        "object is rejected before the track buffers, so both runtimes' scenes are the same at every frame "
        "and bit-identical is still the claim, with no tolerance; only in the crowd category do the "
        "runtimes' inputs differ (the far objects kept up to the object capacity enter one runtime's "
        "buffers and featurizer).")
    if model_path is not None:
        doc["note"] += f" Model: `{doc['model_file']}` (sha256 {doc['model_sha256']})."
    doc["categories"] = [c.to_dict() for c in cats]
    return doc
