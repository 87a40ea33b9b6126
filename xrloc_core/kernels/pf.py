"""Numba kernels of the per-tag particle filter (private; see :mod:`xrloc_core.filter`).

State per particle: position (px, py) in metres, velocity (vx, vy) in m/s, motion regime mo
(1.0 moving, 0.0 standing still) and log-weight logw.
Random draws come from the filter's own xoshiro256** state ``rs`` (:mod:`.rng`), passed in, so a
kernel is a pure function of its inputs (reproducible, and comparable with the numpy reference
draw for draw).

Packed tunables ``fp`` (float64, FP_SIZE), results ``st`` (float64, ST_SIZE) and the filter's
bookkeeping ``bk`` use the index constants below. :func:`_pf_update` is a whole converged blink
in one call (few arguments, no allocation); :func:`_pf_step` is its weighting core, also called
by the filter's general path.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, types

from ..constants import C_M_S
from .likelihood import LP_SIZE, RESIDUALS_WS_SIZE, _loglik_ws, _pack, _residuals_ws
from .rng import _fill_normal, _fill_normal_into, _fill_uniform

(FP_SIGMA_A, FP_SIGMA_A_MAN, FP_P_MAN, FP_V_MAX, FP_XMIN, FP_XMAX, FP_YMIN, FP_YMAX, FP_ESS_FRAC,
 FP_TEMPER_FRAC, FP_KLD_BIN, FP_KLD_EPS, FP_KLD_Z, FP_N_MIN, FP_N_MAX, FP_ROUGH, FP_BETA_MIN,
 FP_P_STOP, FP_P_START,
 # the blink-level decisions of :func:`_pf_update` (FilterParams of the same names)
 FP_MIN_RX, FP_GAP_GROW, FP_GAP_RESEED, FP_LATE_TOL, FP_N_LIMIT, FP_TRACK_SIGMA, FP_TRACK_AFTER,
 FP_DIV_COST, FP_DIV_BLINKS, FP_DIV_FAST_COST, FP_DIV_FAST_BLINKS, FP_CONVERGE_MAX,
 # the model's scalars (ModelArrays.kwave, tag_z), then the likelihood's tunables (LP_SIZE)
 FP_KWAVE, FP_TAG_Z, FP_LP) = range(34)
FP_SIZE = FP_LP + LP_SIZE

(ST_X, ST_Y, ST_VX, ST_VY, ST_CXX, ST_CXY, ST_CYY, ST_CVXX, ST_CVYY, ST_ESS, ST_LL_BEST, ST_BETA,
 ST_N, ST_RESAMPLED, ST_BINS, ST_COST, ST_SIGMA) = range(17)
ST_SIZE = 17

# Bookkeeping of a filter between blinks, after the results st in one array ``bk`` (float64):
# last blink time (NaN before the first), particle count, blinks since the (re-)seed, blinks with
# a loose cloud, lost flag, last misfit, state (index into measurement.STATES), the two
# divergence windows as rings of 0/1 flags with running sums, lengths and oldest positions, and
# last the packed blink (4, R): rho, phase, vt, vp (see likelihood._pack).
(BK_T_LAST, BK_N, BK_SINCE_SEED, BK_LOOSE, BK_LOST, BK_COST, BK_STATE, BK_N_SLOW, BK_N_FAST,
 BK_LEN_SLOW, BK_LEN_FAST, BK_HEAD_SLOW, BK_HEAD_FAST) = range(ST_SIZE, ST_SIZE + 13)
BK_RING = ST_SIZE + 13
"""Slow window's flags at BK_RING .. + divergence_blinks, the fast window's after them."""

STATE_CONVERGING, STATE_TRACKING, STATE_LOST = 0, 1, 2
"""Indices of measurement.STATES."""
UPDATE_SLOW = -1
"""_pf_update changed nothing: the caller runs the general path (first blink, gap, predict-only,
resize, bad input)."""
UPDATE_RESEED, UPDATE_RESEED_KEEP = 3, 4
"""_pf_update fused the blink and found the filter stuck (re-seed) or diverged (re-seed keeping
the old cloud): the caller re-seeds."""


def bk_size(fp: np.ndarray, nr: int) -> int:
    """Length of the bookkeeping array for the tunables fp and nr receivers."""
    return BK_RING + int(fp[FP_DIV_BLINKS]) + int(fp[FP_DIV_FAST_BLINKS]) + 4 * nr


def scratch_size(nr: int, cap: int) -> int:
    """Length of the scratch buffer of :func:`_pf_step` for cap particles (see :func:`_views`)."""
    return (22 + 3 * nr) * cap + 2 + RESIDUALS_WS_SIZE


def model_size(nr: int) -> int:
    """Length of the packed model of :func:`_pf_update` for nr receivers."""
    return FP_SIZE + 7 * nr


@njit(cache=True, nogil=True)
def _scratch_cap(fs, nr):
    """The particle capacity of the scratch buffer fs, or -1 if it has no valid length."""
    c = (fs.shape[0] - 2 - RESIDUALS_WS_SIZE) // (22 + 3 * nr)
    return c if c >= 0 and fs.shape[0] == (22 + 3 * nr) * c + 2 + RESIDUALS_WS_SIZE else -1


@njit(cache=True, nogil=True)
def _views(fs, nr):
    """The kernels' work arrays as views of one float64 scratch buffer for cap particles
    (:func:`scratch_size`): ll (cap,), w (cap,), tmp (5, cap), z (8 cap,), u (2 cap + 2,),
    ws (RESIDUALS_WS_SIZE,), work (3, nr, cap), then int64 idx (cap,) and table (4 cap,)."""
    c = _scratch_cap(fs, nr)
    o = 17 * c + 2
    o2 = o + RESIDUALS_WS_SIZE + 3 * nr * c
    fi = fs[o2:o2 + 5 * c].view(np.int64)
    return (fs[:c], fs[c:2 * c], fs[2 * c:7 * c].reshape((5, c)), fs[7 * c:15 * c], fs[15 * c:o],
            fs[o:o + RESIDUALS_WS_SIZE], fs[o + RESIDUALS_WS_SIZE:o2].reshape((3, nr, c)),
            fi[:c], fi[c:5 * c])

TEMPER_STEPS = 7
"""Bisection steps on log(beta): resolution (1/beta_min)**(2**-7), 7 % for beta_min = 1e-4 (the
exponent only has to keep enough particles alive; each step costs n exponentials)."""


@njit(cache=True, nogil=True)
def _seed(px, py, vx, vy, mo, logw, n, rs, x0, x1, y0, y1, sigma_v, z, u):
    """n particles uniform over the box [x0, x1] x [y0, y1], equal weights; every other particle
    moving with velocity N(0, sigma_v**2), the rest standing still.

    Draws 2n uniforms then 2n normals from rs; z, u (>= 2n) scratch.
    """
    _fill_uniform(rs, u, 2 * n)
    _fill_normal(rs, z, 2 * n)
    lw = -math.log(n)
    for k in range(n):
        px[k] = x0 + u[2 * k] * (x1 - x0)
        py[k] = y0 + u[2 * k + 1] * (y1 - y0)
        m = float(k % 2)
        mo[k] = m
        vx[k] = m * sigma_v * z[2 * k]
        vy[k] = m * sigma_v * z[2 * k + 1]
        logw[k] = lw


@njit(cache=True, nogil=True, fastmath=True)
def _predict(px, py, vx, vy, mo, n, dt, za, um, fp):
    """Jump-Markov motion: a moving particle follows constant velocity with white acceleration
    noise (calm, or manoeuvre with probability p_man) and stops with probability p_stop; a standing
    particle stays put exactly and starts (with a manoeuvre kick) with probability p_start.

    za (>= 2n,) standard normals, um (>= n,) uniforms; positions kept inside the room box,
    speeds capped at v_max.
    """
    sa = fp[FP_SIGMA_A]
    sm = fp[FP_SIGMA_A_MAN]
    pm = fp[FP_P_MAN]
    ps = fp[FP_P_STOP]
    pg = fp[FP_P_START]
    vmax = fp[FP_V_MAX]
    x0 = fp[FP_XMIN]
    x1 = fp[FP_XMAX]
    y0 = fp[FP_YMIN]
    y1 = fp[FP_YMAX]
    h = 0.5 * dt * dt
    # branch-free (0/1 arithmetic and selects): random regimes would defeat branch prediction
    for k in range(n):
        r = um[k]
        m = mo[k]
        stop = m * (1.0 if r < ps else 0.0)
        start = (1.0 - m) * (1.0 if r < pg else 0.0)
        act = m - stop + start                                  # moves during this step
        man = (m - stop) * (1.0 if r < ps + pm else 0.0) + start
        s = sa + man * (sm - sa)
        ax = s * za[2 * k]
        ay = s * za[2 * k + 1]
        x = px[k] + act * (vx[k] * dt + h * ax)                 # x' = x + v dt + a dt^2 / 2
        y = py[k] + act * (vy[k] * dt + h * ay)
        u = act * (vx[k] + ax * dt)                             # v' = v + a dt (0 when standing)
        v = act * (vy[k] + ay * dt)
        sp = math.sqrt(u * u + v * v)
        c = vmax / sp if sp > vmax else 1.0
        u *= c
        v *= c
        # walls stop the tag: clamp the position and drop the velocity into the wall
        u = max(u, 0.0) if x < x0 else (min(u, 0.0) if x > x1 else u)
        v = max(v, 0.0) if y < y0 else (min(v, 0.0) if y > y1 else v)
        px[k] = min(max(x, x0), x1)
        py[k] = min(max(y, y0), y1)
        vx[k] = u
        vy[k] = v
        mo[k] = act


LOG_FLOOR = -1e300
"""Start of running maxima of log-weights (fastmath kernels assume no infinities)."""

TEMPER_SAMPLE = 1024
"""The tempering search estimates the ESS share from at most ~1024 particles (a regular stride):
plenty for a fraction, and the first blink's 4500 particles cost a quarter of the exponentials."""


