"""Numba kernel of the robust TDoA + PDoA log-likelihood (private; see :mod:`xrloc_core.likelihood`).

For receiver i and a particle at p, with d_i = |p - x_i| (metres)::

    rt_i = rho_i - d_i - c delta_i                               TOA residual, metres (rho = c toa)
    rp_i = phase_i - k d_i - alpha_i - beta_i d_i**gamma_i       phase residual, radians (k = 2 pi / lambda)

The common transmit time and phase cancel in the pair differences. Over the n valid receivers the
exact Gaussian log-likelihood with the common offset profiled out is

    -sum_i (r_i - mean r)**2 / (2 s**2) = -(1/n) sum_{i<j} (r_i - r_j)**2 / s_pair**2,

so each pair term is ``q_ij = (r_i - r_j)**2 / s_pair**2`` (TOA) or ``2 (1 - cos(rp_i - rp_j)) / s_pair**2``
(phase, wrapped for free) and the robust version truncates each at ``cap``: max of a Gaussian and an
outlier floor, so one bad receiver costs at most about ``cap`` however wrong it is.

Layout: loops run over receivers or pairs outside and particles inside, so the inner loops are plain
streams that LLVM vectorises; ``_sincos`` is a branch-free polynomial for the same reason.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

TWO_PI = 2.0 * math.pi
INV_TWO_PI = 1.0 / TWO_PI

# Taylor coefficients of sin and cos on [-pi/2, pi/2] (half angles): truncation below 6e-8.
_S3, _S5, _S7, _S9, _S11 = -1 / 6, 1 / 120, -1 / 5040, 1 / 362880, -1 / 39916800
_C2, _C4, _C6, _C8, _C10, _C12 = -1 / 2, 1 / 24, -1 / 720, 1 / 40320, -1 / 3628800, 1 / 479001600

BIAS_BAND0_M = 0.05
"""Centre of the first distance band of the bias series; bands double up to 12.8 m."""
BIAS_BANDS = 9
BIAS_TERMS = 12
"""Binomial-series terms of (1 + u)**gamma for |u| <= 1/3: truncation below 2e-8 relative for
0.5 <= gamma <= 1.5 (below 1e-6 rad for any bias the released calibrations fit)."""
BIAS_TIGHT_U = 0.03
BIAS_TIGHT_TERMS = 6
"""Series of a cloud within +-3 % in range of one receiver: truncation below 1e-10 relative."""
BIAS_MIN_DISTANCE_M = BIAS_BAND0_M * 2.0 / 3.0
"""Below 3.3 cm from an antenna (inside its own near field) the distance bias is held constant."""

LP_SIZE = 4
"""Packed likelihood tunables: [1/s_tdoa_pair**2 (1/m**2), cap_t, 2/s_pdoa_pair**2 (1/rad**2), cap_p]."""


@njit(cache=True, nogil=True, fastmath=True, inline="always")
def _sincos(x):
    """(sin x, cos x) of any finite x, absolute error below 2e-7, no branches."""
    y = x - TWO_PI * np.floor(x * INV_TWO_PI + 0.5)  # y in [-pi, pi]
    h = 0.5 * y
    h2 = h * h
    s = h * (1.0 + h2 * (_S3 + h2 * (_S5 + h2 * (_S7 + h2 * (_S9 + h2 * _S11)))))
    c = 1.0 + h2 * (_C2 + h2 * (_C4 + h2 * (_C6 + h2 * (_C8 + h2 * (_C10 + h2 * _C12)))))
    return 2.0 * s * c, c * c - s * s  # double-angle formulas


RESIDUALS_WS_SIZE = BIAS_TERMS + 4 * BIAS_BANDS
"""Scratch of :func:`_residuals_ws`: the bias series' coefficients and its band tables."""


