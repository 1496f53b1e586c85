"""Paper-protocol windows (HiT paper §5.1.2, the CS-LSTM protocol): 3 s history, 5 s horizon.

``make_windows(tracks, cfg) -> Windows`` cuts ``hit.schema.Tracks`` into training
samples on a model grid of step ``cfg.dt`` (0.2 s): 16 history steps including the
current one (``t0 - 3.0 ... t0``) and 25 future steps (``t0 + 0.2 ... t0 + 5.0``).

Time grid
    Sources differ in rate (NGSIM and our SUMO 10 Hz, highD 25 Hz), so nothing assumes
    10 Hz: each recording gets its own grid ``origin + k * dt`` (origin = its earliest
    timestamp) and a row is *on the grid* at slot ``k`` when ``|t - origin - k dt| <=
    cfg.time_tol`` (0.01 s, below half a 25 Hz step so one row per slot; the closest
    wins, the earlier on a tie). At 10 Hz that is every 2nd row, at 25 Hz every 5th. Tracks
    whose clock phase never meets the grid are counted (``"tracks with no row on the dt grid"``).
    A source whose step does not divide ``dt`` (e.g. 13 Hz radar) mostly misses the
    grid; ``source_steps`` reports the per-track step and such tracks
    (``counts["tracks whose step does not divide dt"]``) so it is not silent.
    Pieces of one track id more than a window span (8 s) apart are treated as separate
    appearances (*segments*; NGSIM Peachtree reuses ids).

Candidates and drops
    Window start times (``t0``) are grid slots that are multiples of ``cfg.stride``
    (default 1 = every 0.2 s; raise it for SUMO-scale data, e.g. 5 = one window per
    vehicle-second) at which the target segment's extent covers the whole 8 s span.
    A candidate with a missing grid sample in the target's history is dropped as
    ``"gap in target history"``, else one with a missing future sample as
    ``"gap in target future"``; both are counted in ``Windows.drops``.
    Segments too short for any window (at the stride) are counted in ``counts``. Rows with a non-finite
    x, y, vx, vy, ax or ay (loaders should not produce them) are treated as absent and
    counted, so they turn into gaps rather than NaNs in ``hist``.

Neighbours
    Other tracks on the grid at ``t0`` inside the region around the target (default
    the CS-LSTM grid: ``|dy| <= 27.432 m`` (90 ft) along the road and, when both lanes
    are known, the target's lane and one either side; when either lane is unknown,
    ``|dx| <= 6 m``), nearest first by Euclidean distance at ``t0`` (ties by track id),
    at most ``max_neighbors`` (K = 24); the rest are counted in ``n_shed``. Their
    histories are taken on the same 16 slots and masked where absent.

Splits
    ``cfg.split_by`` (``hit.data.split``): ``time`` by default (each recording's first 60 %
    trains, the next 15 % validates, the last 25 % tests, with a guard gap of ``guard_s``
    = 8 s around each cut; windows reaching into a guard are dropped as ``DROP_GUARD``),
    ``vehicle`` (the older split by vehicle id) or a whole file to ``train``/``val``/``test``.

Maneuvers: ``hit.data.maneuvers``.

Everything is vectorised per recording (one Python loop over grid times for the
neighbour search, none over windows). Size: ``hist`` is 9.6 kB per window (float32,
16 x 25 x 6), so 10 simulated SUMO minutes of the us101 scene at stride 1 (~150k
windows) take ~1.5 GB; measured ~5 s to build on this machine. Use ``stride`` to thin.
"""
from __future__ import annotations

import json
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from hit.protocol import PAPER
from hit.data.maneuvers import lateral_labels, longitudinal_labels
from hit.data.npz import read_npz, write_npz
from hit.data.split import (DROP_GUARD, NOT_SPLIT, SPLIT_MODES, SPLIT_NAMES, TIME_FRACTIONS, VEHICLE_FRACTIONS,
                            time_split, time_split_periods, vehicle_split)
from hit.config_checks import bad, check_fields, checked
from hit.errors import DataFormatError
from hit.schema import Tracks

FEATURES = ("x", "y", "vx", "vy", "ax", "ay")
DROP_GAP_HIST = "gap in target history"
DROP_GAP_FUT = "gap in target future"
WINDOWS_FORMAT_VERSION = 1


