"""njit kernels of the kinematic score criteria (``FeaturizerConfig.criteria = "kinematic"``).

The aggressiveness score's criteria are, instead of the centralities' derivatives, three
quantities of the vehicle's own motion relative to its neighbours, computed per node and step
from the window's own node set (docs/behavior-check.md, "The restored variant"; the numpy
original is ``calibration.behavior_study.kinematic_series``):

* 0: **inverse time headway** v_i / max(gap_i, MIN_GAP) [1/s] to the nearest node ahead in the
  same lane: j != i present at that step with |x_j - x_i| < SAME_LANE_DX and y_j - y_i > 0,
  gap = y_j - y_i [m] (centre to centre); 0 without such a leader in the node set;
* 1: **speed above the neighbours** max(0, v_i - mean_j v_j) [m/s] over the other present nodes
  j (0 if there is none); v = |(vx, vy)|;
* 2: **|lateral speed|** |vx_i| [m/s].

"Present" for these levels is the window's ``mask`` (as in ``kinematic_series``); a node absent
at a step gets 0 there.

Criteria (choices; the centrality branch's conventions where they carry over):

* BIE role = the level |x_t| (the levels are >= 0), defined at every step where the node and the
  target are present (``pres``); BFE role = the rate |x_t - x_{t-1}| / dt [unit/s], defined where
  ``pres`` holds at t and t-1; 0 at step 0, at the first step of a node's presence (after a
  gap too) and wherever undefined. Unlike the centrality branch, BIE is non-zero already at a
  node's first present step, because a level needs no previous step.
* A fuzzy pair (one z_t) per step where both roles are defined (pres at t and t-1): m <= T - 1
  pairs, one more per presence run than the centrality branch (which needs t-2 for its second
  difference). The behavior study fed the levels through ``window_scores`` via a running
  integral, which also made BIE undefined at the first present step and required t-2 for a
  pair; the rates and levels are otherwise the same, so its AUC figures carry over up to that
  one extra pair per run.
* Normalisation min(x / scale, 1) with the calibration's ``bie_scale`` / ``bfe_scale`` (the
  kinematic default is ``featurizer.config.KINEMATIC_BIE_SCALE`` / ``KINEMATIC_BFE_SCALE``, from
  ``Calibration.for_criteria("kinematic")``), the reduction of ``criterion_reduce``, the Appendix-D
  sets, the Table-3 rules and the q-ROFWEBM: the unchanged ``kernels_fuzzy`` step and window
  kernels (``step_z``, ``webm_core``, ``hyperedge``, ``gamma_by_age``).

Both paths implement this branch with the same step kernels (:func:`step_levels`,
:func:`kinematic_step_criteria`): the offline windows (``featurizer.api.featurize_windows``, via
:func:`kinematic_levels` / :func:`kinematic_window_scores`) and the streaming path
(``featurizer.streaming``, ``kernels_window.stream_frame_kinematic``: each newest step's levels on
that step's node set, cached with its criteria; equal to the offline windows under the same
condition as the centrality branch, a node set that does not change within the window).
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from featurizer.config import FASTMATH, P_DT
from featurizer.kernels_fuzzy import (
    clear_step,
    fuzzy_step,
    gamma_by_age,
    no_score,
    node_score,
    put_step,
    window_scratch,
)

SAME_LANE_DX = 1.5      # m, |lateral offset| below which a node ahead counts as in the same lane
MIN_GAP = 2.0           # m, floor of the centre-to-centre gap in the inverse time headway


@njit(cache=True, fastmath=FASTMATH)
def step_levels(x, present, out):
    """The three kinematic levels of every node at one step (see the module docstring).

    x (N, >= 4) float32 or float64 road frame (x, y [m], vx, vy [m/s], ...); present (N,) bool.
    Writes out (N, 3) float64: inverse time headway [1/s], speed above the other present nodes'
    mean [m/s], |lateral speed| [m/s]; 0 for absent nodes. Shared by the offline windows
    (:func:`kinematic_levels`) and the streaming path (``kernels_window``)."""
    n_nodes = x.shape[0]
    for i in range(n_nodes):
        if not present[i]:
            out[i, 0] = 0.0
            out[i, 1] = 0.0
            out[i, 2] = 0.0
            continue
        xi = np.float64(x[i, 0])
        yi = np.float64(x[i, 1])
        vxi = np.float64(x[i, 2])
        vyi = np.float64(x[i, 3])
        vi = math.sqrt(vxi * vxi + vyi * vyi)
        gap = 0.0
        found = False
        cnt = 0
        vsum = 0.0
        for j in range(n_nodes):
            if j == i or not present[j]:
                continue
            vxj = np.float64(x[j, 2])
            vyj = np.float64(x[j, 3])
            vsum += math.sqrt(vxj * vxj + vyj * vyj)
            cnt += 1
            dx = np.float64(x[j, 0]) - xi
            dy = np.float64(x[j, 1]) - yi
            if abs(dx) < SAME_LANE_DX and dy > 0.0 and (not found or dy < gap):
                gap = dy
                found = True
        out[i, 0] = vi / max(gap, MIN_GAP) if found else 0.0
        out[i, 1] = max(vi - vsum / cnt, 0.0) if cnt > 0 else 0.0
        out[i, 2] = abs(vxi)


@njit(cache=True, fastmath=FASTMATH)
def kinematic_levels(hist, mask, out):
    """The three kinematic levels of every node and step (see the module docstring).

    hist (T, N, 6) float32 road frame (x, y [m], vx, vy [m/s], ax, ay); mask (T, N) bool.
    Writes out (T, N, 3) float64: inverse time headway [1/s], speed above the other present
    nodes' mean [m/s], |lateral speed| [m/s]; 0 for absent nodes."""
    for t in range(hist.shape[0]):
        step_levels(hist[t], mask[t], out[t])


