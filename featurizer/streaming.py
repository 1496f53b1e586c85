"""Streaming path: one new frame for all tracked objects -> the same features as the offline path.

Per frame, every object is a target. Its node set is itself + the nearest K objects (Euclidean)
inside the box |dx| <= ``stream_region_lateral``, |dy| <= ``stream_region_along`` at this frame
(the windows' region when lanes are unknown; ties by slot; the rest are counted in ``n_shed``).
Only the newest step is computed: its graph (polar, DGG, the three centralities) and, for each
node, its BIE/BFE, fuzzy inference and step score z. A step's values never change afterwards, so
they go into a per-(target, object, step) ring cache and the earlier T-1 steps are read from it.
Only the q-ROFWEBM runs over the whole window every frame (its weights depend on each step's age,
which changes every frame).

Equivalence with the offline windows: a step's centralities depend on the node set chosen at
that step. Offline windows choose the node set once, at t0. The two paths therefore agree
exactly (≤ 1e-6, tested) whenever a target's node set is the same at every step of the window
-- e.g. at most K neighbours within the region. When membership changes inside a window the
streaming values of older steps are those computed with the node set of their own time (the
only causal choice); documented in docs/featurizer.md.

Criteria: ``cfg.criteria`` "centrality" (default, the paper) or "kinematic"
(``featurizer.kernels_kinematic``: the newest step's three kinematic levels are computed on that
step's node set and cached with the centralities, the rate against the cached level of the step
before; ``kernels_window.stream_frame_kinematic``). The same equivalence with the offline windows
holds (tested in tests/test_featurizer_kinematic.py, also with nodes entering mid-window).

Budget: ``stream_capacity`` objects at once (more raises BudgetExceeded: the frame is not
silently truncated). An object's slot is kept for T frames after it was last seen so windows
that still contain it stay valid, then recycled (its rings cleared).

The id -> slot mapping is a Python dict at the boundary (one lookup per object and frame); the
rest runs in one njit call with preallocated state and outputs.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from featurizer.api import Features, alloc_features
from featurizer.config import Calibration, FeaturizerConfig, pack_params
from featurizer.kernels_window import (
    KIN_CRING_FIELDS,
    stream_frame,
    stream_frame_kinematic,
    stream_frame_kinematic_serial,
    stream_frame_serial,
)
from hit.errors import BudgetExceeded, ConfigError, DataFormatError


@dataclass
class StreamFrame:
    """Features of one frame. ``features`` has a leading axis M (the frame's objects, in input
    order); ``node_ids`` (M, N) int64 track ids of each target's nodes (-1 absent), node 0 = the
    target; ``n_shed`` (M,) int32 neighbours past the K budget."""

    ids: np.ndarray
    node_ids: np.ndarray
    features: Features


class StreamingFeaturizer:
    """Ring-buffered featurizer for a live track stream (frames at ``cfg.dt`` spacing)."""

    def __init__(self, cfg: FeaturizerConfig | None = None, calib: Calibration | None = None,
                 n_threads: int = 1):
        """n_threads: numba threads per frame. 1 (default) runs the frame in the calling thread
        without a parallel region; >= 2 splits the targets over that many threads. On the
        shared 2-core target 1 thread was faster or equal (docs/featurizer.md, Speed).

        Memory: the per-(target, object, step) cache is C² T (5 float64 + 16 float32 + 1 byte)
        = 43 MB at stream_capacity C = 160, T = 16 (allocated zeroed, pages touched on use);
        with criteria="kinematic" 8 float64 (the step's three levels too): 53 MB.

        calib: default ``Calibration.for_criteria(cfg.criteria)`` (as ``featurize_windows``)."""
        self.cfg = cfg or FeaturizerConfig()
        kinematic = self.cfg.criteria == "kinematic"
        if self.cfg.criteria not in ("centrality", "kinematic"):   # FeaturizerConfig refuses others
            raise ConfigError(f"StreamingFeaturizer: criteria={self.cfg.criteria!r}: no streaming kernel; "
                              "choose 'centrality' or 'kinematic'")
        self.calib = calib or Calibration.for_criteria(self.cfg.criteria)
        self._p = pack_params(self.cfg, self.calib)
        c, t, n = self.cfg.stream_capacity, self.cfg.hist_steps, self.cfg.n_nodes
        self._obj_state = np.zeros((c, t, 6), np.float64)
        self._obj_pres = np.zeros((c, t), np.bool_)
        self._cring = np.zeros((c, c, t, KIN_CRING_FIELDS if kinematic else 5), np.float64)
        self._oring = np.zeros((c, c, t, 16), np.float32)
        self._dring = np.zeros((c, c, t), np.uint8)
        self._ncols = np.zeros(c, np.int64)
        self._out = alloc_features(c, t, n)
        self._out.node_slots = np.full((c, n), -1, np.int64)
        self._out.n_shed = np.zeros(c, np.int32)
        self._slot_of: dict[int, int] = {}
        self._id_of_slot = np.full(c + 1, -1, np.int64)    # [c] stays -1: node_slots -1 maps to it
        self._last_seen = np.full(c, -(10 ** 9), np.int64)
        self._free = list(range(c - 1, -1, -1))
        self._slots_buf = np.zeros(c, np.int64)
        self.frame_no = 0
        self._threads = max(1, min(int(n_threads), numba.config.NUMBA_NUM_THREADS))
        self._n_chunks = self._threads
        if kinematic:
            self._kernel = stream_frame_kinematic_serial if self._threads == 1 else stream_frame_kinematic
        else:
            self._kernel = stream_frame_serial if self._threads == 1 else stream_frame

    # ---- slots ---------------------------------------------------------------------------------
    def _recycle(self):
        stale = [i for i, s in self._slot_of.items()
                 if self.frame_no - self._last_seen[s] >= self.cfg.hist_steps]
        for i in stale:
            s = self._slot_of.pop(i)
            self._id_of_slot[s] = -1
            self._free.append(s)

    def _alloc(self, track_id: int) -> int:
        if not self._free:
            self._recycle()
        if not self._free:
            raise BudgetExceeded(
                f"streaming featurizer: more than stream_capacity={self.cfg.stream_capacity} "
                f"objects tracked within the last {self.cfg.hist_steps} frames (frame {self.frame_no}); "
                "raise FeaturizerConfig.stream_capacity")
        s = self._free.pop()
        self._slot_of[track_id] = s
        self._id_of_slot[s] = track_id
        self._obj_pres[s, :] = False
        self._dring[s] = 0          # not needed for correctness (rows are validated by obj_pres)
        self._dring[:, s] = 0
        return s

    # ---- one frame -----------------------------------------------------------------------------
    def step(self, ids, states) -> StreamFrame:
        """Featurize one frame. ids (M,) int64 unique track ids; states (M, 6) float64 road frame
        [x, y (m), vx, vy (m/s), ax, ay (m/s²)]. Returns views into preallocated buffers, valid
        until the next call (copy to keep)."""
        ids = np.asarray(ids)
        states = np.asarray(states, dtype=np.float64)
        m = ids.shape[0]
        if ids.ndim != 1 or states.shape != (m, 6):
            raise DataFormatError("frame", f"ids (M,) and states (M, 6) expected, "
                                           f"got {ids.shape} and {states.shape}")
        if m > self.cfg.stream_capacity:
            raise BudgetExceeded(f"frame {self.frame_no}: {m} objects > "
                                 f"stream_capacity={self.cfg.stream_capacity}")
        # a sum is finite iff every value is (an overflowing sum falls through to the full check)
        if not math.isfinite(float(states.sum())) and not np.isfinite(states).all():
            raise DataFormatError("frame", f"frame {self.frame_no}: non-finite state values")
        id_list = ids.tolist()
        if len(set(id_list)) != m:
            raise DataFormatError("frame", f"frame {self.frame_no}: duplicate track ids")
        if self.frame_no % self.cfg.hist_steps == 0:
            self._recycle()
        slots = self._slots_buf[:m]
        get = self._slot_of.get
        sl = [get(i) for i in id_list]
        if None in sl:
            sl = [s if s is not None else self._alloc(i) for s, i in zip(sl, id_list)]
        slots[:] = sl
        self._last_seen[slots] = self.frame_no
        states = np.ascontiguousarray(states)
        o = self._out
        pos = self.frame_no % self.cfg.hist_steps
        args = (pos, self.frame_no, slots, states, self._obj_state, self._obj_pres, self._cring,
                self._oring, self._dring, self._p, self.cfg.max_neighbors,
                self.cfg.stream_region_lateral, self.cfg.stream_region_along, self._n_chunks,
                self._ncols, o.node_slots, o.n_shed, o.polar, o.cent, o.bie, o.bfe, o.bie_n,
                o.bfe_n, o.step_score, o.score, o.score_valid, o.H, o.eig_fail)
        if self._threads == 1:
            self._kernel(*args)
        else:
            prev_threads = numba.get_num_threads()
            numba.set_num_threads(self._threads)
            try:
                self._kernel(*args)
            finally:
                numba.set_num_threads(prev_threads)
        self.frame_no += 1
        view = Features(polar=o.polar[:m], cent=o.cent[:m], bie=o.bie[:m], bfe=o.bfe[:m],
                        bie_n=o.bie_n[:m], bfe_n=o.bfe_n[:m], step_score=o.step_score[:m],
                        score=o.score[:m], score_valid=o.score_valid[:m], H=o.H[:m],
                        eig_fail=o.eig_fail[:m], n_shed=o.n_shed[:m], node_slots=o.node_slots[:m])
        node_ids = self._id_of_slot[o.node_slots[:m]]     # slot -1 -> the trailing -1 entry
        return StreamFrame(ids=ids.astype(np.int64), node_ids=node_ids, features=view)