@dataclass(frozen=True)
class WindowConfig:
    """How tracks are cut into windows. Defaults = the paper / CS-LSTM protocol
    (``hit.protocol.PAPER`` for dt, T, F and K).

    ``downsample`` (the contract's name) is a read-only property: the row step at a
    10 Hz source, ``round(dt / 0.1)``. The grid itself follows ``dt`` for any source rate.
    """

    dt: float = checked(PAPER.dt_s, gt=0, unit="s")          # model grid step (10 Hz source downsampled by 2)
    hist_steps: int = checked(PAPER.history_steps, integer=True, ge=1)   # 3 s history, including the current step
    fut_steps: int = checked(PAPER.future_steps, integer=True, ge=1)     # 0.2 ... 5.0 s
    max_neighbors: int = checked(PAPER.max_neighbours, integer=True, ge=0)  # K; node set = target + K neighbours -> N = K + 1
    stride: int = checked(1, integer=True, ge=1)    # grid steps between window start times (1 = 0.2 s)
    time_tol: float = checked(0.01, ge=0, unit="s")  # timestamp matching tolerance to a grid slot (< half a 25 Hz step; < dt/2)
    region_along: float = checked(27.432, ge=0, unit="m")       # |dy| bound (90 ft, CS-LSTM grid)
    region_lanes: int = checked(1, integer=True, ge=0)          # lanes either side of the target's lane (lanes known)
    region_lateral: float = checked(6.0, ge=0, unit="m")        # |dx| bound where a lane is unknown
    lane_change_window: float = checked(4.0, ge=0, unit="s")    # lane change within +-4 s of t0
    lateral_threshold: float = checked(1.85, ge=0, unit="m")    # lateral displacement meaning a lane change (lanes unknown)
    min_lane_change_dx: float = checked(0.5, ge=0, unit="m")    # a lane-index change with less lateral movement is renumbering
    brake_ratio: float = checked(0.8, ge=0)   # v_fut / v_past below this: brake
    accel_ratio: float = 1.25                 # v_fut / v_past above this: accelerate (> brake_ratio)
    min_speed: float = checked(0.5, ge=0, unit="m/s")           # below this in past and future: keep
    split_by: str = checked("time", choices=SPLIT_MODES)  # hit.data.split: time | vehicle | train | val | test
    split_fractions: tuple[float, float, float] | None = None  # None: 0.6/0.15/0.25 by time, 0.7/0.1/0.2 by vehicle
    guard_s: float = checked(8.0, ge=0, unit="s")  # time split: gap around each cut, at least one window span
    seed: int = 0                    # vehicle split seed

    def __post_init__(self) -> None:
        check_fields(self)
        if not self.time_tol < self.dt / 2:
            bad(self, "time_tol", f"must be < dt/2 = {self.dt / 2} s")
        if not self.accel_ratio > self.brake_ratio:
            bad(self, "accel_ratio", f"must exceed brake_ratio={self.brake_ratio}")
        if self.split_fractions is None:
            object.__setattr__(self, "split_fractions", VEHICLE_FRACTIONS if self.split_by == "vehicle" else TIME_FRACTIONS)
        object.__setattr__(self, "split_fractions", tuple(float(f) for f in self.split_fractions))
        if self.split_by == "time" and self.guard_s < self.hist_seconds + self.fut_seconds - 1e-9:
            bad(self, "guard_s", f"must be at least one window span ({self.hist_seconds + self.fut_seconds:g} s) "
                                 "so that no window of one split overlaps a window of another")
        fr = self.split_fractions
        if len(fr) != 3 or min(fr) < 0 or abs(sum(fr) - 1.0) > 1e-9:
            bad(self, "split_fractions", "must be 3 non-negative numbers summing to 1")

    @property
    def downsample(self) -> int:
        """Rows per grid step at a 10 Hz source (informational)."""
        return int(round(self.dt / 0.1))

    @property
    def n_nodes(self) -> int:
        """N = K + 1 (target + neighbours)."""
        return self.max_neighbors + 1

    @property
    def span_steps(self) -> int:
        """Grid steps from the first history sample to the last future sample (40)."""
        return self.hist_steps - 1 + self.fut_steps

    @property
    def hist_seconds(self) -> float:
        return (self.hist_steps - 1) * self.dt

    @property
    def fut_seconds(self) -> float:
        return self.fut_steps * self.dt


