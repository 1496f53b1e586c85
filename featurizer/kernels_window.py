"""njit drivers: the same step kernels run offline (all windows, prange over windows) and in
streaming (one frame for all targets: only the newest step's graph and criteria computed, the
earlier steps read from a per-(target, object, step) cache; only the q-ROFWEBM spans the window).

Scratch is allocated once per parallel chunk, never per window or per target; outputs are
preallocated by the caller (``featurizer.api`` / ``featurizer.streaming``).
"""
from __future__ import annotations

import numpy as np
from numba import njit, prange

from featurizer.config import FASTMATH, P_CRITERIA, P_S_HIGH, P_S_LOW
from featurizer.kernels_fuzzy import (
    gamma_by_age,
    step_criteria,
    webm_core,
    window_scores,
)
from featurizer.kernels_graph import graph_step
from featurizer.kernels_kinematic import (
    kinematic_levels,
    kinematic_step_criteria,
    kinematic_window_scores,
    step_levels,
)


@njit(cache=True, fastmath=FASTMATH)
def _scratch(n_t, n_nodes):
    idx = np.zeros(n_nodes, np.int64)
    ab = np.zeros((n_nodes, n_nodes), np.float64)
    mc = np.zeros((2, n_nodes, n_nodes), np.float64)
    vec = np.zeros(6 * n_nodes, np.float64)
    comp = np.zeros(n_nodes, np.int64)
    stack = np.zeros(n_nodes, np.int64)
    state = np.zeros((n_nodes, 6), np.float64)
    polar = np.zeros((n_nodes, 4), np.float64)
    cent_t = np.zeros((n_nodes, 3), np.float64)
    warm = np.zeros(n_nodes, np.float64)
    cent = np.zeros((n_t, n_nodes, 3), np.float64)
    pres = np.zeros((n_t, n_nodes), np.bool_)
    work = np.zeros(8 * n_t + 12, np.float64)
    return idx, ab, mc, vec, comp, stack, state, polar, cent_t, warm, cent, pres, work


@njit(cache=True, fastmath=FASTMATH)
def featurize_one(hist, mask, p, sc, polar_out, cent_out, bie, bfe, bie_n, bfe_n, zstep,
                  score, valid, hinc):
    """One window. hist (T, N, 6) float32, mask (T, N) bool. Outputs float32 except valid.
    Returns the number of eigenvector solves that hit the iteration budget.

    The score's criteria follow p[P_CRITERIA]: 0 = the centralities' derivatives
    (``kernels_fuzzy.window_scores``), 1 = the kinematic levels and rates
    (``kernels_kinematic``; the levels are written into the ``cent`` scratch once the
    centralities have been copied out). Polar features and centralities are the same in both."""
    idx, ab, mc, vec, comp, stack, state, polar, cent_t, warm, cent, pres, work = sc
    n_t = hist.shape[0]
    n_nodes = hist.shape[1]
    n_fail = 0
    for i in range(n_nodes):
        warm[i] = 0.0
    for t in range(n_t):
        tgt = mask[t, 0]
        for i in range(n_nodes):
            pres[t, i] = mask[t, i] and tgt
            if mask[t, i]:
                for k in range(6):
                    state[i, k] = hist[t, i, k]
        _it, conv = graph_step(state, mask[t], p, warm, polar, cent_t, idx, ab, mc, vec, comp, stack)
        if not conv:
            n_fail += 1
        for i in range(n_nodes):
            for k in range(4):
                polar_out[t, i, k] = polar[i, k]
            for k in range(3):
                cent[t, i, k] = cent_t[i, k]
                cent_out[t, i, k] = cent_t[i, k]
            warm[i] = cent_t[i, 2] if pres[t, i] else 0.0
    if p[P_CRITERIA] > 0.5:
        kinematic_levels(hist, mask, cent)
        kinematic_window_scores(cent, pres, p, bie, bfe, bie_n, bfe_n, zstep, score, valid, hinc, work)
    else:
        window_scores(cent, pres, p, bie, bfe, bie_n, bfe_n, zstep, score, valid, hinc, work)
    return n_fail