@njit(cache=True, nogil=True, fastmath=True)
def _ess(logw, ll, n, beta, w, stride):
    """ESS of weights exp(logw + beta ll), estimated from every stride-th of n particles and
    scaled to n; w (>= n,) scratch."""
    m = LOG_FLOOR
    for k in range(0, n, stride):
        a = logw[k] + beta * ll[k]
        w[k] = a
        m = max(m, a)
    s = 0.0
    s2 = 0.0
    for k in range(0, n, stride):
        e = math.exp(w[k] - m)
        s += e
        s2 += e * e
    return s * s / s2 * n / ((n + stride - 1) // stride)


@njit(cache=True, nogil=True)
def _temper(logw, ll, n, fp, w):
    """Largest beta in [beta_min, 1) whose ESS stays above temper_frac * n (the caller has found
    that beta = 1 does not)."""
    target = fp[FP_TEMPER_FRAC] * n
    stride = max(1, n // TEMPER_SAMPLE)
    lo = math.log(fp[FP_BETA_MIN])
    hi = 0.0
    if _ess(logw, ll, n, math.exp(lo), w, stride) < target:
        return math.exp(lo)
    for _ in range(TEMPER_STEPS):
        mid = 0.5 * (lo + hi)
        if _ess(logw, ll, n, math.exp(mid), w, stride) >= target:
            lo = mid
        else:
            hi = mid
    return math.exp(lo)


@njit(cache=True, nogil=True, fastmath=True)
def _normalise_and_moments(px, py, vx, vy, logw, ll, n, beta, w, st, fp):
    """logw += beta ll, normalised with log-sum-exp; w = weights; weighted moments into st.

    With beta = 1 and an ESS below temper_frac * n nothing is changed and False returned (the
    caller tempers and calls again with beta < 1); otherwise True.
    """
    m = LOG_FLOOR
    best = LOG_FLOOR
    for k in range(n):
        a = logw[k] + beta * ll[k]
        w[k] = a
        m = max(m, a)
        best = max(best, ll[k])
    s = 0.0
    s2 = 0.0
    for k in range(n):
        e = math.exp(w[k] - m)
        w[k] = e
        s += e
        s2 += e * e
    if beta == 1.0 and s * s / s2 < fp[FP_TEMPER_FRAC] * n:
        return False
    lse = m + math.log(s)
    inv = 1.0 / s
    mx = 0.0
    my = 0.0
    mvx = 0.0
    mvy = 0.0
    s2 = 0.0
    for k in range(n):
        logw[k] += beta * ll[k] - lse
        wk = w[k] * inv
        w[k] = wk
        s2 += wk * wk
        mx += wk * px[k]
        my += wk * py[k]
        mvx += wk * vx[k]
        mvy += wk * vy[k]
    cxx = 0.0
    cxy = 0.0
    cyy = 0.0
    cvx = 0.0
    cvy = 0.0
    for k in range(n):
        wk = w[k]
        dx = px[k] - mx
        dy = py[k] - my
        cxx += wk * dx * dx
        cxy += wk * dx * dy
        cyy += wk * dy * dy
        du = vx[k] - mvx
        dv = vy[k] - mvy
        cvx += wk * du * du
        cvy += wk * dv * dv
    st[ST_X] = mx
    st[ST_Y] = my
    st[ST_VX] = mvx
    st[ST_VY] = mvy
    st[ST_CXX] = cxx
    st[ST_CXY] = cxy
    st[ST_CYY] = cyy
    st[ST_CVXX] = cvx
    st[ST_CVYY] = cvy
    st[ST_ESS] = 1.0 / s2
    st[ST_LL_BEST] = best
    st[ST_BETA] = beta
    # largest position sigma: square root of the covariance's larger eigenvalue
    st[ST_SIGMA] = math.sqrt(max(0.5 * (cxx + cyy) + math.sqrt(0.25 * (cxx - cyy) ** 2 + cxy * cxy), 0.0))
    return True


@njit(cache=True, nogil=True)
def _systematic(w, n, n_out, u, idx):
    """Systematic resampling: idx[:n_out] from normalised weights w[:n] and one uniform u in [0, 1)."""
    c = w[0]
    j = 0
    step = 1.0 / n_out
    for i in range(n_out):
        target = (i + u) * step
        while c < target and j < n - 1:  # j < n - 1 is the cumsum[-1] = 1.0 clamp against round-off
            j += 1
            c += w[j]
        idx[i] = j


@njit(cache=True, nogil=True)
def _occupied_bins(px, py, n, bin_m, table):
    """Number of distinct (x, y) cells of side bin_m among n particles (open-addressing hash set).

    table (int64, power-of-two size >= 2n) is scratch.
    """
    size = 1
    while size < 2 * n:
        size *= 2
    mask = size - 1
    empty = np.iinfo(np.int64).min
    for i in range(size):
        table[i] = empty
    inv = 1.0 / bin_m
    k = 0
    for i in range(n):
        ix = np.int64(math.floor(px[i] * inv))
        iy = np.int64(math.floor(py[i] * inv))
        key = ix * 1_000_003 + iy
        h = (key * np.int64(-7046029254386353131)) >> 17  # multiplicative hash (golden ratio)
        slot = h & mask
        while table[slot] != empty and table[slot] != key:
            slot = (slot + 1) & mask
        if table[slot] == empty:
            table[slot] = key
            k += 1
    return k


@njit(cache=True, nogil=True)
def _kld_count(k, eps, z):
    """KLD-sampling bound (Fox 2003): particles for KL error eps with quantile z, k occupied bins."""
    if k < 2:
        return 1.0
    a = 2.0 / (9.0 * (k - 1))
    b = 1.0 - a + math.sqrt(a) * z
    return (k - 1) / (2.0 * eps) * b * b * b


@njit(cache=True, nogil=True)
def _resample(px, py, vx, vy, mo, logw, n, w, u1, u2, fp, idx, tmp, table, st):
    """Resample n particles with weights w, then resize to the KLD count; returns the new count.

    tmp (5, >= n_max), idx (int64, >= n_max), table (int64, >= 4 n_max) are scratch.
    """
    _systematic(w, n, n, u1, idx)
    for i in range(n):
        j = idx[i]
        tmp[0, i] = px[j]
        tmp[1, i] = py[j]
        tmp[2, i] = vx[j]
        tmp[3, i] = vy[j]
        tmp[4, i] = mo[j]
    k = _occupied_bins(tmp[0], tmp[1], n, fp[FP_KLD_BIN], table)
    n_new = int(math.ceil(_kld_count(k, fp[FP_KLD_EPS], fp[FP_KLD_Z])))
    n_new = min(max(n_new, int(fp[FP_N_MIN])), int(fp[FP_N_MAX]))
    # the resampled set has equal weights and random order, so a regular stride resizes it
    lw = -math.log(n_new)
    for i in range(n_new):
        j = min(int((i + u2) * n / n_new), n - 1)
        px[i] = tmp[0, j]
        py[i] = tmp[1, j]
        vx[i] = tmp[2, j]
        vy[i] = tmp[3, j]
        mo[i] = tmp[4, j]
        logw[i] = lw
    st[ST_N] = n_new
    st[ST_BINS] = k
    st[ST_RESAMPLED] = 1.0
    return n_new


@njit(cache=True, nogil=True, fastmath=True)
def _roughen(px, py, vx, vy, mo, n, zr, st, fp):
    """Regularisation after resampling with Liu-West shrinkage: x' = a x + (1 - a) mean + h L z,
    a = sqrt(1 - h**2), L the Cholesky factor of the position covariance in st (sigma_v for the
    velocities of moving particles), h = rough * n**(-1/6) (Silverman, d = 2). The jitter fights
    impoverishment and the shrinkage keeps the cloud's mean and covariance, so repeated resampling
    does not inflate it. Standing particles keep a zero velocity.

    zr (>= 8n,) uniforms: each jitter is sqrt(6) (u1 + u2 - 1), a triangular kernel of unit
    variance (compact like the optimal Epanechnikov kernel, and a third of the cost of normals).
    """
    h = min(fp[FP_ROUGH] * n ** (-1.0 / 6.0), 0.9)
    a = math.sqrt(1.0 - h * h)
    mx = (1.0 - a) * st[ST_X]
    my = (1.0 - a) * st[ST_Y]
    mu = (1.0 - a) * st[ST_VX]
    mv = (1.0 - a) * st[ST_VY]
    cxx = st[ST_CXX] + 1e-12
    cxy = st[ST_CXY]
    cyy = st[ST_CYY] + 1e-12
    l11 = math.sqrt(cxx)
    l21 = cxy / l11
    l22 = math.sqrt(max(cyy - l21 * l21, 1e-12))
    svx = h * math.sqrt(st[ST_CVXX])
    svy = h * math.sqrt(st[ST_CVYY])
    j11 = h * l11
    j21 = h * l21
    j22 = h * l22
    r6 = math.sqrt(6.0)
    for k in range(n):
        z1 = r6 * (zr[8 * k] + zr[8 * k + 1] - 1.0)
        z2 = r6 * (zr[8 * k + 2] + zr[8 * k + 3] - 1.0)
        z3 = r6 * (zr[8 * k + 4] + zr[8 * k + 5] - 1.0)
        z4 = r6 * (zr[8 * k + 6] + zr[8 * k + 7] - 1.0)
        px[k] = a * px[k] + mx + j11 * z1
        py[k] = a * py[k] + my + j21 * z1 + j22 * z2
        m = mo[k]
        vx[k] = m * (a * vx[k] + mu + svx * z3)
        vy[k] = m * (a * vy[k] + mv + svy * z4)


@njit(cache=True, nogil=True)
def _misfit(x, y, tag_z, ants, kwave, alpha, beta, gamma, delta_m, rho, phase, vt, vp, lp):
    """-2 log L per degree of freedom of the position (x, y), leaving out its worst receiver.

    The divergence detector watches this for the best particle: one NLOS receiver (all its pairs
    at the cap) does not raise it, a wrong peak (every receiver somewhat off) does.
    """
    nr = ants.shape[0]
    return _misfit_ws(x, y, tag_z, ants, kwave, alpha, beta, gamma, delta_m, rho, phase, vt, vp, lp,
                      np.empty((3, nr, 1)), np.empty((4, max(nr, 1))), np.empty(RESIDUALS_WS_SIZE))


@njit(cache=True, nogil=True)
def _misfit_ws(x, y, tag_z, ants, kwave, alpha, beta, gamma, delta_m, rho, phase, vt, vp, lp,
               work, tmp, ws):
    """:func:`_misfit` with caller-owned scratch: work (3, R, >= 1), tmp (>= 4, >= R), ws."""
    px = tmp[0]
    py = tmp[1]
    px[0] = x
    py[0] = y
    _residuals_ws(px, py, 1, tag_z, ants, kwave, alpha, beta, gamma, delta_m, rho, phase, work, ws)
    return _misfit_at(work, 0, vt, vp, lp, tmp)


@njit(cache=True, nogil=True)
def _misfit_at(work, k, vt, vp, lp, tmp):
    """The misfit of particle k from the residuals work (3, R, > k) of :func:`_residuals_ws`;
    tmp (>= 4, >= R) scratch. A filter step takes them from its likelihood pass."""
    nr = vt.shape[0]
    st_ = tmp[2]
    sp_ = tmp[3]
    for i in range(nr):
        st_[i] = 0.0
        sp_[i] = 0.0
    nt = 0.0
    npp = 0.0
    for i in range(nr):
        nt += vt[i]
        npp += vp[i]
    tt = 0.0
    tp = 0.0
    for i in range(nr):
        for j in range(i + 1, nr):
            if vt[i] > 0.0 and vt[j] > 0.0:
                e = work[0, i, k] - work[0, j, k]
                q = min(e * e * lp[0], lp[1])
                tt += q
                st_[i] += q
                st_[j] += q
            if vp[i] > 0.0 and vp[j] > 0.0:
                q = min((1.0 - work[1, i, k] * work[1, j, k] - work[2, i, k] * work[2, j, k]) * lp[2],
                        lp[3])
                tp += q
                sp_[i] += q
                sp_[j] += q
    dof = max(nt - 1.0, 0.0) + max(npp - 1.0, 0.0)
    full = 2.0 * ((tt / nt if nt >= 2.0 else 0.0) + (tp / npp if npp >= 2.0 else 0.0))
    best = full / max(dof, 1.0)
    for i in range(nr):
        mt = nt - vt[i]
        mp = npp - vp[i]
        d = max(mt - 1.0, 0.0) + max(mp - 1.0, 0.0)
        if d < 3.0 or (mt < 3.0 and vt[i] > 0.0) or (mp < 3.0 and vp[i] > 0.0):
            continue  # too few receivers left to judge the fit
        c = 2.0 * (((tt - st_[i]) / mt if mt >= 2.0 else 0.0) + ((tp - sp_[i]) / mp if mp >= 2.0 else 0.0))
        best = min(best, c / d)
    return best


@njit(cache=True, nogil=True)
def _pf_step(px, py, vx, vy, mo, logw, rs, fp,
             tag_z, ants, kwave, alpha, beta, gamma, delta_m, rho, phase, vt, vp, lp,
             fs, st, n, dt):
    """One blink: predict by dt (skipped when dt <= 0), weight with the tempered likelihood,
    moments into st, and when the ESS falls below ess_frac * n: resample, resize (KLD), roughen.

    The per-blink scalars n (particles) and dt (s) come last, so a caller can keep the rest of
    the arguments in one tuple. Returns the new particle count. rs (4,) uint64 generator state;
    draws, in this order: 2n normals and n uniforms (predict, only when dt > 0), 2 uniforms
    (resampler) and 8 n_new uniforms (roughening), only when resampling. fs: scratch buffer
    (:func:`scratch_size`) for at least n_max particles.
    """
    ll, w, tmp, z, u, ws, work, idx, table = _views(fs, ants.shape[0])
    st[ST_RESAMPLED] = 0.0
    st[ST_N] = n
    st[ST_BINS] = 0.0
    if dt > 0.0:
        _fill_normal_into(rs, z, 2 * n)
        _fill_uniform(rs, u, n)
        _predict(px, py, vx, vy, mo, n, dt, z, u, fp)
    _loglik_ws(px, py, n, tag_z, ants, kwave, alpha, beta, gamma, delta_m, rho, phase, vt, vp, lp,
               work, ll, ws)
    if not _normalise_and_moments(px, py, vx, vy, logw, ll, n, 1.0, w, st, fp):
        _normalise_and_moments(px, py, vx, vy, logw, ll, n, _temper(logw, ll, n, fp, w), w, st, fp)
    kb = 0
    for k in range(1, n):
        if ll[k] > ll[kb]:
            kb = k
    # from the residuals of the likelihood pass (their bias series differs from an exact
    # evaluation by < 1e-6 rad); tmp is free until the resampler
    st[ST_COST] = _misfit_at(work, kb, vt, vp, lp, tmp)
    if st[ST_ESS] < fp[FP_ESS_FRAC] * n:
        _fill_uniform(rs, u, 2)
        n = _resample(px, py, vx, vy, mo, logw, n, w, u[0], u[1], fp, idx, tmp, table, st)
        _fill_uniform(rs, z, 8 * n)
        _roughen(px, py, vx, vy, mo, n, z, st, fp)
    return n


@njit(cache=True, nogil=True)
def _clear_windows(bk):
    """Empty both divergence windows."""
    bk[BK_N_SLOW] = 0.0
    bk[BK_N_FAST] = 0.0
    bk[BK_LEN_SLOW] = 0.0
    bk[BK_LEN_FAST] = 0.0
    bk[BK_HEAD_SLOW] = 0.0
    bk[BK_HEAD_FAST] = 0.0


@njit(cache=True, nogil=True, inline="always")
def _push_ring(bk, base, size, i_n, i_len, i_head, flag):
    """Append flag (0/1) to the ring bk[base:base + size], dropping the oldest when it is full."""
    ln = int(bk[i_len])
    head = int(bk[i_head])
    if ln == size:
        bk[i_n] -= bk[base + head]
        bk[base + head] = flag
        bk[i_head] = (head + 1) % size
    else:
        bk[base + (head + ln) % size] = flag
        bk[i_len] = ln + 1
    bk[i_n] += flag


@njit(cache=True, nogil=True)
def _push_windows(bk, fp, cost):
    """Record a tight blink's misfit: one flag per window, set when cost exceeds its threshold.

    The median of a window exceeds its threshold exactly when more than half its flags are set."""
    ks = int(fp[FP_DIV_BLINKS])
    kf = int(fp[FP_DIV_FAST_BLINKS])
    _push_ring(bk, BK_RING, ks, BK_N_SLOW, BK_LEN_SLOW, BK_HEAD_SLOW,
               1.0 if cost > fp[FP_DIV_COST] else 0.0)
    _push_ring(bk, BK_RING + ks, kf, BK_N_FAST, BK_LEN_FAST, BK_HEAD_FAST,
               1.0 if cost > fp[FP_DIV_FAST_COST] else 0.0)


@njit(cache=True, nogil=True)
def _diverged(bk, fp):
    """A full window whose median misfit is above its threshold."""
    ks = fp[FP_DIV_BLINKS]
    kf = fp[FP_DIV_FAST_BLINKS]
    return ((bk[BK_LEN_SLOW] == ks and 2.0 * bk[BK_N_SLOW] > ks)
            or (bk[BK_LEN_FAST] == kf and 2.0 * bk[BK_N_FAST] > kf))


_F8 = types.float64
_C1 = types.Array(_F8, 1, "C")
_C2 = types.Array(_F8, 2, "C")
UPDATE_SIGNATURE = types.Tuple((types.int64,) + (_F8,) * 7)(
    _C1, _C1, _F8, _C2, types.Array(types.uint64, 1, "C"), _C1, _C1, _C1)
"""The one compiled form of :func:`_pf_update`: other argument types raise TypeError instead of
compiling a second specialisation (the caller converts and retries through the general path)."""


@njit(UPDATE_SIGNATURE, cache=True, nogil=True)
def _pf_update(toa, phase, t, state, rs, pk, bk, fs):
    """One converged blink, start to finish: check and pack it, step the cloud, keep the
    divergence windows and decide the state.

    toa (R,) s and phase (R,) rad (NaN = missed), t (s); state (6, cap) rows px, py, vx, vy, mo,
    logw; rs (4,) generator state; pk the model (:func:`model_size`): fp (FP_SIZE,), bias rows
    (4, R) alpha, beta, gamma, delta_m of ModelArrays, antennas (R, 3) m; bk the bookkeeping
    (BK_*, st in its first ST_SIZE entries, the packed blink in its last 4 R); fs scratch for
    >= cap particles. Few arguments: each array costs ~100 ns of dispatch from Python.
    Returns (code, x, y, vx, vy, cxx,
    cxy, cyy): code a STATE_* with the fix's mean (m, m/s) and covariance (m**2); UPDATE_RESEED
    or UPDATE_RESEED_KEEP when the caller must re-seed; UPDATE_SLOW, with nothing changed, for
    everything that is not a plain blink of a running filter: bad input, the first blink, a gap
    longer than gap_grow_after_s, too few receivers, a capacity to adjust.
    """
    slow = (UPDATE_SLOW, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    nr = (pk.shape[0] - FP_SIZE) // 7
    fp = pk[:FP_SIZE]
    bias = pk[FP_SIZE:FP_SIZE + 4 * nr].reshape((4, nr))
    ants = pk[FP_SIZE + 4 * nr:FP_SIZE + 7 * nr].reshape((nr, 3))
    cap = state.shape[1]
    n = int(bk[BK_N])
    t_last = bk[BK_T_LAST]
    if toa.shape[0] != nr or phase.shape[0] != nr or not math.isfinite(t) or n == 0 \
            or not math.isfinite(t_last) or _scratch_cap(fs, nr) < cap:
        return slow
    dt = t - t_last
    if dt > fp[FP_GAP_GROW] or dt > fp[FP_GAP_RESEED] or dt < -fp[FP_LATE_TOL]:
        return slow
    m = max(n, int(fp[FP_N_MIN]))
    if cap < min(2 * m, int(fp[FP_N_LIMIT])) or cap > 8 * m:
        return slow
    blink = bk[bk.shape[0] - 4 * nr:]
    rho = blink[:nr]
    ph = blink[nr:2 * nr]
    vt = blink[2 * nr:3 * nr]
    vp = blink[3 * nr:]
    nt, npp = _pack(toa, phase, C_M_S, rho, ph, vt, vp)  # writes nothing for an infinite value
    if nt < 0 or max(nt, npp) < fp[FP_MIN_RX]:
        return slow
    if dt < 0.0:
        dt = 0.0  # a late blink is fused as if simultaneous; time never runs backwards
    else:
        bk[BK_T_LAST] = t
    st = bk[:ST_SIZE]
    n = _pf_step(state[0], state[1], state[2], state[3], state[4], state[5], rs, fp, fp[FP_TAG_Z],
                 ants, fp[FP_KWAVE], bias[0], bias[1], bias[2], bias[3], rho, ph, vt, vp,
                 fp[FP_LP:FP_LP + LP_SIZE], fs, st, n, dt)
    bk[BK_N] = n
    bk[BK_SINCE_SEED] += 1.0
    cost = st[ST_COST]
    bk[BK_COST] = cost
    sig = st[ST_SIGMA]
    track = fp[FP_TRACK_SIGMA]
    if sig < track:
        _push_windows(bk, fp, cost)
        bk[BK_LOOSE] = 0.0
    else:
        _clear_windows(bk)
        bk[BK_LOOSE] += 1.0
    if _diverged(bk, fp):
        return (UPDATE_RESEED_KEEP, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    if bk[BK_LOOSE] > fp[FP_CONVERGE_MAX]:
        return (UPDATE_RESEED, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    if sig < track and bk[BK_SINCE_SEED] >= fp[FP_TRACK_AFTER]:
        code = STATE_TRACKING
        bk[BK_LOST] = 0.0
    else:
        code = STATE_LOST if bk[BK_LOST] != 0.0 else STATE_CONVERGING
    bk[BK_STATE] = code
    return (code, st[ST_X], st[ST_Y], st[ST_VX], st[ST_VY], st[ST_CXX], st[ST_CXY], st[ST_CYY])