# Array fields of Windows, the dtype each is stored in, and the axis-0 meaning (all W).
_ARRAYS: dict[str, np.dtype] = {
    "hist": np.dtype(np.float32),
    "hist_mask": np.dtype(np.bool_),
    "fut": np.dtype(np.float32),
    "lat": np.dtype(np.int8),
    "lon": np.dtype(np.int8),
    "node_ids": np.dtype(np.int64),
    "t0": np.dtype(np.float64),
    "source": np.dtype(np.int16),
    "split": np.dtype(np.int8),
    "n_shed": np.dtype(np.int16),
}


@dataclass
class Windows:
    """W training samples. Shapes with T = hist_steps (16), N = K + 1 (25), F = fut_steps (25).

    hist       (W, T, N, 6) float32  x, y, vx, vy, ax, ay; road frame of the source (x lateral,
                                     increasing to the driver's right; y along travel), translated
                                     so the target's position at t0 (index T-1) is the origin; no
                                     rotation. Node 0 = target, 1..K neighbours nearest first at t0;
                                     absent = 0. m, m/s, m/s^2.
    hist_mask  (W, T, N) bool        node present at that history step
    fut        (W, F, 2) float32     target's x, y at t0 + 0.2 ... t0 + 5.0 s, same frame, m
    lat        (W,) int8             0 keep, 1 left, 2 right
    lon        (W,) int8             0 keep, 1 brake, 2 accelerate; class = 3 * lat + lon
    node_ids   (W, N) int64          track ids, [:, 0] = target, -1 absent
    t0         (W,) float64          s, timestamp of the current step (source clock)
    source     (W,) int16            index into ``sources``
    split      (W,) int8             0 train, 1 val, 2 test (``WindowConfig.split_by``, ``hit.data.split``)
    n_shed     (W,) int16            neighbours inside the region but past the K budget
    sources    tuple[str, ...]
    drops      dict[str, int]        windows dropped by reason
    counts     dict[str, int]        (added) bookkeeping: tracks, segments, candidates, ...
    split_info dict[str, dict]       per source name: how it was split (``{"by": "time", "periods":
                                     [[start, end] x 3], "guard_s": g}``, ``{"by": "vehicle", ...}``
                                     or ``{"by": "test"}``), saved with the windows
    """

    hist: np.ndarray
    hist_mask: np.ndarray
    fut: np.ndarray
    lat: np.ndarray
    lon: np.ndarray
    node_ids: np.ndarray
    t0: np.ndarray
    source: np.ndarray
    split: np.ndarray
    n_shed: np.ndarray
    sources: tuple[str, ...] = ("unknown",)
    drops: dict[str, int] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)
    split_info: dict[str, dict] = field(default_factory=dict)

    def __post_init__(self) -> None:
        w = None
        for name, dtype in _ARRAYS.items():
            arr = np.ascontiguousarray(getattr(self, name), dtype=dtype)
            if w is None:
                w = arr.shape[0]
            elif arr.shape[0] != w:
                raise DataFormatError("<Windows>", f"{name} has {arr.shape[0]} windows, expected {w}")
            setattr(self, name, arr)
        if self.hist.ndim != 4 or self.hist.shape[-1] != len(FEATURES):
            raise DataFormatError("<Windows>", f"hist must be (W, T, N, 6), got {self.hist.shape}")
        if self.hist_mask.shape != self.hist.shape[:3]:
            raise DataFormatError("<Windows>", f"hist_mask {self.hist_mask.shape} != hist {self.hist.shape[:3]}")
        if self.fut.ndim != 3 or self.fut.shape[-1] != 2:
            raise DataFormatError("<Windows>", f"fut must be (W, F, 2), got {self.fut.shape}")
        if self.node_ids.shape != (w, self.hist.shape[2]):
            raise DataFormatError("<Windows>", f"node_ids {self.node_ids.shape} != (W, N) = {(w, self.hist.shape[2])}")
        self.sources = tuple(self.sources)
        self.drops = {str(k): int(v) for k, v in self.drops.items()}
        self.counts = {str(k): int(v) for k, v in self.counts.items()}

    def __len__(self) -> int:
        return int(self.t0.shape[0])

    @property
    def maneuver(self) -> np.ndarray:
        """(W,) int8 class index 3 * lat + lon (names: ``hit.data.maneuvers.CLASS_NAMES``)."""
        return (3 * self.lat.astype(np.int16) + self.lon).astype(np.int8)

    def arrays(self) -> dict[str, np.ndarray]:
        return {name: getattr(self, name) for name in _ARRAYS}

    def take(self, index) -> "Windows":
        """Windows selected by an index, index array or boolean mask (copies; drops/counts kept)."""
        if isinstance(index, (int, np.integer)):
            index = [int(index)]
        return Windows(**{k: v[index] for k, v in self.arrays().items()}, sources=self.sources,
                       drops=dict(self.drops), counts=dict(self.counts), split_info=dict(self.split_info))

    @classmethod
    def empty(cls, cfg: WindowConfig = WindowConfig(), sources: tuple[str, ...] = ("unknown",)) -> "Windows":
        t, n, f = cfg.hist_steps, cfg.n_nodes, cfg.fut_steps
        shapes = {"hist": (0, t, n, 6), "hist_mask": (0, t, n), "fut": (0, f, 2), "node_ids": (0, n)}
        return cls(**{k: np.zeros(shapes.get(k, (0,)), d) for k, d in _ARRAYS.items()}, sources=sources)

    @staticmethod
    def concat(parts: list["Windows"]) -> "Windows":
        """Concatenate (same T, N, F), re-indexing ``source`` so names stay distinct; drops and counts add up."""
        if not parts:
            return Windows.empty()
        shapes = {(p.hist.shape[1:], p.fut.shape[1:]) for p in parts}
        if len(shapes) != 1:
            raise DataFormatError("<Windows>", f"cannot concat windows of different shapes {sorted(shapes)}")
        names: list[str] = []
        cols: dict[str, list[np.ndarray]] = {k: [] for k in _ARRAYS}
        drops: Counter = Counter()
        counts: Counter = Counter()
        split_info: dict[str, dict] = {}
        for p in parts:
            split_info.update(p.split_info)
            for s in p.sources:
                if s not in names:
                    names.append(s)
            remap = np.array([names.index(s) for s in p.sources], dtype=np.int16)
            for k, v in p.arrays().items():
                cols[k].append(remap[v] if (k == "source" and len(v)) else v)
            drops.update(p.drops)
            counts.update(p.counts)
        return Windows(**{k: np.concatenate(v) for k, v in cols.items()}, sources=tuple(names),
                       drops=dict(drops), counts=dict(counts), split_info=split_info)