@njit(cache=True, parallel=True, fastmath=FASTMATH)
def featurize_batch(hist, mask, p, n_chunks, polar_out, cent_out, bie, bfe, bie_n, bfe_n, zstep,
                    score, valid, hinc, eig_fail):
    """All windows. hist (W, T, N, 6) float32 C-contiguous; mask (W, T, N) bool. Outputs
    preallocated with a leading W axis; eig_fail (W,) int32. Parallel over chunks of windows."""
    n_w = hist.shape[0]
    n_t = hist.shape[1]
    n_nodes = hist.shape[2]
    per = (n_w + n_chunks - 1) // n_chunks
    for c in prange(n_chunks):
        lo = c * per
        hi = min(n_w, lo + per)
        if lo >= hi:
            continue
        sc = _scratch(n_t, n_nodes)
        for w in range(lo, hi):
            eig_fail[w] = featurize_one(hist[w], mask[w], p, sc, polar_out[w], cent_out[w], bie[w],
                                        bfe[w], bie_n[w], bfe_n[w], zstep[w], score[w], valid[w],
                                        hinc[w])


@njit(cache=True, fastmath=FASTMATH)
def _select_neighbors(k_tgt, states, m_obj, slots, reg_lat, reg_along, k_max, nb_d, nb_slot, nb_k):
    """Nearest ``k_max`` (Euclidean) objects to object k_tgt inside the box |dx| <= reg_lat,
    |dy| <= reg_along (m), ties by slot.
    Writes nb_k[:n] (frame indices), sorted by distance; returns (n kept, n shed)."""
    n = 0
    shed = 0
    x0 = states[k_tgt, 0]
    y0 = states[k_tgt, 1]
    for k in range(m_obj):
        if k == k_tgt:
            continue
        dx = states[k, 0] - x0
        dy = states[k, 1] - y0
        if abs(dx) > reg_lat or abs(dy) > reg_along:
            continue
        d = np.sqrt(dx * dx + dy * dy)
        s = slots[k]
        # insertion into the sorted top list
        pos = n
        while pos > 0 and (nb_d[pos - 1] > d or (nb_d[pos - 1] == d and nb_slot[pos - 1] > s)):
            pos -= 1
        if pos >= k_max:
            shed += 1
            continue
        if n == k_max:
            shed += 1
            last = k_max - 1
        else:
            last = n
            n += 1
        for u in range(last, pos, -1):
            nb_d[u] = nb_d[u - 1]
            nb_slot[u] = nb_slot[u - 1]
            nb_k[u] = nb_k[u - 1]
        nb_d[pos] = d
        nb_slot[pos] = s
        nb_k[pos] = k
    return n, shed


# ---- streaming -----------------------------------------------------------------------------
# Per-(target, object, ring step) cache, written once when the step is the newest and read by the
# next T-1 frames (a step's values never change afterwards, see featurizer.streaming). Layout
# (target, object, step, field): the T steps of one (target, object) pair are contiguous.
#   cring (C, C, T, 5) float64: J(D), J(C), J(E), z, atanh(min(z^q, 1))
#   oring (C, C, T, 16) float32: polar (4), BIE (3), BFE (3), BIE_n (3), BFE_n (3)  (output values)
#   dring (C, C, T) uint8 flags: PRESENT (object in the target's node set at that step),
#         D1 (BIE defined: also present at the step before), D2 (BFE defined: and the one before)
# A (target, step) row is valid only while the target's own obj_pres at that step is set: the
# frame that sets obj_pres[target, step] rewrites the whole row, so stale rows need no clearing.
F_PRESENT = 1
F_D1 = 2
F_D2 = 4


@njit(cache=True, fastmath=FASTMATH)
def _stream_begin(pos, slots, states, obj_state, obj_pres):
    """Frame prologue: retire ring step ``pos`` (T frames old) and store this frame's states."""
    cap = obj_state.shape[0]
    for c in range(cap):
        obj_pres[c, pos] = False
    for k in range(slots.shape[0]):
        s = slots[k]
        obj_pres[s, pos] = True
        for f in range(6):
            obj_state[s, pos, f] = states[k, f]