@njit(cache=True, nogil=True, fastmath=True)
def _residuals(px, py, n, tag_z, ants, kwave, alpha, beta, gamma, delta_m, rho, phase, work):
    """Fill work[0] with TOA residuals (m), work[1], work[2] with cos, sin of phase residuals.

    px, py (>= n,) metres; ants (R, 3); per-receiver arrays (R,); work (3, R, >= n).
    """
    ws = np.empty(RESIDUALS_WS_SIZE)
    _residuals_ws(px, py, n, tag_z, ants, kwave, alpha, beta, gamma, delta_m, rho, phase, work, ws)


@njit(cache=True, nogil=True, fastmath=True)
def _residuals_ws(px, py, n, tag_z, ants, kwave, alpha, beta, gamma, delta_m, rho, phase, work, ws):
    """:func:`_residuals` with caller-owned scratch ws (>= RESIDUALS_WS_SIZE,): a filter step
    calls it twice per blink, and allocations cost as much as a receiver's arithmetic."""
    nr = ants.shape[0]
    coef = ws[:BIAS_TERMS]
    inv_c = ws[BIAS_TERMS:BIAS_TERMS + BIAS_BANDS]
    bcg = ws[BIAS_TERMS + BIAS_BANDS:BIAS_TERMS + 2 * BIAS_BANDS]
    dbcg = ws[BIAS_TERMS + 2 * BIAS_BANDS:BIAS_TERMS + 3 * BIAS_BANDS]
    thr = ws[BIAS_TERMS + 3 * BIAS_BANDS:BIAS_TERMS + 4 * BIAS_BANDS]
    for i in range(nr):
        ax = ants[i, 0]
        ay = ants[i, 1]
        dz = tag_z - ants[i, 2]
        dz2 = dz * dz
        ri = rho[i] - delta_m[i]
        pi0 = phase[i] - alpha[i]
        bi = beta[i]
        gi = gamma[i]
        rt = work[0, i]
        cp = work[1, i]
        sp = work[2, i]
        if bi == 0.0 or gi == 1.0:
            kb = kwave + bi  # linear bias folds into the wavenumber
            for k in range(n):
                dx = px[k] - ax
                dy = py[k] - ay
                d = math.sqrt(dx * dx + dy * dy + dz2)
                rt[k] = ri - d
                s, c = _sincos(pi0 - kb * d)
                cp[k] = c
                sp[k] = s
        else:
            coef[0] = 1.0
            for m in range(1, BIAS_TERMS):
                coef[m] = coef[m - 1] * (gi - (m - 1)) / m
            # distances first (kept in rt); a tight cloud (converged filter) then needs one
            # reference distance d0 and BIAS_TIGHT_TERMS terms, since |d / d0 - 1| <= BIAS_TIGHT_U
            for k in range(n):
                dx = px[k] - ax
                dy = py[k] - ay
                rt[k] = math.sqrt(dx * dx + dy * dy + dz2)
            # the range of distances in a loop of its own: min / max in the loop above would keep
            # it scalar (2.5 ns against 0.9 ns per particle for both loops)
            dmin = 1e300
            dmax = 0.0
            for k in range(n):
                dmin = min(dmin, rt[k])
                dmax = max(dmax, rt[k])
            d0 = 0.5 * (dmin + dmax)
            if dmin >= BIAS_MIN_DISTANCE_M and dmax - d0 <= BIAS_TIGHT_U * d0:
                inv0 = 1.0 / d0
                g0 = bi * math.pow(d0, gi)
                # Horner over BIAS_TIGHT_TERMS = 6 coefficients held in registers (a loop over
                # coef reloads them for every particle: a third of this loop's time)
                c0, c1, c2, c3, c4, c5 = coef[0], coef[1], coef[2], coef[3], coef[4], coef[5]
                for k in range(n):
                    d = rt[k]
                    u = d * inv0 - 1.0
                    acc = ((((c5 * u + c4) * u + c3) * u + c2) * u + c1) * u + c0
                    rt[k] = ri - d
                    s, c = _sincos(pi0 - kwave * d - g0 * acc)
                    cp[k] = c
                    sp[k] = s
                continue
            # otherwise d**gamma as c_b**gamma * (1 + u)**gamma, u = d / c_b - 1 in [-1/3, 1/3] for
            # the band b of d (centres c_b doubling): a vectorisable polynomial, not exp(gamma log d)
            cb = BIAS_BAND0_M
            for m in range(BIAS_BANDS):
                inv_c[m] = 1.0 / cb
                bcg[m] = bi * math.pow(cb, gi)
                thr[m] = cb * (4.0 / 3.0)
                cb *= 2.0
            for m in range(BIAS_BANDS - 1):
                dbcg[m] = bcg[m + 1] - bcg[m]
            for k in range(n):
                d = rt[k]
                rt[k] = ri - d
                db = max(d, BIAS_MIN_DISTANCE_M)
                ic = inv_c[0]
                g = bcg[0]
                for m in range(BIAS_BANDS - 1):
                    # arithmetic selects keep the loop branch-free (vectorised)
                    sel = 1.0 if db > thr[m] else 0.0
                    ic *= 1.0 - 0.5 * sel
                    g += sel * dbcg[m]
                u = db * ic - 1.0
                acc = coef[BIAS_TERMS - 1]
                for m in range(BIAS_TERMS - 2, -1, -1):
                    acc = acc * u + coef[m]
                s, c = _sincos(pi0 - kwave * d - g * acc)
                cp[k] = c
                sp[k] = s