# ----------------------------------------------------------------------------------------
# save / load
def save_windows(path, w: Windows) -> Path:
    """Write ``w`` to ``path`` (.npz, deflated, fixed member order and dates: equal input -> equal bytes)."""
    members = dict(w.arrays())
    members["sources"] = np.array(w.sources, dtype=np.str_)
    members["meta"] = np.array(json.dumps({"drops": w.drops, "counts": w.counts, "split_info": w.split_info}, sort_keys=True), dtype=np.str_)
    # level 1: hist is mostly zeros, higher levels cost time for little
    return write_npz(path, members, kind="windows", version=WINDOWS_FORMAT_VERSION, compresslevel=1)


def load_windows(path) -> Windows:
    """Read a ``.npz`` written by ``save_windows``."""
    z = read_npz(path, kind="windows", version=WINDOWS_FORMAT_VERSION, required=list(_ARRAYS) + ["sources", "meta"])
    meta = json.loads(str(z["meta"]))
    return Windows(**{k: z[k] for k in _ARRAYS}, sources=tuple(str(s) for s in z["sources"]),
                   drops=meta.get("drops", {}), counts=meta.get("counts", {}), split_info=meta.get("split_info", {}))


# ----------------------------------------------------------------------------------------
# source steps
def source_steps(tracks: Tracks, dt: float = PAPER.dt_s, tol: float = 0.01) -> dict:
    """Inferred sampling step per source, from each track's median timestamp difference.

    Returns ``{"per_source": {name: median step s}, "irregular tracks": int,
    "tracks whose step does not divide dt": int, "tracks": int}``. A track is
    irregular when some timestamp difference is not an integer multiple (>= 1) of its
    median step within ``tol`` s (missing frames are multiples and do not count).
    """
    tr = tracks if _is_sorted(tracks) else tracks.sorted()
    per_source: dict[str, list[float]] = {}
    irregular = 0
    no_divide = 0
    slices = tr.track_slices()
    for src, _tid, sl in slices:
        t = tr.t[sl]
        if t.shape[0] < 2:
            continue
        d = np.diff(t)
        step = float(np.median(d))
        per_source.setdefault(tr.sources[src], []).append(step)
        if step <= 0:
            irregular += 1
            continue
        m = np.rint(d / step)
        if np.any(m < 1) or np.any(np.abs(d - m * step) > tol):
            irregular += 1
        ratio = dt / step
        if abs(ratio - round(ratio)) * step > tol or round(ratio) < 1:
            no_divide += 1
    return {
        "per_source": {k: float(np.median(v)) for k, v in per_source.items()},
        "irregular tracks": irregular,
        "tracks whose step does not divide dt": no_divide,
        "tracks": len(slices),
    }