@njit(cache=True)
def _zero_entry(k, t, a, cent_out, polar_out, bie, bie_n, bfe, bfe_n, zstep):
    """Output row k, step t, column a of a node with no value there: every field 0."""
    for f in range(3):
        cent_out[k, t, a, f] = 0.0
        bie[k, t, a, f] = 0.0
        bie_n[k, t, a, f] = 0.0
        bfe[k, t, a, f] = 0.0
        bfe_n[k, t, a, f] = 0.0
    for f in range(4):
        polar_out[k, t, a, f] = 0.0
    zstep[k, t, a] = 0.0

@njit(cache=True, fastmath=FASTMATH)
def _target_graph_step(k, tgt, tgt_prev, pos, prev, states, obj_state, slots, cring, dring, p, k_max,
                       reg_lat, reg_along, node_slots, n_shed, eig_fail, nb_d, nb_slot, nb_k, present,
                       state, warm, polar, cent_t, idx, ab, mc, vec, comp, stack):
    """Target k's node set at the newest step (itself + the nearest ``k_max`` neighbours in the
    region; ``node_slots[k]``, ``n_shed[k]``) and its graph step (``polar``, ``cent_t`` of the
    first n_cols rows; the eigenvector centrality warm-started from the cached previous step;
    ``eig_fail[k]``); clears the target's newest ``dring`` column. Returns n_cols (nodes)."""
    n_nb, shed = _select_neighbors(k, states, slots.shape[0], slots, reg_lat, reg_along, k_max, nb_d,
                                   nb_slot, nb_k)
    n_shed[k] = shed
    n_cols = n_nb + 1
    for a in range(node_slots.shape[1]):
        node_slots[k, a] = -1
    node_slots[k, 0] = tgt
    for a in range(n_nb):
        node_slots[k, a + 1] = nb_slot[a]
    for a in range(n_cols):
        s = node_slots[k, a]
        present[a] = True
        for f in range(6):
            state[a, f] = obj_state[s, pos, f]
        warm[a] = cring[tgt, s, prev, 2] if (tgt_prev and (dring[tgt, s, prev] & F_PRESENT)) else 0.0
    _it, conv = graph_step(state[:n_cols], present[:n_cols], p, warm[:n_cols], polar[:n_cols],
                           cent_t[:n_cols], idx, ab, mc, vec, comp, stack)
    eig_fail[k] = 0 if conv else 1
    for c in range(obj_state.shape[0]):
        dring[tgt, c, pos] = 0
    return n_cols


@njit(cache=True, fastmath=FASTMATH)
def _chunk_buffers(n_t, n_nodes, k_max, p, work):
    """Per-chunk buffers of both streaming branches: the neighbour search's (nb_d, nb_slot, nb_k,
    k_max), the node set's ``present``, the step criteria scratch sc (14,), the age weights gam
    (T,), per node the fuzzy-pair series zs, azs, gs (N, T) and their counts ms (N,), and
    webm_core's xb, xf, yb, yf views of ``work``."""
    gam = np.zeros(n_t, np.float64)
    gamma_by_age(n_t, p, gam)
    return (np.zeros(k_max, np.float64), np.zeros(k_max, np.int64), np.zeros(k_max, np.int64),
            np.zeros(n_nodes, np.bool_), np.zeros(14, np.float64), gam,
            np.zeros((n_nodes, n_t), np.float64), np.zeros((n_nodes, n_t), np.float64),
            np.zeros((n_nodes, n_t), np.float64), np.zeros(n_nodes, np.int64),
            work[4 * n_t:5 * n_t], work[5 * n_t:6 * n_t], work[6 * n_t:7 * n_t], work[7 * n_t:8 * n_t])