@njit(cache=True, nogil=True, fastmath=True)
def _pair_sum(n, vt, vp, lp, work, out):
    """out[:n] = robust log-likelihood from the residuals in ``work`` (see module docstring)."""
    nr = vt.shape[0]
    nt = 0.0
    npp = 0.0
    for i in range(nr):
        nt += vt[i]
        npp += vp[i]
    for k in range(n):
        out[k] = 0.0
    at = lp[0]
    ct = lp[1]
    ap = lp[2]
    cpp = lp[3]
    st = 1.0 / nt if nt >= 2.0 else 0.0
    sp = 1.0 / npp if npp >= 2.0 else 0.0
    for i in range(nr):
        for j in range(i + 1, nr):
            pt = st > 0.0 and vt[i] > 0.0 and vt[j] > 0.0
            pp = sp > 0.0 and vp[i] > 0.0 and vp[j] > 0.0
            # work indexed in place: six row views per pair cost their reference counting
            if pt and pp:
                # both terms of the pair in one pass over out (a third less memory traffic)
                for k in range(n):
                    e = work[0, i, k] - work[0, j, k]
                    q = (1.0 - work[1, i, k] * work[1, j, k] - work[2, i, k] * work[2, j, k]) * ap
                    out[k] -= st * min(e * e * at, ct) + sp * min(q, cpp)
            elif pt:
                for k in range(n):
                    e = work[0, i, k] - work[0, j, k]
                    out[k] -= st * min(e * e * at, ct)
            elif pp:
                for k in range(n):
                    q = (1.0 - work[1, i, k] * work[1, j, k] - work[2, i, k] * work[2, j, k]) * ap
                    out[k] -= sp * min(q, cpp)