def _is_sorted(tr: Tracks) -> bool:
    if len(tr) < 2:
        return True
    s, i, t = tr.source, tr.track_id, tr.t
    ds, di, dtt = np.diff(s), np.diff(i), np.diff(t)
    return bool(np.all((ds > 0) | ((ds == 0) & ((di > 0) | ((di == 0) & (dtt >= 0))))))


# ----------------------------------------------------------------------------------------
# the grid of one recording
@dataclass
class _Grid:
    """On-grid rows of one recording, indexed by segment and slot.

    ``lookup(seg, g)`` gives the row (index into the recording's arrays) of segment
    ``seg`` at slot ``g``, or -1.
    """

    seg_first: np.ndarray   # (S,) int64 first slot
    seg_last: np.ndarray    # (S,) int64 last slot
    seg_base: np.ndarray    # (S,) int64 offset into table
    seg_tid: np.ndarray     # (S,) int64 track id
    table: np.ndarray       # (sum extents,) int64 row or -1
    on_row: np.ndarray      # (M,) int64 on-grid rows (one per (segment, slot)), sorted by (slot, track id)
    on_slot: np.ndarray     # (M,) int64
    on_seg: np.ndarray      # (M,) int64
    duplicates: int         # rows that fell on an already taken (track, slot)

    def lookup(self, seg: np.ndarray, g: np.ndarray) -> np.ndarray:
        seg, g = np.broadcast_arrays(np.asarray(seg, np.int64), np.asarray(g, np.int64))
        if self.seg_first.shape[0] == 0:
            return np.full(seg.shape, -1, np.int64)
        s = np.where(seg >= 0, seg, 0)
        first = self.seg_first[s]
        ok = (seg >= 0) & (g >= first) & (g <= self.seg_last[s])
        idx = np.where(ok, self.seg_base[s] + g - first, 0)
        return np.where(ok, self.table[idx], -1)


def _build_grid(t: np.ndarray, tid: np.ndarray, usable: np.ndarray, cfg: WindowConfig) -> _Grid:
    """``t`` (R,) float64 s and ``tid`` (R,) int64 of one recording, sorted by (tid, t);
    ``usable`` (R,) bool rows that may be on the grid (finite state)."""
    origin = float(t.min()) if t.shape[0] else 0.0
    rel = t - origin
    slot = np.rint(rel / cfg.dt).astype(np.int64)
    resid = np.abs(rel - slot * cfg.dt)
    on = np.nonzero((resid <= cfg.time_tol + 1e-9) & usable)[0]
    if on.shape[0] == 0:
        z = np.zeros(0, np.int64)
        return _Grid(z, z, z, z, z, z, z, z, 0)
    # one row per (track, slot): the closest to the slot
    order = np.lexsort((resid[on], slot[on], tid[on]))
    on = on[order]
    keep = np.ones(on.shape[0], bool)
    keep[1:] = (tid[on][1:] != tid[on][:-1]) | (slot[on][1:] != slot[on][:-1])
    duplicates = int((~keep).sum())
    on = on[keep]
    o_slot, o_tid = slot[on], tid[on]
    # segments: a new one where the track changes or slots jump by more than a window span
    new = np.ones(on.shape[0], bool)
    new[1:] = (o_tid[1:] != o_tid[:-1]) | (np.diff(o_slot) > cfg.span_steps)
    seg = np.cumsum(new) - 1
    starts = np.nonzero(new)[0]
    ends = np.concatenate([starts[1:], [on.shape[0]]]) - 1
    seg_first, seg_last = o_slot[starts], o_slot[ends]
    extent = seg_last - seg_first + 1
    seg_base = np.concatenate([[0], np.cumsum(extent)[:-1]]).astype(np.int64)
    table = np.full(int(extent.sum()), -1, np.int64)
    table[seg_base[seg] + o_slot - seg_first[seg]] = on
    by_time = np.lexsort((o_tid, o_slot))
    return _Grid(seg_first=seg_first, seg_last=seg_last, seg_base=seg_base, seg_tid=o_tid[starts],
                 table=table, on_row=on[by_time], on_slot=o_slot[by_time], on_seg=seg[by_time],
                 duplicates=duplicates)


