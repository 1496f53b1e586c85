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

import numpy as np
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
    p[off:off+5] = (L_end, M_start, M_peak, M_end, H_start); writes out[0:3] (array form of
    :func:`_memb3`, which holds the arithmetic)."""
    out[0], out[1], out[2] = _memb3(x, p, off)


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
def _tanh_pos(u):
    """tanh(u) for u >= 0 as 1 - 2 / (e^(2u) + 1): one exp, about half the cost of libm tanh.
    Absolute error <= 2e-16 (relative error grows as 1e-16 / u for tiny u; the q-ROFWEBM only
    uses it inside 1 ± x sums, where the absolute error is what counts)."""
    if u > 19.0:                          # tanh(19) = 1 - 6e-17: 1.0 in float64 (and no overflow)
        return 1.0
    return 1.0 - 2.0 / (math.exp(2.0 * u) + 1.0)


@njit(cache=True, fastmath=FASTMATH)
def _one_minus_tanh_pos(u):
    """1 - tanh(u) = 2 / (e^(2u) + 1) for u >= 0 (relative error ~1e-16, no cancellation)."""
    if u > 354.0:                         # e^(2u) overflows
        return 0.0
    return 2.0 / (math.exp(2.0 * u) + 1.0)


@njit(cache=True, fastmath=FASTMATH)
def _log_acc(r, lg, v):
    """Running product of v >= 0 in log form: returns (r', lg') with r' * exp(lg') = r * exp(lg) * v.
    Keeps r in (1e-200, 1e200) so the product never under/overflows (v == 0 gives lg = -inf);
    one log per ~100 factors instead of one per factor."""
    if 1e-100 < v < 1e100:
        r *= v
        if not (1e-200 < r < 1e200):
            lg += math.log(r)
            r = 1.0
    else:
        lg += math.log(v) if v > 0.0 else -math.inf
    return r, lg


@njit(cache=True, fastmath=FASTMATH)
def gamma_by_age(n_t, p, gam):
    """Unnormalised time-decay weights by age: gam[k] = exp(-β k dt), k = 0..n_t-1 (the newest
    step has age 0). gam (>= n_t,) float64."""
    beta = p[P_BETA]
    dt = p[P_DT]
    for k in range(n_t):
        gam[k] = math.exp(-beta * (k * dt))


@njit(cache=True, fastmath=FASTMATH)
def _pair_products(xi, cxi, yi, xf, yf, lo, hi):
    """Products over j in [lo, hi) of the q-ROFWEBM pair terms of step i (see :func:`webm_core`):
    (Π (D + N), Π (D - N), Π D, Π F, Π (2E - F), Π E) with N = x_i x_j, D = 1 + (1 - x_i)(1 - x_j),
    F = y_i + y_j, E = 1 + y_i y_j. A branch-free loop (vectorised by LLVM)."""
    a1 = 1.0
    a2 = 1.0
    dd = 1.0
    c3 = 1.0
    c4 = 1.0
    ee = 1.0
    for j in range(lo, hi):
        xj = xf[j]
        nn = xi * xj
        d = 1.0 + cxi * (1.0 - xj)
        a1 *= d + nn
        a2 *= d - nn
        dd *= d
        yj = yf[j]
        num = yi + yj
        den = 1.0 + yi * yj
        c3 *= num
        c4 *= 2.0 * den - num
        ee *= den
    return a1, a2, dd, c3, c4, ee


@njit(cache=True, fastmath=FASTMATH)
def _pair_products_o1(ui, v, lo, hi, skip):
    """o = h = 1 form of :func:`_pair_products`, with u = 1 - x_i, v_j = 1 - x_j (= the ν sides
    y): D + N = 2 - u - v + 2uv, D - N = F = u + v, D = E = 1 + uv, 2E - F = D + N. So the
    Einstein-product and Einstein-sum sides share their factors: 3 products instead of 6."""
    pa = 1.0
    pb = 1.0
    pd = 1.0
    for j in range(lo, hi):           # branch-free (the skipped j gets factor 1): vectorises
        vj = v[j]
        sm = ui + vj
        w = ui * vj
        keep = j != skip
        pa *= (2.0 - sm + 2.0 * w) if keep else 1.0
        pb *= sm if keep else 1.0
        pd *= (1.0 + w) if keep else 1.0
    return pa, pb, pd


@njit(cache=True, fastmath=FASTMATH)
def webm_core(z, az, gam, m, p, xb, xf, yb, yf, need_nu):
    """q-ROFWEBM of the m step pairs <z_i, (1 - z_i^q)^(1/q)> (see :func:`webm`), hot-path form.

    z (>= m,) float64 in [0, 1]; az (>= m,) float64 = atanh(min(z_i^q, 1)); gam (>= m,) float64
    unnormalised time-decay weights exp(-β (t - t_i)). Scratch xb, xf, yb, yf (>= m,).
    Returns (μ, ν); with need_nu False (the hot paths only use μ) the default-exponent branch
    skips ν and returns -1.0 in its place. Same operator as the printed equations (tested
    against them); the double product over the m(m-1) pairs is done without divisions per pair
    and with one log per ~100 factors.
    """
    q = p[P_Q]
    o = p[P_O]
    h = p[P_H]
    if m == 0:
        return 0.0, 1.0
    if m == 1:
        return z[0], nonmembership(z[0], q)
    gsum = 0.0
    for i in range(m):
        gsum += gam[i]
    cb = m * p[P_WBIE] / gsum
    cf = m * p[P_WBFE] / gsum
    inv_n = 1.0 / (m * (m - 1))
    if o == 1.0 and h == 1.0 and p[P_LITERAL] < 0.5:
        # default exponents: x = tanh(λ atanh z^q), y = 1 - x = 2 / (e^(2λ atanh z^q) + 1)
        # computed directly (no 1 - x cancellation), then 3 products per step (see
        # _pair_products_o1); the ν side of the aggregate is 1 - μ'^q (tested).
        for i in range(m):
            yb[i] = _one_minus_tanh_pos(cb * gam[i] * az[i])
            yf[i] = _one_minus_tanh_pos(cf * gam[i] * az[i])
        ra = 1.0
        rb = 1.0
        la = 0.0
        lb = 0.0
        for i in range(m):
            ui = yb[i]
            pa, pb, pd = _pair_products_o1(ui, yf, 0, m, i)
            ra, la = _log_acc(ra, la, pa / pd)
            rb, lb = _log_acc(rb, lb, pb / pd)
        la += math.log(ra)
        lb += math.log(rb) if rb > 0.0 else -math.inf
        a1 = math.exp(la * inv_n)
        a2 = math.exp(lb * inv_n)
        s = (a1 - a2) / (a1 + a2)
        # Einstein power 1/(o+h) = 1/2 of <s, 1 - s>: 2 √s / (√(2-s) + √s) (= _power_mu(s, 0.5))
        mu_q = 2.0 * math.sqrt(s) / (math.sqrt(2.0 - s) + math.sqrt(s)) if s > 0.0 else 0.0
        mu = min(_pow(mu_q, 1.0 / q), 1.0)
        if not need_nu:
            return mu, -1.0
        g = 2.0 * a2 / (a1 + a2)
        nu_q = _scalar_mult_mu(g, 0.5)
        return mu, min(_pow(nu_q, 1.0 / q), 1.0)
    for i in range(m):
        # Einstein scalar multiple λ·<μ, ν> on the q-th-power scale: with A = (1 + μ^q)^λ and
        # B = (1 - μ^q)^λ, μ'^q = (A - B)/(A + B) = tanh(λ atanh μ^q) and, because ν^q = 1 - μ^q
        # for our pairs, ν'^q = 2 B / (A + B) = 1 - μ'^q (the tests check both against the
        # printed formulas). λ = m w_i, w_i = γ_i/Σγ · w_BIE (BIE role) or · w_BFE (BFE role).
        tb = _tanh_pos(cb * gam[i] * az[i])
        tf = _tanh_pos(cf * gam[i] * az[i])
        xb[i] = _power_mu(tb, o)
        xf[i] = _power_mu(tf, h)
        gb = 1.0 - tb
        gf = 1.0 - tf
        yb[i] = gb if o == 1.0 else math.tanh(o * math.atanh(gb))   # Einstein power of a ν
        yf[i] = gf if h == 1.0 else math.tanh(h * math.atanh(gf))
    # Π_{i != j} over the pairs of: 1 + e, 1 - e with e = x_i x_j / D, D = 1 + (1-x_i)(1-x_j)
    # (Einstein product), and fn = (y_i + y_j) / E, 2 - fn, E = 1 + y_i y_j (Einstein sum):
    # per i the numerators and denominators are multiplied separately (no division per pair).
    r1 = 1.0
    r2 = 1.0
    r3 = 1.0
    r4 = 1.0
    la = 0.0
    lb = 0.0
    lc = 0.0
    ld = 0.0
    for i in range(m):
        xi = xb[i]
        cxi = 1.0 - xi
        yi = yb[i]
        a1, a2, dd, c3, c4, ee = _pair_products(xi, cxi, yi, xf, yf, 0, i)
        b1, b2, bd, b3, b4, be = _pair_products(xi, cxi, yi, xf, yf, i + 1, m)
        a1 *= b1
        a2 *= b2
        dd *= bd
        c3 *= b3
        c4 *= b4
        ee *= be
        r1, la = _log_acc(r1, la, a1 / dd)
        r2, lb = _log_acc(r2, lb, a2 / dd)
        r3, lc = _log_acc(r3, lc, c3 / ee)
        r4, ld = _log_acc(r4, ld, c4 / ee)
    la += math.log(r1)
    lb += math.log(r2)
    lc += math.log(r3)
    ld += math.log(r4)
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
def webm(z, tau, m, p, xb, xf, yb, yf):
    """q-ROFWEBM of the m step pairs <z_i, (1 - z_i^q)^(1/q)> with time-decay weights.

    z (>= m,) float64 in [0, 1]; tau (>= m,) float64 seconds t - t_i. Scratch xb, xf, yb, yf (>= m,).
    Returns (μ, ν) of the aggregate, both in [0, 1]. (Convenience form of :func:`webm_core`,
    which the hot paths call with precomputed atanh(z^q) and weights; this one allocates.)"""
    n = max(m, 1)
    az = np.empty(n, np.float64)
    gam = np.empty(n, np.float64)
    q = p[P_Q]
    beta = p[P_BETA]
    for i in range(m):
        az[i] = math.atanh(min(_pow(z[i], q), 1.0))
        gam[i] = math.exp(-beta * tau[i])
    return webm_core(z, az, gam, m, p, xb, xf, yb, yf, True)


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
def _memb3(x, p, off):
    """(μ_L, μ_M, μ_H) of x: the Appendix-D triangular sets (see :func:`membership3`)."""
    x = max(x, 0.0)
    x = min(x, 1.0)
    l_end = p[off]
    m_s = p[off + 1]
    m_p = p[off + 2]
    m_e = p[off + 3]
    h_s = p[off + 4]
    lo = 1.0 - x / l_end if x < l_end else 0.0
    if m_s < x <= m_p:
        md = (x - m_s) / (m_p - m_s)
    elif m_p < x <= m_e:
        md = (m_e - x) / (m_e - m_p)
    else:
        md = 0.0
    if x < h_s:
        hi = 0.0
    elif x < 1.0:
        hi = (x - h_s) / (1.0 - h_s)
    else:
        hi = 1.0
    return lo, md, hi


@njit(cache=True, fastmath=FASTMATH)
def step_z(ri, rf, p):
    """z of one step from the reduced normalised BIE ri and BFE rf: Appendix-D memberships, the
    Table-3 Max-Min rules (as :func:`infer_rules_mu`), centre of the output sets (as
    :func:`step_aggressiveness`). Scalars only (the hot path)."""
    il, im, ih = _memb3(ri, p, P_BP_BIE)
    fl, fm, fh = _memb3(rf, p, P_BP_BFE)
    # Table 3 (rule_out): L <- (L,L) (L,M); M <- (L,H) (M,L) (M,M); H <- (M,H) (H,*)
    o_l = max(min(il, fl), min(il, fm))
    o_m = max(max(min(il, fh), min(im, fl)), min(im, fm))
    o_h = max(max(min(im, fh), min(ih, fl)), max(min(ih, fm), min(ih, fh)))
    num = o_l * p[P_SCORE_C] + o_m * p[P_SCORE_C + 1] + o_h * p[P_SCORE_C + 2]
    den = o_l + o_m + o_h
    return num / den if den > 0.0 else 0.0


@njit(cache=True, fastmath=FASTMATH)
def step_criteria(j00, j01, j02, j10, j11, j12, j20, j21, j22, d2, p, out):
    """BIE/BFE, normalisation, fuzzification, rules and z of one node at one step where BIE is
    defined (node present at t and t-1). j0k, j1k, j2k: criterion k ∈ {D, C, E} at t, t-1, t-2
    (the t-2 values are read only if d2: BFE defined, node present at t-2 too).
    Writes out[0:3] BIE, out[3:6] BFE (0 if not d2), out[6:9], out[9:12] normalised, out[12] z
    and out[13] atanh(min(z^q, 1)) (both 0 if not d2); out (>= 14,) float64."""
    inv_dt = 1.0 / p[P_DT]
    inv_dt2 = inv_dt * inv_dt
    for k in range(3):
        if k == 0:
            a0, a1, a2 = j00, j10, j20
        elif k == 1:
            a0, a1, a2 = j01, j11, j21
        else:
            a0, a1, a2 = j02, j12, j22
        out[k] = abs(a0 - a1) * inv_dt
        out[3 + k] = abs(a0 - 2.0 * a1 + a2) * inv_dt2 if d2 else 0.0
    fuzzy_step(out, d2, p)


@njit(cache=True, fastmath=FASTMATH)
def fuzzy_step(out, pair, p):
    """The fuzzy part of one node's step, whatever the criteria: from the raw criteria out[0:3]
    (BIE role) and out[3:6] (BFE role) writes out[6:9], out[9:12] normalised (by the
    calibration's scales, capped at 1), and, if ``pair`` (both roles defined), out[12] z of the
    reduced pair (mean or max, ``P_REDUCE``) and out[13] atanh(min(z^q, 1)); else both 0."""
    use_max = p[P_REDUCE] > 0.5
    ri = 0.0
    rf = 0.0
    for k in range(3):
        ni = min(out[k] / p[P_NORM_BIE + k], 1.0)
        nf = min(out[3 + k] / p[P_NORM_BFE + k], 1.0)
        out[6 + k] = ni
        out[9 + k] = nf
        if use_max:
            ri = max(ri, ni)
            rf = max(rf, nf)
        else:
            ri += ni / 3.0
            rf += nf / 3.0
    out[12] = 0.0
    out[13] = 0.0
    if pair:
        z = step_z(ri, rf, p)
        out[12] = z
        out[13] = math.atanh(min(_pow(z, p[P_Q]), 1.0))


@njit(cache=True, fastmath=FASTMATH)
def hyperedge(mu, p, hinc, i):
    """Incidence row hinc[i] (hinc (N, 3)) of a present node with score mu: low/medium/high."""
    hinc[i, 0] = 0.0
    hinc[i, 1] = 0.0
    hinc[i, 2] = 0.0
    if mu < p[P_S_LOW]:
        hinc[i, 0] = 1.0
    elif mu < p[P_S_HIGH]:
        hinc[i, 1] = 1.0
    else:
        hinc[i, 2] = 1.0


@njit(cache=True, fastmath=FASTMATH)
def window_scratch(work, n_t):
    """Views of a window kernel's scratch ``work`` (8 * T + 12,) float64: the fuzzy-pair series
    zb, azb, gb (T,), the age weights gam (T,), webm_core's xb, xf, yb, yf (T,), and the step
    criteria scratch sc (14,), which overlaps xb.. (free outside webm_core)."""
    return (work[0:n_t], work[n_t:2 * n_t], work[2 * n_t:3 * n_t], work[3 * n_t:4 * n_t],
            work[4 * n_t:5 * n_t], work[5 * n_t:6 * n_t], work[6 * n_t:7 * n_t], work[7 * n_t:8 * n_t],
            work[4 * n_t:4 * n_t + 14])


@njit(cache=True, fastmath=FASTMATH)
def put_step(sc, t, i, bie, bfe, bie_n, bfe_n):
    """Write a step's criteria ``sc[0:12]`` (bie, bfe, bie_n, bfe_n) at step t of node i."""
    for k in range(3):
        bie[t, i, k] = sc[k]
        bfe[t, i, k] = sc[3 + k]
        bie_n[t, i, k] = sc[6 + k]
        bfe_n[t, i, k] = sc[9 + k]


@njit(cache=True, fastmath=FASTMATH)
def clear_step(t, i, bie, bfe, bie_n, bfe_n):
    """Zero the criteria at step t of node i (no step there)."""
    for k in range(3):
        bie[t, i, k] = 0.0
        bfe[t, i, k] = 0.0
        bie_n[t, i, k] = 0.0
        bfe_n[t, i, k] = 0.0


@njit(cache=True, fastmath=FASTMATH)
def node_score(zb, azb, gb, m, p, xb, xf, yb, yf, score, valid, hinc, i):
    """Score node i from its m fuzzy pairs (q-ROFWEBM; m == 0: s = 0, low), valid = m >= 1,
    and its hyperedge incidence row."""
    mu, _nu = webm_core(zb, azb, gb, m, p, xb, xf, yb, yf, False)
    score[i] = mu
    valid[i] = m >= 1
    hyperedge(mu, p, hinc, i)


@njit(cache=True, fastmath=FASTMATH)
def no_score(score, valid, hinc, i):
    """Node i absent at every step: no score, not valid, incidence row zero."""
    score[i] = 0.0
    valid[i] = False
    hinc[i, 0] = 0.0
    hinc[i, 1] = 0.0
    hinc[i, 2] = 0.0


@njit(cache=True, fastmath=FASTMATH)
def window_scores(cent, pres, p, bie, bfe, bie_n, bfe_n, zstep, score, valid, hinc, work):
    """Criteria, fuzzy inference and score for one target's window.

    cent (T, N, 3) float64 centralities; pres (T, N) bool (node present AND target present).
    Writes (float32 unless noted): bie, bfe, bie_n, bfe_n (T, N, 3); zstep (T, N) per-step
    aggressiveness z (0 where no fuzzy pair); score (N,) s ∈ [0, 1]; valid (N,) bool (m >= 1);
    hinc (N, 3) incidence [low, medium, high]. work (8 * T + 12,) float64 scratch (T >= 3).
    """
    n_t = cent.shape[0]
    n_nodes = cent.shape[1]
    zb, azb, gb, gam, xb, xf, yb, yf, sc = window_scratch(work, n_t)
    gamma_by_age(n_t, p, gam)
    for i in range(n_nodes):
        ever = False
        for t in range(n_t):
            if pres[t, i]:
                ever = True
                break
        if not ever:                      # fast path: a node absent at every step
            for t in range(n_t):
                zstep[t, i] = 0.0
                clear_step(t, i, bie, bfe, bie_n, bfe_n)
            no_score(score, valid, hinc, i)
            continue
        m = 0
        for t in range(n_t):
            d1 = t >= 1 and pres[t, i] and pres[t - 1, i]
            d2 = d1 and t >= 2 and pres[t - 2, i]
            zstep[t, i] = 0.0
            if not d1:
                clear_step(t, i, bie, bfe, bie_n, bfe_n)
                continue
            t2 = t - 2 if t >= 2 else t
            step_criteria(cent[t, i, 0], cent[t, i, 1], cent[t, i, 2],
                          cent[t - 1, i, 0], cent[t - 1, i, 1], cent[t - 1, i, 2],
                          cent[t2, i, 0], cent[t2, i, 1], cent[t2, i, 2], d2, p, sc)
            put_step(sc, t, i, bie, bfe, bie_n, bfe_n)
            if d2:
                zstep[t, i] = sc[12]
                zb[m] = sc[12]
                azb[m] = sc[13]
                gb[m] = gam[n_t - 1 - t]
                m += 1
        node_score(zb, azb, gb, m, p, xb, xf, yb, yf, score, valid, hinc, i)
