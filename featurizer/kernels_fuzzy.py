"""njit kernels: behavior-aware criteria (BIE/BFE, eq. 14-15), normalisation, fuzzification
(Appendix D triangular sets), q-ROFS non-membership, the 9 Max-Min rules of Table 3, and the
q-ROFWEBM defuzzification (§4.2.4) -> aggressiveness score s and hyperedge incidence H.

Choices where the paper is ambiguous (reasons in docs/featurizer.md):

* BIE_t = |J_t - J_{t-1}| / dt (backward difference, causal: the newest step is defined, which
  the streaming path needs); BFE_t = |J_t - 2 J_{t-1} + J_{t-2}| / dt² (eq. 15's bracketed
  second derivative). Undefined where the node (or the target) is absent at any step used,
  and at steps 0 (BIE) and 0-1 (BFE): zero padded, with a ``defined`` mask.
* Normalisation: x̄_k = min(x_k / scale_k, 1) per criterion k ∈ {D, C, E} with calibrated scales.
  The fuzzy sets take one number per criterion type, so the three normalised components are
  reduced to one (mean by default, max optional).
* Fuzzy pairs: one per step at which BFE is defined (the node present at t, t-1, t-2); m = their
  count (<= T - 2 = 14). Padding steps are not observations and are not fuzzified.
* Inference: Max-Min over the q-ROF pairs (AND = <min μ, max ν>, OR = <max μ, min ν>), giving a
  q-ROF pair per output set (L, M, H) and step. The step's aggressiveness z_t is the centre of the
  output sets (Appendix D score sets' centroids) weighted by their memberships; its pair is
  <z, (1 - z^q)^(1/q)>.
* Defuzzification (q-ROFWEBM) aggregates the m step pairs over time, the BIE role (exponent o,
  weights w_i = γ_i/Σγ · w_BIE) and the BFE role (exponent h, weights w'_i = γ_i/Σγ · w_BFE)
  both taken by the step series (the paper feeds "Q_Agg" to the operator but writes its
  intermediate variables with μ_BIE, μ_BFE). s = μ of the aggregated pair.
  The printed u', u'' (and v', v'') apply the 1/(m(m-1)) average a second time after a', a''
  already did; with m = 14 that shrinks every score towards 0 (degenerate). Default: single
  averaging (the proper Einstein mean); ``literal`` = 1 reproduces the printed formula.
* m == 1: s = z of that step; m == 0: s = 0 and ``valid`` False.
* H: low if s < 0.3 (paper), medium if 0.3 <= s < 0.6, high if s >= 0.6 (the lower support
  bounds of the Appendix-D Medium and High score sets); absent nodes: row zero.
"""
from __future__ import annotations

import math

from numba import njit

from featurizer.config import (
    FASTMATH,
    P_BETA,
    P_BP_BFE,
    P_BP_BIE,
    P_DT,
    P_H,
    P_LITERAL,
    P_NORM_BFE,
    P_NORM_BIE,
    P_O,
    P_Q,
    P_REDUCE,
    P_S_HIGH,
    P_S_LOW,
    P_SCORE_C,
    P_WBFE,
    P_WBIE,
)


@njit(cache=True, fastmath=FASTMATH)
def membership3(x, p, off, out):
    """Appendix-D Low/Medium/High memberships of x ∈ [0, 1] (clipped) with the 5 breakpoints
    p[off:off+5] = (L_end, M_start, M_peak, M_end, H_start); writes out[0:3]."""
    x = max(x, 0.0)
    x = min(x, 1.0)
    l_end = p[off]
    m_s = p[off + 1]
    m_p = p[off + 2]
    m_e = p[off + 3]
    h_s = p[off + 4]
    out[0] = 1.0 - x / l_end if x < l_end else 0.0
    if m_s < x <= m_p:
        out[1] = (x - m_s) / (m_p - m_s)
    elif m_p < x <= m_e:
        out[1] = (m_e - x) / (m_e - m_p)
    else:
        out[1] = 0.0
    if x < h_s:
        out[2] = 0.0
    elif x < 1.0:
        out[2] = (x - h_s) / (1.0 - h_s)
    else:
        out[2] = 1.0