@njit(cache=True, fastmath=FASTMATH)
def _stream_targets(lo, hi, pos, frame_no, slots, states, obj_state, obj_pres, cring, oring, dring,
                    p, k_max, reg_lat, reg_along, ncols, node_slots, n_shed, polar_out, cent_out,
                    bie, bfe, bie_n, bfe_n, zstep, score, valid, hinc, eig_fail):
    """Targets lo..hi-1 of one frame (see :func:`stream_frame`)."""
    n_t = obj_state.shape[1]
    n_nodes = node_slots.shape[1]
    idx, ab, mc, vec, comp, stack, state, polar, cent_t, warm, _cent, _pres, work = _scratch(n_t, n_nodes)
    (nb_d, nb_slot, nb_k, present, sc, gam, zs, azs, gs, ms,
     xb, xf, yb, yf) = _chunk_buffers(n_t, n_nodes, k_max, p, work)
    prev = (pos - 1) % n_t
    prev2 = (pos - 2) % n_t
    for k in range(lo, hi):
        tgt = slots[k]
        # the target's rows at the two previous steps are valid only if it was in those frames
        tgt_prev = frame_no >= 1 and obj_pres[tgt, prev]
        tgt_prev2 = frame_no >= 2 and obj_pres[tgt, prev2]
        # ---- newest step: graph on the current node set, then its criteria (cached) ----------
        n_cols = _target_graph_step(k, tgt, tgt_prev, pos, prev, states, obj_state, slots, cring, dring, p,
                                    k_max, reg_lat, reg_along, node_slots, n_shed, eig_fail, nb_d, nb_slot,
                                    nb_k, present, state, warm, polar, cent_t, idx, ab, mc, vec, comp, stack)
        for a in range(n_cols):
            s = node_slots[k, a]
            d1 = tgt_prev and obj_pres[s, prev] and (dring[tgt, s, prev] & F_PRESENT) != 0
            d2 = d1 and tgt_prev2 and obj_pres[s, prev2] and (dring[tgt, s, prev2] & F_PRESENT) != 0
            for f in range(3):
                cring[tgt, s, pos, f] = cent_t[a, f]
            for f in range(4):
                oring[tgt, s, pos, f] = polar[a, f]
            if d1:
                step_criteria(cent_t[a, 0], cent_t[a, 1], cent_t[a, 2],
                              cring[tgt, s, prev, 0], cring[tgt, s, prev, 1], cring[tgt, s, prev, 2],
                              cring[tgt, s, prev2, 0], cring[tgt, s, prev2, 1], cring[tgt, s, prev2, 2],
                              d2, p, sc)
                for f in range(12):
                    oring[tgt, s, pos, 4 + f] = sc[f]
                cring[tgt, s, pos, 3] = sc[12]
                cring[tgt, s, pos, 4] = sc[13]
            else:
                for f in range(12):
                    oring[tgt, s, pos, 4 + f] = 0.0
                cring[tgt, s, pos, 3] = 0.0
                cring[tgt, s, pos, 4] = 0.0
            dring[tgt, s, pos] = F_PRESENT | (F_D1 if d1 else 0) | (F_D2 if d2 else 0)
        # ---- the window from the cache: outputs (step-major: contiguous writes), series --------
        _gather_window(k, tgt, n_cols, pos, frame_no, obj_pres, node_slots, cring, oring, dring, gam, ncols,
                       ms, zs, azs, gs, cent_out, polar_out, bie, bie_n, bfe, bfe_n, zstep, False)
        # ---- q-ROFWEBM per node (its weights depend on each step's age: every frame) ----------
        _node_scores(k, n_cols, ncols, ms, zs, azs, gs, p, xb, xf, yb, yf, score, valid, hinc)


