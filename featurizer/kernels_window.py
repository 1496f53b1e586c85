"""njit drivers: the same step kernels run offline (all windows, prange over windows) and in
streaming (one frame for all targets, only the newest step's graph solved, earlier centralities
from ring buffers).

Scratch is allocated once per parallel chunk, never per window or per target; outputs are
preallocated by the caller (``featurizer.api`` / ``featurizer.streaming``).
"""
from __future__ import annotations

import numpy as np
from numba import njit, prange

from featurizer.config import FASTMATH
from featurizer.kernels_fuzzy import window_scores
from featurizer.kernels_graph import graph_step, polar_step


@njit(cache=True, fastmath=FASTMATH)
def _scratch(n_t, n_nodes):
    idx = np.zeros(n_nodes, np.int64)
    ab = np.zeros((n_nodes, n_nodes), np.float64)
    mc = np.zeros((n_nodes, n_nodes), np.float64)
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
    Returns the number of eigenvector solves that hit the iteration budget."""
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


@njit(cache=True, parallel=True, fastmath=FASTMATH)
def stream_frame(pos, frame_no, slots, states, obj_state, obj_pres, jring, jpres, p, k_max,
                 reg_lat, reg_along, n_chunks, node_slots, n_shed, polar_out, cent_out, bie, bfe,
                 bie_n, bfe_n, zstep, score, valid, hinc, eig_fail):
    """One frame for all targets.

    pos: ring index of this frame (frame_no % T); slots (M,) int64 object slots of this frame;
    states (M, 6) float64 road frame. Ring state (updated in place): obj_state (C, T, 6) float64,
    obj_pres (C, T) bool, jring (C, T, C, 3) float64: [a, t, b] = centralities of object b in
    target a's graph at ring step t; jpres (C, T, C) bool. k_max neighbours inside the box
    |dx| <= reg_lat, |dy| <= reg_along (m). Outputs per target (leading axis M): node_slots
    (M, N) int64 (-1 absent), n_shed (M,) int32, polar_out / cent_out / bie / ... as in featurize_batch, eig_fail (M,) int32.
    Only the newest step's graph is solved; older centralities come from jring.
    """
    m_obj = slots.shape[0]
    n_t = obj_state.shape[1]
    n_nodes = node_slots.shape[1]
    cap = obj_state.shape[0]
    for c in range(cap):
        if obj_pres[c, pos]:
            for b in range(cap):
                jpres[c, pos, b] = False
        obj_pres[c, pos] = False
    for k in range(m_obj):
        s = slots[k]
        obj_pres[s, pos] = True
        for f in range(6):
            obj_state[s, pos, f] = states[k, f]
    prev = (pos - 1) % n_t
    per = (m_obj + n_chunks - 1) // n_chunks
    for ch in prange(n_chunks):
        lo = ch * per
        hi = min(m_obj, lo + per)
        if lo >= hi:
            continue
        idx, ab, mc, vec, comp, stack, state, polar, cent_t, warm, cent, pres, work = _scratch(n_t, n_nodes)
        nb_d = np.zeros(k_max, np.float64)
        nb_slot = np.zeros(k_max, np.int64)
        nb_k = np.zeros(k_max, np.int64)
        present = np.zeros(n_nodes, np.bool_)
        for k in range(lo, hi):
            tgt = slots[k]
            n_nb, shed = _select_neighbors(k, states, m_obj, slots, reg_lat, reg_along, k_max, nb_d,
                                           nb_slot, nb_k)
            n_shed[k] = shed
            for a in range(n_nodes):
                node_slots[k, a] = -1
            node_slots[k, 0] = tgt
            for a in range(n_nb):
                node_slots[k, a + 1] = nb_slot[a]
            # newest step: graph on the current node set
            for a in range(n_nodes):
                s = node_slots[k, a]
                present[a] = s >= 0
                for f in range(6):
                    state[a, f] = obj_state[s, pos, f] if s >= 0 else 0.0
                warm[a] = jring[tgt, prev, s, 2] if (s >= 0 and jpres[tgt, prev, s]) else 0.0
            _it, conv = graph_step(state, present, p, warm, polar, cent_t, idx, ab, mc, vec, comp, stack)
            eig_fail[k] = 0 if conv else 1
            for c in range(cap):
                jpres[tgt, pos, c] = False
            for a in range(n_nodes):
                s = node_slots[k, a]
                if s >= 0:
                    jpres[tgt, pos, s] = True
                    for f in range(3):
                        jring[tgt, pos, s, f] = cent_t[a, f]
            # the window: centralities from the ring, polar features recomputed from states
            for t in range(n_t):
                r = (pos - (n_t - 1 - t)) % n_t
                back_ok = (n_t - 1 - t) <= frame_no
                for a in range(n_nodes):
                    s = node_slots[k, a]
                    ok = s >= 0 and back_ok and obj_pres[s, r] and jpres[tgt, r, s]
                    pres[t, a] = ok
                    present[a] = s >= 0 and back_ok and obj_pres[s, r]
                    for f in range(3):
                        cent[t, a, f] = jring[tgt, r, s, f] if ok else 0.0
                        cent_out[k, t, a, f] = cent[t, a, f]
                    for f in range(6):
                        state[a, f] = obj_state[s, r, f] if present[a] else 0.0
                polar_step(state, present, p, polar)
                for a in range(n_nodes):
                    for f in range(4):
                        polar_out[k, t, a, f] = polar[a, f] if pres[t, a] else 0.0
            window_scores(cent, pres, p, bie[k], bfe[k], bie_n[k], bfe_n[k], zstep[k], score[k],
                          valid[k], hinc[k], work)