@njit(cache=True, nogil=True, fastmath=True)
def _pair_sum_split(n, vt, vp, lp, work, out, out_t):
    """:func:`_pair_sum` that also keeps the TDoA part: out[:n] the log-likelihood, out_t[:n] its
    TDoA terms (the PDoA part is out - out_t). The filter's noise estimate needs both channels.

    The same loops as :func:`_pair_sum` on purpose: a flag inside them (one function for both)
    stops LLVM from vectorising them and costs the filter a third of its update time."""
    nr = vt.shape[0]
    nt = 0.0
    npp = 0.0
    for i in range(nr):
        nt += vt[i]
        npp += vp[i]
    for k in range(n):
        out[k] = 0.0
        out_t[k] = 0.0
    at = lp[0]
    ct = lp[1]
    ap = lp[2]
    cpp = lp[3]
    st = 1.0 / nt if nt >= 2.0 else 0.0
    sp = 1.0 / npp if npp >= 2.0 else 0.0
    for i in range(nr):
        for j in range(i + 1, nr):
            pt = st > 0.0 and vt[i] > 0.0 and vt[j] > 0.0
            pp = sp > 0.0 and vp[i] > 0.0 and vp[j] > 0.0
            if pt and pp:
                for k in range(n):
                    e = work[0, i, k] - work[0, j, k]
                    q = (1.0 - work[1, i, k] * work[1, j, k] - work[2, i, k] * work[2, j, k]) * ap
                    a = st * min(e * e * at, ct)
                    out_t[k] -= a
                    out[k] -= a + sp * min(q, cpp)
            elif pt:
                for k in range(n):
                    e = work[0, i, k] - work[0, j, k]
                    a = st * min(e * e * at, ct)
                    out_t[k] -= a
                    out[k] -= a
            elif pp:
                for k in range(n):
                    q = (1.0 - work[1, i, k] * work[1, j, k] - work[2, i, k] * work[2, j, k]) * ap
                    out[k] -= sp * min(q, cpp)


@njit(cache=True, nogil=True)
def _pack(toa, phase, c, rho, ph, vt, vp):
    """Kernel form of one blink: rho = c (toa - mean valid toa) m, ph = phase, vt/vp 1.0 where valid.

    toa, phase (R,) with NaN = missed. Returns (n_toa, n_phase), or (-1, -1) if a value is infinite.
    """
    nr = toa.shape[0]
    nt = 0
    npp = 0
    mean = 0.0
    for i in range(nr):
        if np.isinf(toa[i]) or np.isinf(phase[i]):
            return -1, -1
        if np.isfinite(toa[i]):
            nt += 1
            mean += toa[i]
    mean = mean / nt if nt > 0 else 0.0
    for i in range(nr):
        if np.isfinite(toa[i]):
            rho[i] = (toa[i] - mean) * c
            vt[i] = 1.0
        else:
            rho[i] = 0.0
            vt[i] = 0.0
        if np.isfinite(phase[i]):
            ph[i] = phase[i]
            vp[i] = 1.0
            npp += 1
        else:
            ph[i] = 0.0
            vp[i] = 0.0
    return nt, npp


@njit(cache=True, nogil=True)
def _loglik(px, py, n, tag_z, ants, kwave, alpha, beta, gamma, delta_m, rho, phase, vt, vp, lp,
            work, out):
    """Robust log-likelihood out[:n] of n particles (px, py) for one blink.

    rho (R,) metres and phase (R,) radians with any common offset (finite where vt / vp is 1.0);
    vt, vp (R,) 1.0 for a valid receiver else 0.0; lp (LP_SIZE,); work (3, R, >= n).
    """
    ws = np.empty(RESIDUALS_WS_SIZE)
    _loglik_ws(px, py, n, tag_z, ants, kwave, alpha, beta, gamma, delta_m, rho, phase, vt, vp, lp,
               work, out, ws)


@njit(cache=True, nogil=True)
def _loglik_ws(px, py, n, tag_z, ants, kwave, alpha, beta, gamma, delta_m, rho, phase, vt, vp, lp,
               work, out, ws):
    """:func:`_loglik` with caller-owned scratch ws (>= RESIDUALS_WS_SIZE,)."""
    _residuals_ws(px, py, n, tag_z, ants, kwave, alpha, beta, gamma, delta_m, rho, phase, work, ws)
    _pair_sum(n, vt, vp, lp, work, out)


@njit(cache=True, nogil=True)
def _loglik_split_ws(px, py, n, tag_z, ants, kwave, alpha, beta, gamma, delta_m, rho, phase, vt, vp, lp,
                     work, out, out_t, ws):
    """:func:`_loglik_ws` with the TDoA part in out_t (see :func:`_pair_sum_split`)."""
    _residuals_ws(px, py, n, tag_z, ants, kwave, alpha, beta, gamma, delta_m, rho, phase, work, ws)
    _pair_sum_split(n, vt, vp, lp, work, out, out_t)