@njit(cache=True, fastmath=FASTMATH)
def nonmembership(mu, q):
    """q-ROFS non-membership ν = (1 - μ^q)^(1/q)."""
    v = 1.0 - mu ** q
    return v ** (1.0 / q) if v > 0.0 else 0.0


# Table 3: RULE_OUT[bie_level][bfe_level] -> output level (0 L, 1 M, 2 H)
@njit(cache=True, fastmath=FASTMATH)
def rule_out(a, b):
    if a == 2:
        return 2
    if a == 1:
        return 2 if b == 2 else 1
    return 1 if b == 2 else 0


@njit(cache=True, fastmath=FASTMATH)
def infer_rules_mu(mu_i, mu_f, mu_out):
    """Hot path of :func:`infer_rules`: memberships only (the non-memberships of the output are
    (1 - μ^q)^(1/q) of these, since ν is decreasing in μ; the tests check that)."""
    for c in range(3):
        mu_out[c] = 0.0
    for a in range(3):
        for b in range(3):
            c = rule_out(a, b)
            fire = min(mu_i[a], mu_f[b])
            mu_out[c] = max(mu_out[c], fire)


@njit(cache=True, fastmath=FASTMATH)
def infer_rules(mu_i, mu_f, q, mu_out, nu_out):
    """Max-Min inference of Table 3 on q-ROF pairs. mu_i, mu_f (3,) memberships of BIE / BFE in
    L, M, H; writes mu_out, nu_out (3,) for the output sets L, M, H."""
    for c in range(3):
        mu_out[c] = 0.0
        nu_out[c] = 1.0
    for a in range(3):
        nu_a = nonmembership(mu_i[a], q)
        for b in range(3):
            nu_b = nonmembership(mu_f[b], q)
            c = rule_out(a, b)
            fire_mu = min(mu_i[a], mu_f[b])
            fire_nu = max(nu_a, nu_b)
            mu_out[c] = max(mu_out[c], fire_mu)
            nu_out[c] = min(nu_out[c], fire_nu)


@njit(cache=True, fastmath=FASTMATH)
def _pow(a, e):
    """a ** e for a >= 0, with the common exponents 1, 2, 3 done by multiplication."""
    if e == 1.0:
        return a
    if e == 2.0:
        return a * a
    if e == 3.0:
        return a * a * a
    if a == 0.0:
        return 0.0 if e > 0.0 else 1.0
    return math.exp(e * math.log(a))


@njit(cache=True, fastmath=FASTMATH)
def _scalar_mult_mu(mq, lam):
    """Einstein scalar multiple on the q-th-power scale: ((1+m)^λ - (1-m)^λ) / ((1+m)^λ + (1-m)^λ)."""
    a = _pow(1.0 + mq, lam)
    b = _pow(1.0 - mq, lam)
    return (a - b) / (a + b)


@njit(cache=True, fastmath=FASTMATH)
def _power_mu(t, e):
    """Einstein power of a membership (q-th-power scale): 2 t^e / ((2 - t)^e + t^e)."""
    if e == 1.0:
        return t
    te = _pow(t, e)
    return 2.0 * te / (_pow(2.0 - t, e) + te)


