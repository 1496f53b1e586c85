"""Per-track ring buffers resampled onto the model's 5 Hz grid, from any input rate.

The grid: instants ``k * dt / P`` on the source clock (tick k, an integer; dt = 0.2 s; P =
``GridConfig.phases``), so every track of a source shares the same instants. The P *phases*
are P interleaved 5 Hz grids offset by dt/P: tick k belongs to phase ``k mod P``, and a
model window ending at tick k takes the T ticks ``k - (T-1)·P, ..., k - P, k`` of its own
phase (spacing dt, what the model was trained on). P = 1 is the plain 5 Hz grid. Why phases:
the runtime predicts each target on the ticks of one phase (``edge.runtime``), so with P = 2
and 10 Hz input every frame predicts about half the targets instead of every other frame
all of them -- the same 5 Hz refresh per target and the same age of its newest sample, half
the peak work per frame.

Method (linear interpolation between consecutive samples of one track, causal):

- A frame at time ``t`` *finalises* every tick k with ``last_t_frame < k*dt/P <= t`` (at most
  ``P·(hist_steps + 1)`` of them after a long silence; older ones are skipped and counted --
  nothing could continue across them anyway). A tick, once finalised, never changes.
- A track seen at ``t`` whose previous sample was at ``t_prev`` (a *continuation*: ``0 <
  t - t_prev <= max_gap_s`` and the jump ``|p - p_prev| / (t - t_prev) <= max_speed``) gets,
  at every finalised tick in ``(t_prev, t]``, the linear interpolation of all six state
  columns ``x, y, vx, vy, ax, ay`` between the two samples: ``s = s_prev + w (s - s_prev)``,
  ``w = (τ_k - t_prev) / (t - t_prev)``, τ_k = k·dt/P. This equals ``np.interp`` of each column over the
  track's samples (tested at 10 Hz and 13 Hz input). Positions and velocities are
  interpolated independently (no kinematic smoothing).
- Ticks in ``(t_prev, t]`` that were already finalised by earlier frames in which the track
  was missing stay *absent* for it (a dropout shows as absent steps; no extrapolation, no
  back-filling).
- Gaps: samples further apart than ``max_gap_s`` are not interpolated across: the track
  *restarts* -- a new instance with an empty history, counted in ``restarts["gap"]``.
- Id reuse: a source may give a freed id to a new object. A jump faster than ``max_speed``
  is taken as that: a restart counted in ``restarts["jump"]``. A track unseen for more than
  ``max_gap_s`` is forgotten (its slot freed), so a later object with the same id is new.
  When every slot is taken (heavy id churn) the least recently seen track not in the frame
  is evicted, counted in ``restarts["evicted: buffer full"]``.
- A new instance's first sample lands on the grid only if it is within ``time_eps_s`` of a
  tick; otherwise its history starts at the first tick after it.

Each track *instance* gets a ``key`` (int64, increasing, never reused within one
``TrackBuffers``): the featurizer and the loop use keys, not source ids, so a restarted
or reused id never inherits an old history.

Storage: fixed pools of ``capacity`` slots: ``ring (C, P·T, 6) float64`` indexed by
``tick % (P·T)`` with ``ring_tick (C, P·T) int64`` saying which tick a cell holds (a cell is present at tick k
iff ``ring_tick == k``), and each slot's last raw sample (``last_t``, ``last_state``).
"""
from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

import numpy as np
from numba import njit

from hit.errors import BudgetExceeded, DataFormatError

from .config import GridConfig

_NO_TICK = np.iinfo(np.int64).min