@njit(cache=True, fastmath=FASTMATH)
def _gather_window(k, tgt, n_cols, pos, frame_no, obj_pres, node_slots, cring, oring, dring, gam, ncols,
                   ms, zs, azs, gs, cent_out, polar_out, bie, bie_n, bfe, bfe_n, zstep, kinematic):
    """Output row k (target slot ``tgt``, ``n_cols`` nodes) from the cache: centralities, polar,
    BIE/BFE and their normalised values, step scores, and per node the fuzzy-pair series
    (``zs``, ``azs``, ``gs``; ``ms[a]`` pairs) for the q-ROFWEBM. Which steps carry a criterion:
    centrality criteria -- BIE (a first derivative) from the second step a node is present in a
    row, BFE and the step score from the third; ``kinematic`` -- BIE (a level) at every present
    step, BFE and the step score from the second. Absent entries and columns an earlier frame
    used beyond ``n_cols`` are zeroed."""
    n_t = obj_pres.shape[1]
    for a in range(n_cols):
        ms[a] = 0
    for t in range(n_t):
        age = n_t - 1 - t
        r = (pos - age) % n_t
        row_ok = age <= frame_no and obj_pres[tgt, r]
        for a in range(n_cols):
            s = node_slots[k, a]
            fl = dring[tgt, s, r] if (row_ok and obj_pres[s, r]) else 0
            if fl & F_PRESENT:
                for f in range(3):
                    cent_out[k, t, a, f] = cring[tgt, s, r, f]
                for f in range(4):
                    polar_out[k, t, a, f] = oring[tgt, s, r, f]
                if kinematic:
                    bie_ok = True
                    bfe_ok = t >= 1 and (fl & F_D1) != 0
                else:
                    bie_ok = t >= 1 and (fl & F_D1) != 0
                    bfe_ok = t >= 2 and (fl & F_D2) != 0
                if bie_ok:
                    for f in range(3):
                        bie[k, t, a, f] = oring[tgt, s, r, 4 + f]
                        bie_n[k, t, a, f] = oring[tgt, s, r, 10 + f]
                else:
                    for f in range(3):
                        bie[k, t, a, f] = 0.0
                        bie_n[k, t, a, f] = 0.0
                if bfe_ok:
                    for f in range(3):
                        bfe[k, t, a, f] = oring[tgt, s, r, 7 + f]
                        bfe_n[k, t, a, f] = oring[tgt, s, r, 13 + f]
                    z = cring[tgt, s, r, 3]
                    zstep[k, t, a] = z
                    mm = ms[a]
                    zs[a, mm] = z
                    azs[a, mm] = cring[tgt, s, r, 4]
                    gs[a, mm] = gam[age]
                    ms[a] = mm + 1
                else:
                    for f in range(3):
                        bfe[k, t, a, f] = 0.0
                        bfe_n[k, t, a, f] = 0.0
                    zstep[k, t, a] = 0.0
            else:
                _zero_entry(k, t, a, cent_out, polar_out, bie, bie_n, bfe, bfe_n, zstep)
        # columns used by this output row in an earlier frame and not now: zero them
        for a in range(n_cols, ncols[k]):
            _zero_entry(k, t, a, cent_out, polar_out, bie, bie_n, bfe, bfe_n, zstep)


@njit(cache=True, fastmath=FASTMATH)
def _node_scores(k, n_cols, ncols, ms, zs, azs, gs, p, xb, xf, yb, yf, score, valid, hinc):
    """Output row k's score, valid and incidence for its ``n_cols`` nodes from their ``ms[a]``
    step scores (q-ROFWEBM, ``kernels_fuzzy.webm_core``); columns an earlier frame used beyond
    ``n_cols`` are zeroed; ``ncols[k]`` becomes ``n_cols``."""
    for a in range(n_cols):
        m = ms[a]
        mu, _nu = webm_core(zs[a], azs[a], gs[a], m, p, xb, xf, yb, yf, False)
        score[k, a] = mu
        valid[k, a] = m >= 1
        _set_h(hinc, k, a, mu, p)
    for a in range(n_cols, ncols[k]):
        score[k, a] = 0.0
        valid[k, a] = False
        for f in range(3):
            hinc[k, a, f] = 0.0
    ncols[k] = n_cols


@njit(cache=True, fastmath=FASTMATH)
def _set_h(hinc, k, a, mu, p):
    """hinc[k, a] = the incidence row of score mu (as kernels_fuzzy.hyperedge, for (M, N, 3))."""
    hinc[k, a, 0] = 0.0
    hinc[k, a, 1] = 0.0
    hinc[k, a, 2] = 0.0
    if mu < p[P_S_LOW]:
        hinc[k, a, 0] = 1.0
    elif mu < p[P_S_HIGH]:
        hinc[k, a, 1] = 1.0
    else:
        hinc[k, a, 2] = 1.0


@njit(cache=True, fastmath=FASTMATH)
def stream_frame_serial(pos, frame_no, slots, states, obj_state, obj_pres, cring, oring, dring, p,
                        k_max, reg_lat, reg_along, n_chunks, ncols, node_slots, n_shed, polar_out,
                        cent_out, bie, bfe, bie_n, bfe_n, zstep, score, valid, hinc, eig_fail):
    """:func:`stream_frame` in the calling thread (no parallel region; n_chunks ignored)."""
    _stream_begin(pos, slots, states, obj_state, obj_pres)
    _stream_targets(0, slots.shape[0], pos, frame_no, slots, states, obj_state, obj_pres, cring,
                    oring, dring, p, k_max, reg_lat, reg_along, ncols, node_slots, n_shed,
                    polar_out, cent_out, bie, bfe, bie_n, bfe_n, zstep, score, valid, hinc, eig_fail)