# ----------------------------------------------------------------------------------------
# windows of one recording
def _candidates(grid: _Grid, cfg: WindowConfig) -> tuple[np.ndarray, np.ndarray, int]:
    """(seg, slot) of every window start whose 8 s span lies inside its segment; and #short segments."""
    h, f, s = cfg.hist_steps, cfg.fut_steps, cfg.stride
    lo = grid.seg_first + (h - 1)
    lo = -(-lo // s) * s  # ceil to a multiple of the stride
    hi = grid.seg_last - f
    n = np.where(hi >= lo, (hi - lo) // s + 1, 0)
    seg = np.repeat(np.arange(n.shape[0], dtype=np.int64), n)
    first_of = np.repeat(np.cumsum(n) - n, n)
    slot = np.repeat(lo, n) + (np.arange(seg.shape[0], dtype=np.int64) - first_of) * s
    return seg, slot, int((n == 0).sum())


def _neighbours(grid: _Grid, seg: np.ndarray, slot: np.ndarray, x, y, lane, tid, cfg: WindowConfig,
                progress: bool) -> tuple[np.ndarray, np.ndarray]:
    """(W, K) int64 neighbour segments (-1 absent), nearest first; (W,) int64 shed counts.

    ``seg``, ``slot``: (W,) target segments and t0 slots, sorted by slot.
    """
    k = cfg.max_neighbors
    w = seg.shape[0]
    out = np.full((w, k), -1, np.int64)
    shed = np.zeros(w, np.int64)
    if w == 0:
        return out, shed
    t_row = grid.lookup(seg, slot)
    tx, ty, tlane, ttid = x[t_row], y[t_row], lane[t_row].astype(np.int64), tid[t_row]
    u_slot, w_start = np.unique(slot, return_index=True)
    w_end = np.concatenate([w_start[1:], [w]])
    p_start = np.searchsorted(grid.on_slot, u_slot, "left")
    p_end = np.searchsorted(grid.on_slot, u_slot, "right")
    it = range(u_slot.shape[0])
    if progress:
        it = tqdm(it, desc="neighbours", unit="t0", leave=False, disable=None)
    for i in it:
        ws, we, ps, pe = w_start[i], w_end[i], p_start[i], p_end[i]
        p_row = grid.on_row[ps:pe]
        dx = x[p_row][None, :] - tx[ws:we, None]
        dy = y[p_row][None, :] - ty[ws:we, None]
        pl = lane[p_row].astype(np.int64)[None, :]
        tl = tlane[ws:we, None]
        lanes_known = (pl >= 0) & (tl >= 0)
        lat_ok = np.where(lanes_known, np.abs(pl - tl) <= cfg.region_lanes, np.abs(dx) <= cfg.region_lateral)
        inside = (np.abs(dy) <= cfg.region_along) & lat_ok & (tid[p_row][None, :] != ttid[ws:we, None])
        n_in = inside.sum(axis=1)
        shed[ws:we] = np.maximum(n_in - k, 0)
        m = min(k, pe - ps)
        if m == 0:
            continue
        dist = np.where(inside, np.hypot(dx, dy), np.inf)
        order = np.argsort(dist, axis=1, kind="stable")[:, :m]  # rows are by track id: ties -> id
        ok = np.isfinite(np.take_along_axis(dist, order, axis=1))
        out[ws:we, :m] = np.where(ok, grid.on_seg[ps:pe][order], -1)
    return out, shed


def _recording_windows(tr: Tracks, src: int, cfg: WindowConfig, progress: bool) -> tuple[dict, Counter, Counter]:
    """Windows of source ``src`` of sorted ``tr`` (rows of that source only)."""
    drops: Counter = Counter()
    counts: Counter = Counter()
    t, tid, x, y, lane = tr.t, tr.track_id, tr.x, tr.y, tr.lane
    feats = np.stack([getattr(tr, c) for c in FEATURES], axis=-1)          # (R, 6) float64
    finite = np.isfinite(feats).all(axis=1) & np.isfinite(t)
    counts["rows with non-finite state (treated as absent)"] += int((~finite).sum())
    grid = _build_grid(t, tid, finite, cfg)
    counts["tracks"] += int(np.unique(tid).shape[0])
    counts["segments"] += int(grid.seg_first.shape[0])
    counts["tracks with no row on the dt grid"] += int(np.unique(tid).shape[0] - np.unique(grid.seg_tid).shape[0])
    counts["rows on the dt grid"] += int(grid.on_row.shape[0])
    counts["rows sharing a grid slot"] += grid.duplicates
    seg, slot, n_short = _candidates(grid, cfg)
    counts["segments without a window start"] += n_short
    counts["candidate windows"] += int(seg.shape[0])

    h, f = cfg.hist_steps, cfg.fut_steps
    hist_off = np.arange(-(h - 1), 1, dtype=np.int64)
    fut_off = np.arange(1, f + 1, dtype=np.int64)
    t_hist = grid.lookup(seg[:, None], slot[:, None] + hist_off[None, :])   # (C, T)
    t_fut = grid.lookup(seg[:, None], slot[:, None] + fut_off[None, :])     # (C, F)
    gap_h = np.any(t_hist < 0, axis=1)
    gap_f = np.any(t_fut < 0, axis=1) & ~gap_h
    drops[DROP_GAP_HIST] += int(gap_h.sum())
    drops[DROP_GAP_FUT] += int(gap_f.sum())
    keep = ~(gap_h | gap_f)
    seg, slot, t_hist, t_fut = seg[keep], slot[keep], t_hist[keep], t_fut[keep]
    split, info = _split_labels(tr, src, grid, seg, t[t_hist[:, 0]], t[t_fut[:, -1]], cfg)
    in_split = split != NOT_SPLIT
    if cfg.split_by == "time":
        drops[DROP_GUARD] += int((~in_split).sum())
    seg, slot, t_hist, t_fut, split = seg[in_split], slot[in_split], t_hist[in_split], t_fut[in_split], split[in_split]
    order = np.argsort(slot, kind="stable")
    seg, slot, t_hist, t_fut, split = seg[order], slot[order], t_hist[order], t_fut[order], split[order]
    w = seg.shape[0]

    # maneuver labels
    r0 = t_hist[:, -1]
    lc = int(round(cfg.lane_change_window / cfg.dt))
    r_fut = t_fut[:, min(lc, f) - 1] if lc >= 1 else r0
    past_slot = np.maximum(slot - lc, grid.seg_first[seg]) if w else slot
    r_past = grid.lookup(seg, past_slot)
    r_past = np.where(r_past >= 0, r_past, t_hist[:, 0])  # a gap before the history: its first sample
    lat = lateral_labels(x[r_past], x[r0], x[r_fut], lane[r_past], lane[r0], lane[r_fut],
                         cfg.lateral_threshold, cfg.min_lane_change_dx)
    p0 = np.stack([x[r0], y[r0]], axis=-1)
    v_past = np.hypot(*(p0 - np.stack([x[t_hist[:, 0]], y[t_hist[:, 0]]], -1)).T) / max(cfg.hist_seconds, 1e-9)
    v_fut = np.hypot(*(np.stack([x[t_fut[:, -1]], y[t_fut[:, -1]]], -1) - p0).T) / cfg.fut_seconds
    lon = longitudinal_labels(v_past, v_fut, cfg.brake_ratio, cfg.accel_ratio, cfg.min_speed)

    # neighbours and node histories
    nb, shed = _neighbours(grid, seg, slot, x, y, lane, tid, cfg, progress)
    nodes = np.concatenate([seg[:, None], nb], axis=1)                     # (W, N)
    n = cfg.n_nodes
    hist = np.zeros((w, h, n, 6), np.float32)
    mask = np.zeros((w, h, n), bool)
    chunk = 4096
    for a in range(0, w, chunk):  # only present nodes are looked up and gathered
        b = min(a + chunk, w)
        wi, ni = np.nonzero(nodes[a:b] >= 0)                                  # (P,) node slots in use
        rows = grid.lookup(nodes[a:b][wi, ni][:, None], slot[a:b][wi][:, None] + hist_off[None, :])  # (P, T)
        pi, ti = np.nonzero(rows >= 0)
        v = feats[rows[pi, ti]]                                               # (Q, 6) float64
        wq = wi[pi]
        v[:, 0] -= p0[a:b][wq, 0]
        v[:, 1] -= p0[a:b][wq, 1]
        hist[a + wq, ti, ni[pi]] = v
        mask[a + wq, ti, ni[pi]] = True
    fut = np.stack([x[t_fut], y[t_fut]], axis=-1) - p0[:, None, :]
    node_ids = np.where(nodes >= 0, grid.seg_tid[np.where(nodes >= 0, nodes, 0)], -1)

    arrays = dict(hist=hist, hist_mask=mask, fut=fut.astype(np.float32), lat=lat, lon=lon,
                  node_ids=node_ids, t0=t[r0], source=np.full(w, src, np.int16), split=split,
                  n_shed=np.minimum(shed, np.iinfo(np.int16).max))
    return arrays, drops, counts, info


def _split_labels(tr: Tracks, src: int, grid: "_Grid", seg: np.ndarray, span_start: np.ndarray,
                  span_end: np.ndarray, cfg: WindowConfig) -> tuple[np.ndarray, dict]:
    """(C,) int8 split of each candidate (``NOT_SPLIT`` = in a time guard) and how the source was split."""
    if cfg.split_by in SPLIT_NAMES:
        return np.full(seg.shape, SPLIT_NAMES.index(cfg.split_by), np.int8), {"by": cfg.split_by}
    if cfg.split_by == "vehicle":
        splits = vehicle_split(tr.track_id, tr.sources[src], cfg.split_fractions, cfg.seed)
        labels = np.array([splits[i] for i in grid.seg_tid.tolist()], np.int8)[seg] if seg.size else np.zeros(0, np.int8)
        return labels, {"by": "vehicle", "fractions": list(cfg.split_fractions), "seed": cfg.seed}
    t = tr.t[np.isfinite(tr.t)]
    periods = time_split_periods(float(t.min()), float(t.max()), cfg.split_fractions, cfg.guard_s) if t.size else ()
    return (time_split(span_start, span_end, periods),
            {"by": "time", "fractions": list(cfg.split_fractions), "guard_s": cfg.guard_s,
             "periods": [list(p) for p in periods]})


def make_windows(tracks: Tracks, cfg: WindowConfig = WindowConfig(), progress: bool = True) -> Windows:
    """Cut ``tracks`` into paper-protocol windows (see the module docstring).

    ``tracks``: any ``Tracks`` (sorted here if needed). Returns ``Windows`` with W
    windows ordered by source, then t0, then target track id. ``progress`` shows a tqdm
    bar (on a terminal only) over the neighbour search.
    """
    tr = tracks if _is_sorted(tracks) else tracks.sorted()
    parts: list[Windows] = []
    steps = source_steps(tr, cfg.dt, cfg.time_tol)
    for src in np.unique(tr.source).tolist():
        lo, hi = np.searchsorted(tr.source, [src, src + 1])
        arrays, drops, counts, info = _recording_windows(tr.take(slice(int(lo), int(hi))), int(src), cfg, progress)
        parts.append(Windows(**arrays, sources=tr.sources, drops=dict(drops), counts=dict(counts),
                             split_info={tr.sources[int(src)]: info}))
    if not parts:
        return Windows.empty(cfg, tr.sources)
    out = Windows.concat(parts) if len(parts) > 1 else parts[0]  # all parts share tr.sources
    out.drops.setdefault(DROP_GAP_HIST, 0)
    out.drops.setdefault(DROP_GAP_FUT, 0)
    if cfg.split_by == "time":
        out.drops.setdefault(DROP_GUARD, 0)
    out.counts["irregular-step tracks"] = steps["irregular tracks"]
    out.counts["tracks whose step does not divide dt"] = steps["tracks whose step does not divide dt"]
    return out


__all__ = ["WindowConfig", "Windows", "make_windows", "save_windows", "load_windows", "source_steps",
           "FEATURES", "DROP_GAP_HIST", "DROP_GAP_FUT"]