@njit(cache=True)
def write_ticks(ring, ring_tick, last_t, last_state, slots, cont, states, ticks, t, step_s, eps):  # pragma: no cover
    """The interpolation step of ``TrackBuffers.ingest`` in one pass (numba; one call instead of
    ~20 numpy calls per frame). For object i in slot ``slots[i]`` with sample ``states[i]``
    ``(M, 6) float64`` at ``t`` s and each finalised tick ``ticks (K,) int64`` (τ = tick·step_s):
    a continuation (``cont[i]``) writes ``s_prev + w (s - s_prev)``, ``w = clip((τ - t_prev) /
    (t - t_prev), 0, 1)``, at every tick with ``t_prev + eps < τ <= t + eps``; a new instance
    writes ``s_prev + 1·(s - s_prev)`` at a tick within ``eps`` of ``t``. Cells are ``tick %
    cells``; a later tick of the same cell overwrites an earlier one. Then ``last_t`` and
    ``last_state`` of the slots take ``t`` and ``states``. The same arithmetic, in the same
    order, as the numpy form this replaced (kept in tests/test_edge_buffers.py as the reference)."""
    n_cells = ring.shape[1]
    for i in range(slots.shape[0]):
        s = slots[i]
        t_prev = last_t[s]
        for j in range(ticks.shape[0]):
            tau = np.float64(ticks[j]) * step_s
            if cont[i]:
                if not (tau > t_prev + eps and tau <= t + eps):
                    continue
                w = min(max((tau - t_prev) / (t - t_prev), 0.0), 1.0)
            else:
                if not abs(tau - t) <= eps:
                    continue
                w = 1.0
            c = ticks[j] % n_cells
            for f in range(6):
                ring[s, c, f] = last_state[s, f] + w * (states[i, f] - last_state[s, f])
            ring_tick[s, c] = ticks[j]
    for i in range(slots.shape[0]):
        s = slots[i]
        last_t[s] = t
        for f in range(6):
            last_state[s, f] = states[i, f]


@dataclass
class IngestResult:
    """What one frame did to the buffers.

    ticks: (K,) int64 ticks finalised by this frame, ascending (may be empty);
    slots: (M,) int64 slot of each input object (-1 where rejected); keys: (M,) int64 track
    instance key (-1 where rejected); skipped_ticks: ticks of a long silence not stepped.
    """

    ticks: np.ndarray
    slots: np.ndarray
    keys: np.ndarray
    skipped_ticks: int = 0


@njit(cache=True)
def gather_agents(ring, ring_tick, slots, ticks, ox, oy):  # pragma: no cover
    """Histories of agents ``slots (A,) int64`` at ``ticks (T,) int64`` in one numba pass:
    ``(A, T, 6) float32`` (x - ox, y - oy in float64, then rounded to float32; 0 where absent)
    and ``(A, T) bool`` present (``TrackBuffers.agent_history``)."""
    n_cells = ring.shape[1]
    hist = np.zeros((slots.shape[0], ticks.shape[0], 6), np.float32)
    mask = np.zeros((slots.shape[0], ticks.shape[0]), np.bool_)
    for a in range(slots.shape[0]):
        s = slots[a]
        if s < 0:
            continue
        for j in range(ticks.shape[0]):
            c = ticks[j] % n_cells
            if ring_tick[s, c] != ticks[j]:
                continue
            mask[a, j] = True
            hist[a, j, 0] = ring[s, c, 0] - ox
            hist[a, j, 1] = ring[s, c, 1] - oy
            for f in range(2, 6):
                hist[a, j, f] = ring[s, c, f]
    return hist, mask