@njit(cache=True, fastmath=FASTMATH)
def kinematic_step_criteria(l0, l1, l2, q0, q1, q2, d1, p, out):
    """Kinematic BIE/BFE, normalisation, fuzzification, rules and z of one node at one step where
    it is present (node and target). l0..l2: the three levels at t; q0..q2: at t-1 (read only if
    d1: node and target present at t-1 too). Writes, as ``kernels_fuzzy.step_criteria``: out[0:3]
    BIE = |l| (level), out[3:6] BFE = |l - q| / dt (rate, 0 if not d1), out[6:9], out[9:12]
    normalised, out[12] z and out[13] atanh(min(z^q, 1)) (both 0 if not d1); out (>= 14,) float64."""
    inv_dt = 1.0 / p[P_DT]
    for k in range(3):
        if k == 0:
            a0, a1 = l0, q0
        elif k == 1:
            a0, a1 = l1, q1
        else:
            a0, a1 = l2, q2
        out[k] = abs(a0)
        out[3 + k] = abs(a0 - a1) * inv_dt if d1 else 0.0
    fuzzy_step(out, d1, p)


@njit(cache=True, fastmath=FASTMATH)
def kinematic_window_scores(lev, pres, p, bie, bfe, bie_n, bfe_n, zstep, score, valid, hinc, work):
    """Kinematic criteria, fuzzy inference and score for one target's window.

    lev (T, N, 3) float64 levels (:func:`kinematic_levels`); pres (T, N) bool (node present AND
    target present). Writes, as ``kernels_fuzzy.window_scores``: bie = |x_t| (level), bfe =
    |x_t - x_{t-1}| / dt (rate), bie_n, bfe_n (T, N, 3) float32; zstep (T, N); score (N,);
    valid (N,) bool; hinc (N, 3). work (8 * T + 12,) float64 scratch."""
    n_t = lev.shape[0]
    n_nodes = lev.shape[1]
    zb, azb, gb, gam, xb, xf, yb, yf, sc = window_scratch(work, n_t)
    gamma_by_age(n_t, p, gam)
    for i in range(n_nodes):
        m = 0
        ever = False
        for t in range(n_t):
            zstep[t, i] = 0.0
            if not pres[t, i]:
                clear_step(t, i, bie, bfe, bie_n, bfe_n)
                continue
            ever = True
            d1 = t >= 1 and pres[t - 1, i]
            tp = t - 1 if d1 else t
            kinematic_step_criteria(lev[t, i, 0], lev[t, i, 1], lev[t, i, 2], lev[tp, i, 0],
                                    lev[tp, i, 1], lev[tp, i, 2], d1, p, sc)
            put_step(sc, t, i, bie, bfe, bie_n, bfe_n)
            if d1:
                z = sc[12]
                zstep[t, i] = z
                zb[m] = z
                azb[m] = sc[13]
                gb[m] = gam[n_t - 1 - t]
                m += 1
        if not ever:                      # absent at every step: no score, incidence row zero
            no_score(score, valid, hinc, i)
            continue
        node_score(zb, azb, gb, m, p, xb, xf, yb, yf, score, valid, hinc, i)   # m == 0: s = 0 (low)