@njit(cache=True, fastmath=FASTMATH)
def webm(z, tau, m, p, xb, xf, yb, yf):
    """q-ROFWEBM of the m step pairs <z_i, (1 - z_i^q)^(1/q)> with time-decay weights.

    z (>= m,) float64 in [0, 1]; tau (>= m,) float64 seconds t - t_i. Scratch xb, xf, yb, yf (>= m,).
    Returns (μ, ν) of the aggregate, both in [0, 1]."""
    q = p[P_Q]
    o = p[P_O]
    h = p[P_H]
    if m == 0:
        return 0.0, 1.0
    if m == 1:
        return z[0], nonmembership(z[0], q)
    beta = p[P_BETA]
    gsum = 0.0
    for i in range(m):
        gsum += math.exp(-beta * tau[i])
    for i in range(m):
        g = math.exp(-beta * tau[i]) / gsum
        # Einstein scalar multiple λ·<μ, ν> on the q-th-power scale: with A = (1 + μ^q)^λ and
        # B = (1 - μ^q)^λ, μ'^q = (A - B)/(A + B) = tanh(λ atanh μ^q) and, because ν^q = 1 - μ^q
        # for our pairs, ν'^q = 2 B / (A + B) = 1 - μ'^q (the tests check both against the
        # printed formulas).
        at = math.atanh(min(_pow(z[i], q), 1.0))
        tb = math.tanh(m * g * p[P_WBIE] * at)
        tf = math.tanh(m * g * p[P_WBFE] * at)
        xb[i] = _power_mu(tb, o)
        xf[i] = _power_mu(tf, h)
        gb = 1.0 - tb
        gf = 1.0 - tf
        yb[i] = gb if o == 1.0 else math.tanh(o * math.atanh(gb))   # Einstein power of a ν
        yf[i] = gf if h == 1.0 else math.tanh(h * math.atanh(gf))
    inv_n = 1.0 / (m * (m - 1))
    la = 0.0
    lb = 0.0
    lc = 0.0
    ld = 0.0
    for i in range(m):
        p1 = 1.0
        p2 = 1.0
        p3 = 1.0
        p4 = 1.0
        xi = xb[i]
        yi = yb[i]
        for j in range(m):
            if j == i:
                continue
            xj = xf[j]
            e = xi * xj / (1.0 + (1.0 - xi) * (1.0 - xj))
            p1 *= 1.0 + e
            p2 *= 1.0 - e
            yj = yf[j]
            fn = (yi + yj) / (1.0 + yi * yj)
            p3 *= fn
            p4 *= 2.0 - fn
        la += math.log(p1)
        lb += math.log(p2) if p2 > 0.0 else -math.inf
        lc += math.log(p3) if p3 > 0.0 else -math.inf
        ld += math.log(p4)
    a1 = math.exp(la * inv_n)
    a2 = math.exp(lb * inv_n)
    s = (a1 - a2) / (a1 + a2)
    b1 = math.exp(lc * inv_n)
    b2 = math.exp(ld * inv_n)
    g = 2.0 * b1 / (b1 + b2)
    if p[P_LITERAL] > 0.5:
        u1 = (1.0 + s) ** inv_n
        u2 = (1.0 - s) ** inv_n
        s = (u1 - u2) / (u1 + u2)
        v1 = g ** inv_n
        v2 = (2.0 - g) ** inv_n
        g = 2.0 * v1 / (v1 + v2)
    pw = 1.0 / (o + h)
    mu_q = _power_mu(s, pw) if s > 0.0 else 0.0
    nu_q = _scalar_mult_mu(g, pw)
    mu = _pow(mu_q, 1.0 / q)
    nu = _pow(nu_q, 1.0 / q)
    return min(mu, 1.0), min(nu, 1.0)


@njit(cache=True, fastmath=FASTMATH)
def step_aggressiveness(mu_out, p):
    """Centre of the output sets weighted by memberships: z = Σ μ_c c_c / Σ μ_c (0 if all zero)."""
    num = 0.0
    den = 0.0
    for c in range(3):
        num += mu_out[c] * p[P_SCORE_C + c]
        den += mu_out[c]
    return num / den if den > 0.0 else 0.0