class TrackBuffers:
    """Ring buffers of ``capacity`` track instances on the grid of ``cfg.phases`` interleaved
    ``cfg.dt`` grids (see module doc)."""

    def __init__(self, cfg: GridConfig | None = None, capacity: int = 320):
        self.cfg = cfg or GridConfig()
        self.phases = int(self.cfg.phases)
        self.step_s = self.cfg.dt / self.phases              # tick spacing, s
        self.cells = self.cfg.hist_steps * self.phases       # ring cells per slot
        c = int(capacity)
        self.capacity = c
        self.ring = np.zeros((c, self.cells, 6), np.float64)
        self.ring_tick = np.full((c, self.cells), _NO_TICK, np.int64)
        self.last_t = np.full(c, -np.inf, np.float64)
        self.last_state = np.zeros((c, 6), np.float64)
        self.key = np.full(c, -1, np.int64)
        self.track_id = np.full(c, -1, np.int64)
        self._in_frame = np.zeros(c, bool)   # slots of the frame being ingested: never evicted for it
        self._slot_of_id: dict[int, int] = {}
        self._slot_of_key: dict[int, int] = {}
        self._free = list(range(c - 1, -1, -1))
        self._next_key = 0
        self.last_frame_t: float | None = None
        self.last_tick: int | None = None
        self.restarts: Counter = Counter()

    # ---- grid -------------------------------------------------------------------------------
    def tick_of(self, t: float) -> int:
        """The last tick at or before ``t`` seconds (within ``time_eps_s``)."""
        return int(np.floor((t + self.cfg.time_eps_s) / self.step_s))

    def tick_time(self, k) -> np.ndarray | float:
        """Time of tick(s) ``k``, seconds."""
        return np.asarray(k, np.float64) * self.step_s

    def phase_of(self, k: int) -> int:
        """The phase (0 .. P-1) of tick ``k``."""
        return int(k) % self.phases

    def window_ticks(self, k: int) -> np.ndarray:
        """(T,) int64: the ticks of the window ending at tick ``k``, oldest first (spacing P)."""
        T, P = self.cfg.hist_steps, self.phases
        return np.arange(k - (T - 1) * P, k + 1, P, dtype=np.int64)

    # ---- slots ------------------------------------------------------------------------------
    def _forget_stale(self, t: float, keep: set) -> None:
        old = np.nonzero((self.key >= 0) & (t - self.last_t > self.cfg.max_gap_s))[0]   # live, unseen too long
        for s in old.tolist():
            tid = int(self.track_id[s])
            if tid not in keep:
                self._release(self._slot_of_id.pop(tid))

    def _release(self, s: int) -> None:
        self._slot_of_key.pop(int(self.key[s]), None)
        self.key[s] = -1
        self.track_id[s] = -1
        self.ring_tick[s] = _NO_TICK
        self.last_t[s] = -np.inf
        self._free.append(s)

    def _new_instance(self, tid: int, t: float) -> int:
        if not self._free:
            # evict the least recently seen instance not in this frame (counted)
            cand = np.nonzero((self.key >= 0) & ~self._in_frame)[0]
            if cand.size == 0:
                raise BudgetExceeded(f"track buffers: more than {self.capacity} objects in one frame; "
                                     "raise the buffer capacity")
            old = int(cand[np.argmin(self.last_t[cand])])
            self._slot_of_id.pop(int(self.track_id[old]), None)
            self._release(old)
            self.restarts["evicted: buffer full"] += 1
        s = self._free.pop()
        self._in_frame[s] = True
        self._slot_of_id[tid] = s
        self.key[s] = self._next_key
        self._slot_of_key[self._next_key] = s
        self._next_key += 1
        self.track_id[s] = tid
        self.ring_tick[s] = _NO_TICK
        return s

    def slot_of_key(self, key: int) -> int:
        """Slot of a live track instance key (-1 if it is gone)."""
        return self._slot_of_key.get(int(key), -1)

    def slots_of_keys(self, keys) -> np.ndarray:
        """``slot_of_key`` of each of ``keys`` (iterable of int; -1, an absent node, gives -1): (len,) int64."""
        get = self._slot_of_key.get
        return np.array([get(k, -1) for k in keys], np.int64)

    # ---- ingest -----------------------------------------------------------------------------
    def ingest(self, t: float, ids: np.ndarray, states: np.ndarray) -> IngestResult:
        """Add one frame: ``t`` seconds, ``ids (M,) int64`` distinct source track ids,
        ``states (M, 6) float64`` finite x, y [m], vx, vy [m/s], ax, ay [m/s²].

        Raises ``DataFormatError`` if ``t`` is not after the previous frame's time (the
        caller counts that frame as invalid)."""
        t = float(t)
        ids = np.asarray(ids, np.int64)
        states = np.asarray(states, np.float64)
        m = ids.shape[0]
        if states.shape != (m, 6):
            raise DataFormatError("frame", f"states must be (M, 6) with M = {m}, got {states.shape}")
        if self.last_frame_t is not None and not t > self.last_frame_t:
            raise DataFormatError("frame", f"frame time {t!r} s is not after the previous frame's "
                                           f"{self.last_frame_t!r} s")
        k_new = self.tick_of(t)
        k_first = k_new if self.last_tick is None else self.last_tick + 1
        skipped = 0
        keep = self.phases * (self.cfg.hist_steps + 1)
        if k_new - k_first + 1 > keep:
            skipped = k_new - k_first + 1 - keep
            k_first = k_new - keep + 1
        ticks = np.arange(k_first, k_new + 1, dtype=np.int64)
        id_list = ids.tolist()
        self._forget_stale(t, set(id_list))

        # continuation or new instance, per object; the frame's tracks are never evicted for it
        get = self._slot_of_id.get
        prev = np.array([-1 if s is None else s for s in (get(tid) for tid in id_list)], np.int64)
        self._in_frame[:] = False
        self._in_frame[prev[prev >= 0]] = True
        slots, cont = self._slots(t, id_list, states, prev)

        self._write(t, slots, cont, states, ticks)
        self.last_frame_t = t
        if ticks.size:
            self.last_tick = int(ticks[-1])
        return IngestResult(ticks=ticks, slots=slots, keys=self.key[slots].copy(), skipped_ticks=skipped)

    def _write(self, t: float, slots: np.ndarray, cont: np.ndarray, states: np.ndarray, ticks: np.ndarray) -> None:
        """The finalised ticks of the frame's objects, then their newest samples (``write_ticks``)."""
        write_ticks(self.ring, self.ring_tick, self.last_t, self.last_state, slots, cont,
                    np.ascontiguousarray(states), ticks, t, self.step_s, float(self.cfg.time_eps_s))

    def _slots(self, t: float, id_list: list, states: np.ndarray, prev: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Each object's slot and whether it continues its track (``prev``: its track's slot,
        -1 for an id not tracked). The checks are vectorized; restarts and new instances are
        made in input order, so keys are handed out as by a loop over the objects (the loop is
        the reference in tests/test_edge_buffers.py)."""
        have = prev >= 0
        safe = np.maximum(prev, 0)
        dt_s = t - self.last_t[safe]
        jump = np.hypot(states[:, 0] - self.last_state[safe, 0], states[:, 1] - self.last_state[safe, 1])
        gap = have & (dt_s > self.cfg.max_gap_s)
        cont = have & ~gap & ~(jump > self.cfg.max_speed * dt_s)
        slots = prev.copy()
        for i in np.nonzero(~cont)[0].tolist():
            if have[i]:
                self.restarts["gap" if gap[i] else "jump"] += 1
                self._slot_of_id.pop(id_list[i])
                self._release(int(prev[i]))
            slots[i] = self._new_instance(id_list[i], t)
        return slots, cont

    # ---- queries ----------------------------------------------------------------------------
    def tick_members(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Track instances present at tick ``k``: (keys (P,) int64, states (P, 6) float64),
        ascending slot order."""
        cell = k % self.cells
        slots = np.nonzero(self.ring_tick[:, cell] == k)[0]
        return self.key[slots], self.ring[slots, cell]

    def present(self, slots: np.ndarray, k: int) -> np.ndarray:
        """(S, T) bool: slot present at the window ticks of ``k`` (``window_ticks``; slot -1: never)."""
        slots = np.asarray(slots, np.int64)
        ticks = self.window_ticks(k)
        cells = ticks % self.cells
        safe = np.maximum(slots, 0)
        out = self.ring_tick[safe[:, None], cells[None, :]] == ticks[None, :]
        out &= (slots >= 0)[:, None]
        return out

    def history(self, node_slots: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Windows ending at tick ``k`` (its ``window_ticks``) for node slots ``(B, N) int64`` (-1
        absent): ``hist (B, T, N, 6) float64`` (source frame, untranslated; 0 where absent) and
        ``hist_mask (B, T, N) bool``."""
        node_slots = np.asarray(node_slots, np.int64)
        ticks = self.window_ticks(k)
        cells = ticks % self.cells
        safe = np.maximum(node_slots, 0)
        mask = self.ring_tick[safe[:, None, :], cells[None, :, None]] == ticks[None, :, None]   # (B,T,N)
        mask &= (node_slots >= 0)[:, None, :]
        hist = self.ring[safe[:, None, :], cells[None, :, None]]                                 # (B,T,N,6)
        hist = np.where(mask[..., None], hist, 0.0)
        return hist, mask

    def positions_at(self, slots: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Grid positions of slots ``(S,) int64`` at tick ``k``: ``(S, 2) float64`` x, y metres
        (source frame; meaningless where absent) and ``(S,) bool`` present."""
        cell = k % self.cells
        return self.ring[slots, cell, 0:2], self.ring_tick[slots, cell] == k

    def agent_history(self, slots: np.ndarray, k: int, origin: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
        """Each agent's window ending at tick ``k`` for slots ``(A,) int64`` (-1 absent), translated
        by ``origin`` (x, y metres, float64 subtraction): ``(A, T, 6) float32`` (0 where absent)
        and ``(A, T) bool`` -- ``history`` of one row, transposed, translated and cast in one call
        (the scene-level model's ``agent_hist``, ``agent_mask``)."""
        return gather_agents(self.ring, self.ring_tick, np.asarray(slots, np.int64), self.window_ticks(k),
                             float(origin[0]), float(origin[1]))

    def __len__(self) -> int:
        return len(self._slot_of_id)