@njit(cache=True, parallel=True, fastmath=FASTMATH)
def stream_frame(pos, frame_no, slots, states, obj_state, obj_pres, cring, oring, dring, p, k_max,
                 reg_lat, reg_along, n_chunks, ncols, node_slots, n_shed, polar_out, cent_out, bie,
                 bfe, bie_n, bfe_n, zstep, score, valid, hinc, eig_fail):
    """One frame for all targets, parallel over ``n_chunks`` chunks of targets.

    pos: ring index of this frame (frame_no % T); slots (M,) int64 object slots of this frame;
    states (M, 6) float64 road frame. Ring state (updated in place): obj_state (C, T, 6) float64,
    obj_pres (C, T) bool; the per-(target, object, step) cache cring / oring / dring (layout at
    the top of this section). k_max neighbours inside the box |dx| <= reg_lat, |dy| <= reg_along
    (m). ncols (C,) int64: node columns written per output row (columns past this frame's count
    are zeroed). Outputs per target (leading axis M): node_slots (M, N) int64 (-1 absent),
    n_shed (M,) int32, polar_out / cent_out / bie / ... as in featurize_batch, eig_fail (M,) int32.
    Only the newest step's graph and criteria are computed; the older T-1 steps are read from the
    cache and only the q-ROFWEBM (whose weights depend on each step's age) runs over the window.
    """
    _stream_begin(pos, slots, states, obj_state, obj_pres)
    m_obj = slots.shape[0]
    per = (m_obj + n_chunks - 1) // n_chunks
    for ch in prange(n_chunks):
        lo = ch * per
        hi = min(m_obj, lo + per)
        if lo < hi:
            _stream_targets(lo, hi, pos, frame_no, slots, states, obj_state, obj_pres, cring, oring,
                            dring, p, k_max, reg_lat, reg_along, ncols, node_slots, n_shed,
                            polar_out, cent_out, bie, bfe, bie_n, bfe_n, zstep, score, valid, hinc,
                            eig_fail)


# ---- streaming, kinematic criteria (FeaturizerConfig.criteria = "kinematic") ----------------------
# The same rings and flags as above, with two differences (featurizer.kernels_kinematic):
#   cring (C, C, T, 8) float64: J(D), J(C), J(E), z, atanh(min(z^q, 1)), then the three kinematic
#         levels (inverse time headway [1/s], speed above the neighbours [m/s], |vx| [m/s]) of the
#         step, computed on the node set chosen at that step (the rate of the next step needs them);
#   dring: F_D1 = BFE (the rate) and z defined (node and target present at the step before too);
#         F_D2 is not used (BIE, the level, is defined wherever F_PRESENT is).
# The graph (polar, centralities, warm start) is computed exactly as in the centrality branch.
KIN_CRING_FIELDS = 8