@njit(cache=True, fastmath=FASTMATH)
def window_scores(cent, pres, p, bie, bfe, bie_n, bfe_n, zstep, score, valid, hinc, work):
    """Criteria, fuzzy inference and score for one target's window.

    cent (T, N, 3) float64 centralities; pres (T, N) bool (node present AND target present).
    Writes (float32 unless noted): bie, bfe, bie_n, bfe_n (T, N, 3); zstep (T, N) per-step
    aggressiveness z (0 where no fuzzy pair); score (N,) s ∈ [0, 1]; valid (N,) bool (m >= 1);
    hinc (N, 3) incidence [low, medium, high]. work (8 * T + 12,) float64 scratch.
    """
    n_t = cent.shape[0]
    n_nodes = cent.shape[1]
    dt = p[P_DT]
    use_max = p[P_REDUCE] > 0.5
    zb = work[0:n_t]
    taub = work[n_t:2 * n_t]
    xb = work[2 * n_t:3 * n_t]
    xf = work[3 * n_t:4 * n_t]
    yb = work[4 * n_t:5 * n_t]
    yf = work[5 * n_t:6 * n_t]
    mi = work[6 * n_t:6 * n_t + 3]
    mf = work[6 * n_t + 3:6 * n_t + 6]
    mo = work[6 * n_t + 6:6 * n_t + 9]
    inv_dt = 1.0 / dt
    inv_dt2 = inv_dt * inv_dt
    for i in range(n_nodes):
        ever = False
        for t in range(n_t):
            if pres[t, i]:
                ever = True
                break
        if not ever:                      # fast path: a node absent at every step
            for t in range(n_t):
                zstep[t, i] = 0.0
                for k in range(3):
                    bie[t, i, k] = 0.0
                    bfe[t, i, k] = 0.0
                    bie_n[t, i, k] = 0.0
                    bfe_n[t, i, k] = 0.0
            score[i] = 0.0
            valid[i] = False
            hinc[i, 0] = 0.0
            hinc[i, 1] = 0.0
            hinc[i, 2] = 0.0
            continue
        m = 0
        for t in range(n_t):
            d1 = t >= 1 and pres[t, i] and pres[t - 1, i]
            d2 = d1 and t >= 2 and pres[t - 2, i]
            zstep[t, i] = 0.0
            if not d1:
                for k in range(3):
                    bie[t, i, k] = 0.0
                    bfe[t, i, k] = 0.0
                    bie_n[t, i, k] = 0.0
                    bfe_n[t, i, k] = 0.0
                continue
            ri = 0.0
            rf = 0.0
            for k in range(3):
                vi = abs(cent[t, i, k] - cent[t - 1, i, k]) * inv_dt
                vf = abs(cent[t, i, k] - 2.0 * cent[t - 1, i, k] + cent[t - 2, i, k]) * inv_dt2 if d2 else 0.0
                ni = min(vi / p[P_NORM_BIE + k], 1.0)
                nf = min(vf / p[P_NORM_BFE + k], 1.0)
                bie[t, i, k] = vi
                bfe[t, i, k] = vf
                bie_n[t, i, k] = ni
                bfe_n[t, i, k] = nf
                if use_max:
                    ri = max(ri, ni)
                    rf = max(rf, nf)
                else:
                    ri += ni / 3.0
                    rf += nf / 3.0
            if d2:
                membership3(ri, p, P_BP_BIE, mi)
                membership3(rf, p, P_BP_BFE, mf)
                infer_rules_mu(mi, mf, mo)
                z = step_aggressiveness(mo, p)
                zstep[t, i] = z
                zb[m] = z
                taub[m] = (n_t - 1 - t) * dt
                m += 1
        mu, _nu = webm(zb, taub, m, p, xb, xf, yb, yf)
        score[i] = mu
        valid[i] = m >= 1
        hinc[i, 0] = 0.0
        hinc[i, 1] = 0.0
        hinc[i, 2] = 0.0
        if True:                          # present at some step (absent nodes took the fast path)
            if mu < p[P_S_LOW]:
                hinc[i, 0] = 1.0
            elif mu < p[P_S_HIGH]:
                hinc[i, 1] = 1.0
            else:
                hinc[i, 2] = 1.0