@njit(cache=True, fastmath=FASTMATH)
def _stream_targets_kinematic(lo, hi, pos, frame_no, slots, states, obj_state, obj_pres, cring,
                              oring, dring, p, k_max, reg_lat, reg_along, ncols, node_slots, n_shed,
                              polar_out, cent_out, bie, bfe, bie_n, bfe_n, zstep, score, valid, hinc,
                              eig_fail):
    """Targets lo..hi-1 of one frame, kinematic criteria (see :func:`stream_frame_kinematic`)."""
    n_t = obj_state.shape[1]
    n_nodes = node_slots.shape[1]
    idx, ab, mc, vec, comp, stack, state, polar, cent_t, warm, _cent, _pres, work = _scratch(n_t, n_nodes)
    (nb_d, nb_slot, nb_k, present, sc, gam, zs, azs, gs, ms,
     xb, xf, yb, yf) = _chunk_buffers(n_t, n_nodes, k_max, p, work)
    lev = np.zeros((n_nodes, 3), np.float64)
    prev = (pos - 1) % n_t
    for k in range(lo, hi):
        tgt = slots[k]
        tgt_prev = frame_no >= 1 and obj_pres[tgt, prev]
        # ---- newest step: graph and kinematic levels on the current node set (cached) ---------
        n_cols = _target_graph_step(k, tgt, tgt_prev, pos, prev, states, obj_state, slots, cring, dring, p,
                                    k_max, reg_lat, reg_along, node_slots, n_shed, eig_fail, nb_d, nb_slot,
                                    nb_k, present, state, warm, polar, cent_t, idx, ab, mc, vec, comp, stack)
        step_levels(state[:n_cols], present[:n_cols], lev[:n_cols])
        for a in range(n_cols):
            s = node_slots[k, a]
            d1 = tgt_prev and obj_pres[s, prev] and (dring[tgt, s, prev] & F_PRESENT) != 0
            for f in range(3):
                cring[tgt, s, pos, f] = cent_t[a, f]
                cring[tgt, s, pos, 5 + f] = lev[a, f]
            for f in range(4):
                oring[tgt, s, pos, f] = polar[a, f]
            rp = prev if d1 else pos
            kinematic_step_criteria(lev[a, 0], lev[a, 1], lev[a, 2], cring[tgt, s, rp, 5],
                                    cring[tgt, s, rp, 6], cring[tgt, s, rp, 7], d1, p, sc)
            for f in range(12):
                oring[tgt, s, pos, 4 + f] = sc[f]
            cring[tgt, s, pos, 3] = sc[12]
            cring[tgt, s, pos, 4] = sc[13]
            dring[tgt, s, pos] = F_PRESENT | (F_D1 if d1 else 0)
        # ---- the window from the cache: outputs (step-major: contiguous writes), series --------
        _gather_window(k, tgt, n_cols, pos, frame_no, obj_pres, node_slots, cring, oring, dring, gam, ncols,
                       ms, zs, azs, gs, cent_out, polar_out, bie, bie_n, bfe, bfe_n, zstep, True)
        # ---- q-ROFWEBM per node (its weights depend on each step's age: every frame) ----------
        _node_scores(k, n_cols, ncols, ms, zs, azs, gs, p, xb, xf, yb, yf, score, valid, hinc)


@njit(cache=True, fastmath=FASTMATH)
def stream_frame_kinematic_serial(pos, frame_no, slots, states, obj_state, obj_pres, cring, oring,
                                  dring, p, k_max, reg_lat, reg_along, n_chunks, ncols, node_slots,
                                  n_shed, polar_out, cent_out, bie, bfe, bie_n, bfe_n, zstep, score,
                                  valid, hinc, eig_fail):
    """:func:`stream_frame_kinematic` in the calling thread (no parallel region; n_chunks ignored)."""
    _stream_begin(pos, slots, states, obj_state, obj_pres)
    _stream_targets_kinematic(0, slots.shape[0], pos, frame_no, slots, states, obj_state, obj_pres,
                              cring, oring, dring, p, k_max, reg_lat, reg_along, ncols, node_slots,
                              n_shed, polar_out, cent_out, bie, bfe, bie_n, bfe_n, zstep, score,
                              valid, hinc, eig_fail)


@njit(cache=True, parallel=True, fastmath=FASTMATH)
def stream_frame_kinematic(pos, frame_no, slots, states, obj_state, obj_pres, cring, oring, dring, p,
                           k_max, reg_lat, reg_along, n_chunks, ncols, node_slots, n_shed, polar_out,
                           cent_out, bie, bfe, bie_n, bfe_n, zstep, score, valid, hinc, eig_fail):
    """:func:`stream_frame` with the kinematic score criteria: the same arguments, except cring
    (C, C, T, 8) float64 (layout at the top of this section). bie = the newest level, bfe = its
    rate against the step before, both cached per step like the centrality criteria."""
    _stream_begin(pos, slots, states, obj_state, obj_pres)
    m_obj = slots.shape[0]
    per = (m_obj + n_chunks - 1) // n_chunks
    for ch in prange(n_chunks):
        lo = ch * per
        hi = min(m_obj, lo + per)
        if lo < hi:
            _stream_targets_kinematic(lo, hi, pos, frame_no, slots, states, obj_state, obj_pres,
                                      cring, oring, dring, p, k_max, reg_lat, reg_along, ncols,
                                      node_slots, n_shed, polar_out, cent_out, bie, bfe, bie_n,
                                      bfe_n, zstep, score, valid, hinc, eig_fail)
