"""Numba kernels of the per-tag particle filter (private; see :mod:`xrloc_core.filter`).

State per particle: position (px, py) in metres, the mean (vx, vy) in m/s and the variance pv
(m^2/s^2, the same on both axes) of its velocity, motion regime mo (0 standing still, 1 .. NREG - 1
moving) and log-weight logw. The velocity is Rao-Blackwellised: given a particle's position path,
the motion model is linear-Gaussian in the velocity, so each particle carries a one-dimensional
Kalman filter of it instead of sampled velocities; only positions are sampled.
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
from .likelihood import BIAS_MIN_DISTANCE_M, LP_SIZE, RESIDUALS_WS_SIZE, _loglik_split_ws, _pack, _residuals_ws
from .rng import _fill_normal_into, _fill_uniform

TWO_PI = 2.0 * math.pi

NREG = 4
"""Motion regimes: 0 standing still, 1 slow, 2 walking, 3 agile (continuous white-noise
acceleration of its own density q each)."""

(FP_V_MAX, FP_XMIN, FP_XMAX, FP_YMIN, FP_YMAX, FP_ESS_FRAC, FP_TEMPER_FRAC, FP_KLD_BIN, FP_KLD_EPS,
 FP_KLD_Z, FP_N_MIN, FP_N_MAX, FP_ROUGH, FP_BETA_MIN, FP_SUBSTEP,
 # the blink-level decisions (FilterParams of the same names)
 FP_MIN_RX, FP_GAP_GROW, FP_GAP_RESEED, FP_LATE_TOL, FP_N_LIMIT, FP_TRACK_SIGMA, FP_TRACK_AFTER,
 FP_DIV_COST, FP_DIV_EVIDENCE, FP_DIV_FAST_COST, FP_DIV_FAST_BLINKS, FP_CONVERGE_MAX,
 # the noise estimate
 FP_NOISE_GAIN, FP_NOISE_WARMUP, FP_NOISE_CLIP, FP_NOISE_LO, FP_NOISE_HI,
 # the guided proposal
 FP_GUIDE_SHARE, FP_GUIDE_INFLATION, FP_GUIDE_MAX_STEP, FP_GUIDE_OUTLIER, FP_TEMPER_GUIDED,
 FP_COV_FLOOR, FP_WALL_ZONE, FP_DIV_CLIP, FP_GUIDE_SIGMA,
 # the reported covariance's doubt (innovation and misfit running means)
 FP_COV_NIS_GAIN, FP_COV_MISFIT_GAIN, FP_COV_MISFIT_LEVEL, FP_COV_MISFIT_WIDTH, FP_COV_PEAK,
 # the model's scalars (ModelArrays.kwave, tag_z)
 FP_KWAVE, FP_TAG_Z) = range(48)
FP_Q = 48
"""NREG acceleration densities (m^2/s^3) per regime (regime 0: 0)."""
FP_GEN = FP_Q + NREG
"""The regimes' generator matrix (NREG, NREG), rates in 1/s, rows summing to zero."""
FP_LP = FP_GEN + NREG * NREG
"""The likelihood's tunables (LP_SIZE) for the declared noise."""
FP_SIZE = FP_LP + LP_SIZE

(ST_X, ST_Y, ST_VX, ST_VY, ST_CXX, ST_CXY, ST_CYY, ST_CVXX, ST_CVYY, ST_ESS, ST_LL_BEST, ST_BETA,
 ST_N, ST_RESAMPLED, ST_BINS, ST_COST, ST_SIGMA, ST_P_STATIC, ST_RHO_T, ST_RHO_P, ST_NU_T,
 ST_NU_P, ST_CXU, ST_CXV, ST_CYU, ST_CYV, ST_CUV, ST_PV, ST_TR_H, ST_FULL, ST_GUIDED,
 ST_SX, ST_SY, ST_SXX, ST_SXY, ST_SYY, ST_NIS) = range(37)
ST_TR = 37
"""The regimes' cumulative transition probabilities (NREG, NREG) over the step ST_TR_H (s),
kept from one blink to the next (:func:`_transitions`)."""
ST_SIZE = ST_TR + NREG * NREG
"""Results of a step: moments, ESS, best log-likelihood, tempering exponent, count, resampled
flag, KLD bins, misfit, largest sigma, the weight of the standing regime, per channel the noise
statistic rho (posterior mean of the pair sum over its degrees of freedom nu), the
position-velocity covariances (u, v = vx, vy) and the mean of the particles' velocity variances
(the velocity covariance is ST_CVXX .. ST_CUV of the means plus ST_PV on the diagonal), and the
best particle's misfit with every receiver (ST_COST leaves its worst out), and whether the
positions came from the guided proposal (1.0) or the prior (0.0), and the mean and covariance of
the standing particles' positions (ST_SX .. ST_SYY; the cloud's when none stands), and the
guided step's normalised innovation squared (ST_NIS; 2, its expectation, after a step from the
prior)."""

# Bookkeeping of a filter between blinks, after the results st in one array ``bk`` (float64):
# last blink time (NaN before the first), particle count, blinks since the (re-)seed, blinks with
# a loose cloud, lost flag, last misfit, state (index into measurement.STATES), the divergence
# evidence (a CUSUM of the misfit) and the fast window as a ring of 0/1 flags with its running
# sum, length and oldest position, the noise estimate (variance scales of TDoA and PDoA, count
# of updates), the covariance floor squared, the running means of the innovation (NIS / 2) and
# of the misfit that widen the reported covariance (:func:`_fix_tuple`), the likelihood tunables
# at the estimated noise, and last the packed blink (4, R): rho, phase, vt, vp (see
# likelihood._pack).
(BK_T_LAST, BK_N, BK_SINCE_SEED, BK_LOOSE, BK_LOST, BK_COST, BK_STATE, BK_CUSUM, BK_N_FAST,
 BK_LEN_FAST, BK_HEAD_FAST, BK_NOISE_T, BK_NOISE_P, BK_NOISE_N, BK_FLOOR2, BK_NIS_EW,
 BK_MISFIT_EW) = range(ST_SIZE, ST_SIZE + 17)
BK_LP = ST_SIZE + 17
"""Likelihood tunables (LP_SIZE) at the estimated noise: what every step uses."""
BK_RING = BK_LP + LP_SIZE
"""The fast window's flags at BK_RING .. + divergence_fast_blinks."""

STATE_CONVERGING, STATE_TRACKING, STATE_LOST = 0, 1, 2
"""Indices of measurement.STATES."""
UPDATE_SLOW = -1
"""_pf_update changed nothing: the caller runs the general path (first blink, gap, predict-only,
resize, bad input)."""
UPDATE_RESEED, UPDATE_RESEED_KEEP = 3, 4
"""The blink was fused and showed the filter stuck (re-seed) or diverged (re-seed keeping the old
cloud): the caller re-seeds."""
ACT_FUSE, ACT_GROW, ACT_PREDICT, ACT_SEED, ACT_SEED_IDLE, ACT_IGNORE = range(6)
"""What :func:`_blink_begin` decides for a blink: fuse it; grow the cloud for a gap, then fuse;
predict only (too few receivers); seed a new cloud and fuse (first blink, long gap, time reset);
seed but fuse nothing (a long gap ended by an unusable blink); ignore (an unusable first blink)."""


def bk_size(fp: np.ndarray, nr: int) -> int:
    """Length of the bookkeeping array for the tunables fp and nr receivers."""
    return BK_RING + int(fp[FP_DIV_FAST_BLINKS]) + 4 * nr


GUIDE_LOGT = 13
GUIDE_TABLE = GUIDE_LOGT + NREG
"""Per-regime constants of a guided step (:func:`_predict_guided`): 13 rows, then the log
transition probabilities (NREG rows)."""
SCRATCH_FIXED = 2 + 4 * NREG * NREG + GUIDE_TABLE * NREG
"""Scratch entries that do not scale with the particles: two spare, four NREG x NREG matrices
(the regimes' transition probabilities and scratch, the linearisation of a blink), and the
guided step's per-regime table."""


def scratch_size(nr: int, cap: int) -> int:
    """Length of the scratch buffer of :func:`_pf_step` for cap particles (see :func:`_views`)."""
    return (25 + 3 * nr) * cap + SCRATCH_FIXED + RESIDUALS_WS_SIZE


def model_size(nr: int) -> int:
    """Length of the packed model of :func:`_pf_update` for nr receivers."""
    return FP_SIZE + 7 * nr


@njit(cache=True, nogil=True)
def _scratch_cap(fs, nr):
    """The particle capacity of the scratch buffer fs, or -1 if it has no valid length."""
    c = (fs.shape[0] - SCRATCH_FIXED - RESIDUALS_WS_SIZE) // (25 + 3 * nr)
    return c if c >= 0 and fs.shape[0] == (25 + 3 * nr) * c + SCRATCH_FIXED + RESIDUALS_WS_SIZE else -1


@njit(cache=True, nogil=True)
def _views(fs, nr):
    """The kernels' work arrays as views of one float64 scratch buffer for cap particles
    (:func:`scratch_size`): ll (cap,), w (cap,), tmp (6, cap), z (8 cap,), u (3 cap + 2,),
    ws (RESIDUALS_WS_SIZE,), work (3, nr, cap), llt (cap,), mats (4, NREG, NREG), tab
    (GUIDE_TABLE, NREG), then int64 idx (cap,) and table (4 cap,)."""
    c = _scratch_cap(fs, nr)
    o = 19 * c + 2
    o1 = o + RESIDUALS_WS_SIZE + 3 * nr * c
    o2 = o1 + c + 4 * NREG * NREG
    o3 = o2 + GUIDE_TABLE * NREG
    fi = fs[o3:o3 + 5 * c].view(np.int64)
    return (fs[:c], fs[c:2 * c], fs[2 * c:8 * c].reshape((6, c)), fs[8 * c:16 * c], fs[16 * c:o],
            fs[o:o + RESIDUALS_WS_SIZE], fs[o + RESIDUALS_WS_SIZE:o1].reshape((3, nr, c)),
            fs[o1:o1 + c], fs[o1 + c:o2].reshape((4, NREG, NREG)), fs[o2:o3].reshape((GUIDE_TABLE, NREG)),
            fi[:c], fi[c:5 * c])


TEMPER_STEPS = 7
"""Bisection steps on log(beta): resolution (1/beta_min)**(2**-7), 7 % for beta_min = 1e-4 (the
exponent only has to keep enough particles alive; each step costs n exponentials)."""


@njit(cache=True, nogil=True)
def _seed(px, py, vx, vy, mo, logw, pv, n, rs, x0, x1, y0, y1, sigma_v, z, u):
    """n particles uniform over the box [x0, x1] x [y0, y1], equal weights; every other particle
    standing still, the others moving (regimes 1 .. NREG - 1 in turn) with velocities
    N(0, sigma_v**2) per axis.

    Draws 2n uniforms, then 2n normals from rs; z, u (>= 2n) scratch.
    """
    _fill_uniform(rs, u, 2 * n)
    _fill_normal_into(rs, z, 2 * n)
    lw = -math.log(n)
    for k in range(n):
        px[k] = x0 + u[2 * k] * (x1 - x0)
        py[k] = y0 + u[2 * k + 1] * (y1 - y0)
        r = 0 if k % 2 == 0 else 1 + (k // 2) % (NREG - 1)
        mo[k] = float(r)
        m = 1.0 if r > 0 else 0.0
        vx[k] = m * sigma_v * z[2 * k]
        vy[k] = m * sigma_v * z[2 * k + 1]
        pv[k] = 0.0
        logw[k] = lw


@njit(cache=True, nogil=True)
def _expm_series(a, out, b, sq):
    """out = exp(a) ** (2 ** sq) for a small NREG x NREG matrix a (||a|| <= 1/4): 12 Taylor terms
    (truncation below 1e-16), then sq squarings; b scratch (NREG, NREG)."""
    # out = I + a + a^2/2! + ... by a Horner scheme: I + a (I + a/2 (I + a/3 (...)))
    for i in range(NREG):
        for j in range(NREG):
            out[i, j] = 1.0 if i == j else 0.0
    for m in range(12, 0, -1):
        # out = I + (a / m) out
        for i in range(NREG):
            for j in range(NREG):
                v = 0.0
                for k in range(NREG):
                    v += a[i, k] * out[k, j]
                b[i, j] = (1.0 if i == j else 0.0) + v / m
        for i in range(NREG):
            for j in range(NREG):
                out[i, j] = b[i, j]
    for _ in range(sq):
        for i in range(NREG):
            for j in range(NREG):
                v = 0.0
                for k in range(NREG):
                    v += out[i, k] * out[k, j]
                b[i, j] = v
        for i in range(NREG):
            for j in range(NREG):
                out[i, j] = b[i, j]


RB_P = 1.0 / math.sqrt(12.0)
"""Steady-state velocity variance per axis of a particle whose positions are known, over
q h: P = q h / sqrt(12) solves P = Svv - Sxv^2 / Sxx below. Every moving particle carries it (the
conditional variance converges within a few steps of a start)."""
RB_SXX = 1.0 / 3.0 + RB_P
RB_SXV = 0.5 + RB_P
RB_GAIN = RB_SXV / RB_SXX
"""With P at steady state: Sxx = q h^3 RB_SXX, Sxv = q h^2 RB_SXV, and the velocity follows the
drawn position innovation with the gain Sxv / Sxx = RB_GAIN / h, the same for every regime."""


@njit(cache=True, nogil=True, inline="always")
def _walls(k, x, y, u, v, fp):
    """At a wall a tag stops or turns back: even particles stop there (the velocity into the wall
    dropped), odd ones are reflected (position mirrored, velocity reversed). Branch-free."""
    x0 = fp[FP_XMIN]
    x1 = fp[FP_XMAX]
    y0 = fp[FP_YMIN]
    y1 = fp[FP_YMAX]
    rf = float(k & 1)
    lo = x < x0
    hi = x > x1
    u = max(u, 0.0) + rf * max(-u, 0.0) if lo else (min(u, 0.0) - rf * max(u, 0.0) if hi else u)
    x = x0 + rf * (x0 - x) if lo else (x1 - rf * (x - x1) if hi else x)
    lo = y < y0
    hi = y > y1
    v = max(v, 0.0) + rf * max(-v, 0.0) if lo else (min(v, 0.0) - rf * max(v, 0.0) if hi else v)
    y = y0 + rf * (y0 - y) if lo else (y1 - rf * (y - y1) if hi else y)
    return min(max(x, x0), x1), min(max(y, y0), y1), u, v


@njit(cache=True, nogil=True, inline="always")
def _turn_axis(rf, x, u, h, ut, lo, hi, zone):
    """One axis of :func:`_turn`: (mean velocity over the step, velocity after it)."""
    d = max(x - lo if u < 0.0 else hi - x, 0.0)   # roughening may have left a particle outside
    s = abs(u)
    # the turn point: ut d along the remaining distance d (uniform), reached after tau = ut d / s;
    # within this step when tau < h (never for s = 0)
    turn = d < zone and ut * d < s * h
    tau = ut * d / max(s, 1e-300) if turn else h
    # turned back at tau: u tau - u (h - tau) over the step; stopped at tau: u tau
    mean = u * ((tau - rf * (h - tau)) / h)
    return mean, (-rf * u if turn else u)


@njit(cache=True, nogil=True, inline="always")
def _turn(k, x, y, u, v, h, ux, uy, fp):
    """Before a wall a tag turns: within FP_WALL_ZONE of a wall, moving towards it at speed s
    from distance d, it turns at a point uniform over the distance left (hazard s / d: every tag
    turns before the wall, and none needs the wall itself to turn it), within this step with
    probability s h / d. Odd particles turn back (the normal velocity reversed), even ones stop
    (it dropped) at the turn point. Returns the mean velocity over the step (the displacement
    over h) and the velocity after it, per axis; ux, uy uniforms."""
    rf = float(k & 1)
    zone = fp[FP_WALL_ZONE]
    mu, u1 = _turn_axis(rf, x, u, h, ux, fp[FP_XMIN], fp[FP_XMAX], zone)
    mv, v1 = _turn_axis(rf, y, v, h, uy, fp[FP_YMIN], fp[FP_YMAX], zone)
    return mu, mv, u1, v1


@njit(cache=True, nogil=True, fastmath=True)
def _predict(px, py, vx, vy, mo, pv, n, h, za, um, fp, cum):
    """One step of h seconds of the jump-Markov motion model, continuous in time.

    The regime (mo: 0 standing, 1 .. NREG - 1 moving) jumps with the transition probabilities
    over h, given as cumulative rows cum (NREG, NREG) (:func:`_transitions`), one uniform per
    particle. A moving particle follows constant velocity under continuous white-noise
    acceleration of its regime's density q. Its velocity is N(v, P) per axis given its past
    positions, so (x', v') is jointly Gaussian with

        Sxx = P h^2 + q h^3 / 3,   Sxv = P h + q h^2 / 2,   Svv = P + q h;

    the new position is drawn, x' = x + v h + sqrt(Sxx) z, and the velocity conditioned on it
    (one Kalman step): v' = v + (Sxv / Sxx)(x' - x - v h), P' = Svv - Sxv^2 / Sxx, with P at its
    steady state q h / sqrt(12) (RB_*). A standing particle stays put with zero velocity; one that
    stops drops its velocity; one that starts accelerates from rest. Velocity means are capped at
    v_max; walls: :func:`_walls`. pv gets each particle's P.

    Near a wall a moving particle may turn first (:func:`_turn`).

    za (>= 2n,) standard normals, um (>= 3n,) uniforms: the regime's, then two per particle for
    the turns.
    """
    vmax = fp[FP_V_MAX]
    h3 = h * h * h
    s1 = math.sqrt(fp[FP_Q + 1] * h3 * RB_SXX)
    s2 = math.sqrt(fp[FP_Q + 2] * h3 * RB_SXX)
    s3 = math.sqrt(fp[FP_Q + 3] * h3 * RB_SXX)
    p1 = fp[FP_Q + 1] * h * RB_P
    p2 = fp[FP_Q + 2] * h * RB_P
    p3 = fp[FP_Q + 3] * h * RB_P
    gain = RB_GAIN / h
    for k in range(n):
        r = int(mo[k])
        uk = um[k]
        # the new regime: the first j with uk < cum[r, j] (branch-free count)
        nr_ = (1 if uk >= cum[r, 0] else 0) + (1 if uk >= cum[r, 1] else 0) + (1 if uk >= cum[r, 2] else 0)
        sd = s1 if nr_ == 1 else (s2 if nr_ == 2 else (s3 if nr_ == 3 else 0.0))
        pr = p1 if nr_ == 1 else (p2 if nr_ == 2 else (p3 if nr_ == 3 else 0.0))
        mv = 1.0 if nr_ > 0 and r > 0 else 0.0   # the velocity carries over only while moving
        # a turn before a wall: mean velocity over the step (m0, n0), velocity after it (u0, v0)
        m0, n0, u0, v0 = _turn(k, px[k], py[k], mv * vx[k], mv * vy[k], h, um[n + 2 * k], um[n + 2 * k + 1], fp)
        dx = sd * za[2 * k]
        dy = sd * za[2 * k + 1]
        x = px[k] + m0 * h + dx                   # x' = x + v h + sqrt(Sxx) z
        y = py[k] + n0 * h + dy
        u = u0 + gain * dx                        # v' = v + Sxv / Sxx (x' - x - v h)
        v = v0 + gain * dy
        sp = math.sqrt(u * u + v * v)
        c = vmax / sp if sp > vmax else 1.0
        x, y, u, v = _walls(k, x, y, u * c, v * c, fp)
        px[k] = x
        py[k] = y
        vx[k] = u
        vy[k] = v
        pv[k] = pr
        mo[k] = float(nr_)


GUIDE_ITERATIONS = 3
"""Gauss-Newton steps of the linearisation: from the predicted mean, a few mm away at 100 Hz and
up to several cm at 10 Hz."""


@njit(cache=True, nogil=True)
def _linearise(x, y, w11, w12, w22, tag_z, ants, kwave, alpha, beta, gamma, delta_m, rho, phase, vt, vp, lp,
               fp, out, tmp):
    """Gaussian approximation of one blink's likelihood where the predicted cloud meets it.

    The predicted cloud is N((x, y), W^-1) (W = [[w11, w12], [w12, w22]], 1/m^2). Robust
    Gauss-Newton maximises log prior + log likelihood from (x, y): per channel the residuals are
    centred (TOA) or taken relative to their circular mean (phase), receivers further than
    FP_GUIDE_OUTLIER per-receiver sigmas from the rest are left out (an NLOS receiver; not in the
    first step, when every residual may still be large), and the profiled Gaussian
    log-likelihood -sum (c_i - mean c)^2 / (2 s^2) is used. At the maximum x*
    the likelihood's gradient g and information J give its Gaussian approximation, mean
    x* + J^-1 g: out = (mean x, mean y, j11, j12, j22). The prior keeps the steps short along the
    weakly observed range axis. Returns False when x* is further than FP_GUIDE_MAX_STEP (or 4
    sigma of the predicted cloud) from (x, y), a channel lost more than one receiver as an outlier, or the information is degenerate
    (the caller falls back to the prior as proposal).
    tmp (>= 6, >= R) scratch.
    """
    nr = ants.shape[0]
    s_t = 1.0 / math.sqrt(2.0 * lp[0])     # per-receiver sigmas (m, rad) at the noise in use
    s_p = 1.0 / math.sqrt(lp[2])
    x0 = x
    y0 = y
    # how far the maximum may be from the prediction: FP_GUIDE_MAX_STEP, or 4 sigma of the
    # predicted cloud's wider axis (the prior's covariance is W^-1)
    det_w = w11 * w22 - w12 * w12
    wide = 0.5 * (w11 + w22) / det_w + math.sqrt(0.25 * ((w22 - w11) / det_w) ** 2 + (w12 / det_w) ** 2)
    max_step2 = max(fp[FP_GUIDE_MAX_STEP] ** 2, 16.0 * wide)
    ct = tmp[0]                            # per receiver: TOA residual, phase residual,
    cp = tmp[1]                            # d/dx, d/dy of the distance, phase slope
    gx = tmp[2]
    gy = tmp[3]
    kp = tmp[4]
    j11 = 0.0
    j12 = 0.0
    j22 = 0.0
    for it in range(GUIDE_ITERATIONS + 1):
        for i in range(nr):
            dx = x - ants[i, 0]
            dy = y - ants[i, 1]
            dz = tag_z - ants[i, 2]
            d = math.sqrt(dx * dx + dy * dy + dz * dz)
            gx[i] = dx / d
            gy[i] = dy / d
            ct[i] = rho[i] - delta_m[i] - d
            db = max(d, BIAS_MIN_DISTANCE_M)
            b = beta[i] * math.pow(db, gamma[i]) if beta[i] != 0.0 else 0.0
            cp[i] = phase[i] - alpha[i] - kwave * d - b
            kp[i] = kwave + (b * gamma[i] / db if d > BIAS_MIN_DISTANCE_M else 0.0)
        g1 = 0.0
        g2 = 0.0
        j11 = 0.0
        j12 = 0.0
        j22 = 0.0
        lim = fp[FP_GUIDE_OUTLIER] if it > 0 else 1e300
        for ch in range(2):
            valid = vt if ch == 0 else vp
            sig = s_t if ch == 0 else s_p
            cnt = 0.0
            m0 = 0.0
            sc = 0.0
            ss = 0.0
            for i in range(nr):
                if valid[i] != 0.0:
                    cnt += 1.0
                    if ch == 0:
                        m0 += ct[i]
                    else:
                        sc += math.cos(cp[i])
                        ss += math.sin(cp[i])
            if cnt < 3.0:
                continue
            ref = m0 / cnt if ch == 0 else math.atan2(ss, sc)
            # the inliers' mean residual, then centred sums over them
            k = 0.0
            cm = 0.0
            for i in range(nr):
                if valid[i] != 0.0:
                    c = ct[i] - ref if ch == 0 else cp[i] - ref - TWO_PI * math.floor((cp[i] - ref) / TWO_PI + 0.5)
                    if abs(c) <= lim * sig:
                        k += 1.0
                        cm += c
            if k < 3.0 or k < cnt - 1.0:
                return False  # more than one receiver off: not a blink to linearise
            ref += cm / k
            k = 0.0
            cm = 0.0
            a11 = 0.0
            a12 = 0.0
            a22 = 0.0
            b1 = 0.0
            b2 = 0.0
            gm1 = 0.0
            gm2 = 0.0
            for i in range(nr):
                if valid[i] == 0.0:
                    continue
                if ch == 0:
                    c = ct[i] - ref
                    kap = 1.0
                else:
                    c = cp[i] - ref - TWO_PI * math.floor((cp[i] - ref) / TWO_PI + 0.5)
                    kap = kp[i]
                if abs(c) > lim * sig:
                    continue
                u1 = -kap * gx[i]          # residual c = measured - model: dc/dx = -kappa dd/dx
                u2 = -kap * gy[i]
                a11 += u1 * u1
                a12 += u1 * u2
                a22 += u2 * u2
                b1 += u1 * c
                b2 += u2 * c
                gm1 += u1
                gm2 += u2
                cm += c
                k += 1.0
            inv = 1.0 / (sig * sig)
            # centred sums: sum (u - mean u)(u - mean u)', and the gradient of -sum c^2 / 2 s^2
            j11 += (a11 - gm1 * gm1 / k) * inv
            j12 += (a12 - gm1 * gm2 / k) * inv
            j22 += (a22 - gm2 * gm2 / k) * inv
            g1 -= (b1 - gm1 * cm / k) * inv
            g2 -= (b2 - gm2 * cm / k) * inv
        det = j11 * j22 - j12 * j12
        if not det > 1e-12 * (j11 + j22) ** 2 or not j11 + j22 > 0.0:
            return False
        if it == GUIDE_ITERATIONS:
            break
        # Newton step of log prior + log likelihood: (W + J) s = g - W (x - x0)
        e1 = x - x0
        e2 = y - y0
        r1 = g1 - (w11 * e1 + w12 * e2)
        r2 = g2 - (w12 * e1 + w22 * e2)
        h11 = j11 + w11
        h12 = j12 + w12
        h22 = j22 + w22
        dh = h11 * h22 - h12 * h12
        sx = (h22 * r1 - h12 * r2) / dh
        sy = (h11 * r2 - h12 * r1) / dh
        if sx * sx + sy * sy < 1e-10:
            break  # converged (10 um): J and g of this point stand
        x += sx
        y += sy
        if (x - x0) ** 2 + (y - y0) ** 2 > max_step2:
            return False
    out[0] = x + (j22 * g1 - j12 * g2) / det      # x* + J^-1 g
    out[1] = y + (j11 * g2 - j12 * g1) / det
    out[2] = j11
    out[3] = j12
    out[4] = j22
    return True


@njit(cache=True, nogil=True, fastmath=True)
def _predict_guided(px, py, vx, vy, mo, pv, logw, n, h, za, um, fp, cum, lin, tab):
    """:func:`_predict` with regimes and positions drawn from prior x Gaussian approximation of
    the blink's likelihood (lin = (mx, my, j11, j12, j22) of :func:`_linearise`, its information
    J divided by FP_GUIDE_INFLATION) for a share of the particles (FP_GUIDE_SHARE in 16ths, by
    index), the rest from the prior. With the prior N(m_r, S_r) of a particle's new position in
    regime r, the guided proposal is N(m + S B^-1 J (mu - m), S B^-1), B = I + S J, and

        q_guided(x) / prior(x) = L~(x) / p~_r,   p~_r = det(B)^-1/2 exp(-(mu - m)' (J^-1 + S)^-1 (mu - m) / 2)

    (L~ the Gaussian approximation, p~_r the blink's predictive likelihood under regime r). A
    guided particle also draws its regime in proportion to T(r_old, r) p~_r (T the transition
    probabilities): the regime that can reach the blink is chosen instead of one at random, the
    fully adapted proposal of the discrete part, so the weights no longer depend on the luck of
    the regime draw. Its weight is then log sum_r T p~_r - log L~(x); one from the prior gets
    nothing; the caller weights the likelihood as for any step. The velocity follows the drawn
    position as in :func:`_predict`; everything per regime is a constant of the step, in tab
    (GUIDE_TABLE, NREG), with log T in its last NREG rows. Same draws: za (>= 2n,) normals,
    um (>= 3n,) uniforms. (The regime draw and the cap, walls and stores at the end repeat
    :func:`_predict`'s lines on purpose: moved into shared inline helpers they stop the loop from
    vectorising, a third of the update's time.)
    """
    vmax = fp[FP_V_MAX]
    share = math.floor(16.0 * fp[FP_GUIDE_SHARE] + 0.5)
    h3 = h * h * h
    gain = RB_GAIN / h
    mx = lin[0]
    my = lin[1]
    inf = 1.0 / fp[FP_GUIDE_INFLATION]
    a11 = lin[2] * inf
    a12 = lin[3] * inf
    a22 = lin[4] * inf
    det_j = a11 * a22 - a12 * a12
    i11 = a22 / det_j                                    # J^-1
    i12 = -a12 / det_j
    i22 = a11 / det_j
    # per regime: sqrt(S), the guided mean map M = S B^-1 J, the guided Cholesky factor, the
    # quadratic form F = (J^-1 + S)^-1, log det B / 2, P; regime 0 (standing): S = 0, M = 0, F = J
    for r in range(NREG):
        q = fp[FP_Q + r] if r > 0 else 0.0
        sxx = q * h3 * RB_SXX
        b11 = 1.0 + sxx * a11
        b12 = sxx * a12
        b22 = 1.0 + sxx * a22
        det_b = b11 * b22 - b12 * b12
        c11 = sxx * b22 / det_b                          # S B^-1
        c12 = -sxx * b12 / det_b
        c22 = sxx * b11 / det_b
        l11 = math.sqrt(max(c11, 0.0))
        l21 = c12 / l11 if l11 > 0.0 else 0.0
        f11 = i11 + sxx
        f22 = i22 + sxx
        det_f = f11 * f22 - i12 * i12
        tab[0, r] = math.sqrt(sxx)
        tab[1, r] = c11 * a11 + c12 * a12
        tab[2, r] = c11 * a12 + c12 * a22
        tab[3, r] = c12 * a11 + c22 * a12
        tab[4, r] = c12 * a12 + c22 * a22
        tab[5, r] = l11
        tab[6, r] = l21
        tab[7, r] = math.sqrt(max(c22 - l21 * l21, 0.0))
        tab[8, r] = f22 / det_f
        tab[9, r] = -i12 / det_f
        tab[10, r] = f11 / det_f
        tab[11, r] = 0.5 * math.log(det_b)
        tab[12, r] = q * h * RB_P
        # log T(r, j) from the cumulative rows (the last entry of a row is a guard)
        prev = 0.0
        for j in range(NREG):
            c = cum[r, j] if j < NREG - 1 else 1.0
            tab[GUIDE_LOGT + r, j] = math.log(max(c - prev, 1e-300))
            prev = c
    for k in range(n):
        r = int(mo[k])
        uk = um[k]
        g = 1.0 if float(k & 15) + 0.5 < share else 0.0   # guided, or from the prior
        was = 1.0 if r > 0 else 0.0
        # moving on (from a moving regime, with a turn before a wall) or standing at x
        m0, n0, u1, v1 = _turn(k, px[k], py[k], was * vx[k], was * vy[k], h, um[n + 2 * k], um[n + 2 * k + 1], fp)
        s1 = mx - px[k]                                   # mu - m for a particle that stands
        s2 = my - py[k]
        t1 = s1 - m0 * h                                  # ... and for one that moves on
        t2 = s2 - n0 * h
        # the regime in proportion to T(r, j) p~_j (a standing particle starts from rest)
        lq0 = tab[GUIDE_LOGT + r, 0] - 0.5 * (tab[8, 0] * s1 * s1 + 2.0 * tab[9, 0] * s1 * s2 + tab[10, 0] * s2 * s2)
        lq1 = tab[GUIDE_LOGT + r, 1] - tab[11, 1] - 0.5 * (tab[8, 1] * t1 * t1 + 2.0 * tab[9, 1] * t1 * t2
                                                            + tab[10, 1] * t2 * t2)
        lq2 = tab[GUIDE_LOGT + r, 2] - tab[11, 2] - 0.5 * (tab[8, 2] * t1 * t1 + 2.0 * tab[9, 2] * t1 * t2
                                                            + tab[10, 2] * t2 * t2)
        lq3 = tab[GUIDE_LOGT + r, 3] - tab[11, 3] - 0.5 * (tab[8, 3] * t1 * t1 + 2.0 * tab[9, 3] * t1 * t2
                                                            + tab[10, 3] * t2 * t2)
        lm = max(max(lq0, lq1), max(lq2, lq3))
        e0 = math.exp(lq0 - lm)
        e1 = math.exp(lq1 - lm)
        e2 = math.exp(lq2 - lm)
        e3 = math.exp(lq3 - lm)
        tot = e0 + e1 + e2 + e3
        v = uk * tot
        ng = (1 if v >= e0 else 0) + (1 if v >= e0 + e1 else 0) + (1 if v >= e0 + e1 + e2 else 0)
        npr = (1 if uk >= cum[r, 0] else 0) + (1 if uk >= cum[r, 1] else 0) + (1 if uk >= cum[r, 2] else 0)
        nr_ = ng if g > 0.0 else npr
        mv = was if nr_ > 0 else 0.0                      # the velocity carries over only while moving
        ex = px[k] + mv * m0 * h                          # prior mean m of the new position
        ey = py[k] + mv * n0 * h
        u0 = mv * u1
        v0 = mv * v1
        d1 = mx - ex
        d2 = my - ey
        z1 = za[2 * k]
        z2 = za[2 * k + 1]
        sd = tab[0, nr_]
        dx = g * (tab[1, nr_] * d1 + tab[2, nr_] * d2 + tab[5, nr_] * z1) + (1.0 - g) * sd * z1
        dy = g * (tab[3, nr_] * d1 + tab[4, nr_] * d2 + tab[6, nr_] * z1 + tab[7, nr_] * z2) + (1.0 - g) * sd * z2
        x = ex + dx
        y = ey + dy
        # guided: log [sum_j T p~_j] - log L~(x)
        e1_ = x - mx
        e2_ = y - my
        lr = 0.5 * (a11 * e1_ * e1_ + 2.0 * a12 * e1_ * e2_ + a22 * e2_ * e2_) + lm + math.log(tot)
        logw[k] += g * lr
        u = u0 + gain * dx                                # velocity conditioned on the drawn position
        v = v0 + gain * dy
        sp = math.sqrt(u * u + v * v)
        c = vmax / sp if sp > vmax else 1.0
        x, y, u, v = _walls(k, x, y, u * c, v * c, fp)
        px[k] = x
        py[k] = y
        vx[k] = u
        vy[k] = v
        pv[k] = tab[12, nr_]
        mo[k] = float(nr_)


@njit(cache=True, nogil=True)
def _transitions(fp, h, mats, st):
    """Cumulative regime transition probabilities over h into mats[0] (NREG, NREG):
    mats[0][r, j] = P(regime <= j after h | r now); mats[1], mats[2] scratch.

    h is rounded to a 0.1 % grid (a switching probability changes by less than that) and the
    matrix of the last step kept in st (ST_TR_H, ST_TR): a tag blinking at a steady rate
    computes it once.
    """
    cum = mats[0]
    hq = math.exp(math.floor(1000.0 * math.log(h) + 0.5) / 1000.0)
    if st[ST_TR_H] == hq:
        for i in range(NREG):
            for j in range(NREG):
                cum[i, j] = st[ST_TR + i * NREG + j]
        return
    h = hq
    t = mats[1]
    g = fp[FP_GEN:FP_GEN + NREG * NREG]
    norm = 0.0
    for i in range(NREG):
        row = 0.0
        for j in range(NREG):
            row += abs(g[i * NREG + j])
        norm = max(norm, row * h)
    sq = 0
    while norm > 0.25:
        norm *= 0.5
        sq += 1
    a = mats[2]
    scale = h / (2.0 ** sq)
    for i in range(NREG):
        for j in range(NREG):
            a[i, j] = g[i * NREG + j] * scale
    _expm_series(a, t, cum, sq)
    for i in range(NREG):
        c = 0.0
        for j in range(NREG):
            c += t[i, j]
            cum[i, j] = c
        cum[i, NREG - 1] = 2.0  # guards round-off: every uniform falls in some regime
    for i in range(NREG):
        for j in range(NREG):
            st[ST_TR + i * NREG + j] = cum[i, j]
    st[ST_TR_H] = hq


@njit(cache=True, nogil=True)
def _predict_steps(px, py, vx, vy, mo, pv, n, dt, rs, z, u, fp, mats, st):
    """Predict by dt in sub-steps of at most FP_SUBSTEP seconds (speed cap and walls apply to
    each). Draws per sub-step: 2n normals, then 3n uniforms."""
    ns = max(1, int(math.ceil(dt / fp[FP_SUBSTEP] - 1e-3)))  # a 10 Hz tag's 100.002 ms is one step
    h = dt / ns
    _transitions(fp, h, mats, st)
    for _ in range(ns):
        _fill_normal_into(rs, z, 2 * n)
        _fill_uniform(rs, u, 3 * n)
        _predict(px, py, vx, vy, mo, pv, n, h, z, u, fp, mats[0])


LOG_FLOOR = -1e300
"""Start of running maxima of log-weights (fastmath kernels assume no infinities)."""

TEMPER_SAMPLE = 1024
"""The tempering search estimates the ESS share from at most ~1024 particles (a regular stride):
plenty for a fraction, and the first blink's 4500 particles cost a quarter of the exponentials.
The exponent found is then checked on every particle: a stride can miss the one particle that
carries all the weight (a wide cloud along a ridge of the likelihood with one point that an
NLOS receiver happens to fit), and the search goes on with all of them when it did."""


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
def _temper(logw, ll, n, fp, w, guided):
    """Largest beta in [beta_min, 1) whose ESS stays above temper_frac * n (FP_TEMPER_GUIDED * n
    after a guided step); the caller has found that beta = 1 does not."""
    target = (fp[FP_TEMPER_GUIDED] if guided else fp[FP_TEMPER_FRAC]) * n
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
    if stride > 1 and _ess(logw, ll, n, math.exp(lo), w, 1) < target:
        hi = lo
        lo = math.log(fp[FP_BETA_MIN])
        for _ in range(TEMPER_STEPS):
            mid = 0.5 * (lo + hi)
            if _ess(logw, ll, n, math.exp(mid), w, 1) >= target:
                lo = mid
            else:
                hi = mid
    return math.exp(lo)


@njit(cache=True, nogil=True, fastmath=True)
def _normalise_and_moments(px, py, vx, vy, mo, pv, logw, ll, llt, n, beta, w, st, fp, guided=False):
    """logw += beta ll, normalised with log-sum-exp; w = weights; weighted moments into st, with
    the standing regime's weight and the posterior means of -ll and of its TDoA part -llt.

    With beta = 1 and an ESS below temper_frac * n (FP_TEMPER_GUIDED * n after a guided step,
    ``guided``) nothing is changed and False returned (the caller tempers and calls again with
    beta < 1); otherwise True.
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
    if beta == 1.0 and s * s / s2 < (fp[FP_TEMPER_GUIDED] if guided else fp[FP_TEMPER_FRAC]) * n:
        return False
    lse = m + math.log(s)
    inv = 1.0 / s
    # one pass over shifted values (by particle 0, so no cancellation): sums of w, w d, w d d'
    x0 = px[0]
    y0 = py[0]
    u0 = vx[0]
    v0 = vy[0]
    s2 = 0.0
    still = 0.0
    ssx = 0.0
    ssy = 0.0
    sxx_ = 0.0
    sxy_ = 0.0
    syy_ = 0.0
    mpv = 0.0
    e_all = 0.0
    e_t = 0.0
    sx = 0.0
    sy = 0.0
    su = 0.0
    sv = 0.0
    cxx = 0.0
    cxy = 0.0
    cyy = 0.0
    cvx = 0.0
    cvy = 0.0
    cxu = 0.0
    cxv = 0.0
    cyu = 0.0
    cyv = 0.0
    cuv = 0.0
    for k in range(n):
        logw[k] += beta * ll[k] - lse
        wk = w[k] * inv
        w[k] = wk
        s2 += wk * wk
        ws = wk * (1.0 if mo[k] == 0.0 else 0.0)
        still += ws
        mpv += wk * pv[k]
        e_all -= wk * ll[k]
        e_t -= wk * llt[k]
        dx = px[k] - x0
        dy = py[k] - y0
        du = vx[k] - u0
        dv = vy[k] - v0
        sx += wk * dx
        sy += wk * dy
        su += wk * du
        sv += wk * dv
        cxx += wk * dx * dx
        cxy += wk * dx * dy
        cyy += wk * dy * dy
        ssx += ws * dx
        ssy += ws * dy
        sxx_ += ws * dx * dx
        sxy_ += ws * dx * dy
        syy_ += ws * dy * dy
        cvx += wk * du * du
        cvy += wk * dv * dv
        cxu += wk * dx * du
        cxv += wk * dx * dv
        cyu += wk * dy * du
        cyv += wk * dy * dv
        cuv += wk * du * dv
    mx = x0 + sx
    my = y0 + sy
    mvx = u0 + su
    mvy = v0 + sv
    cxx -= sx * sx
    cxy -= sx * sy
    cyy -= sy * sy
    cvx -= su * su
    cvy -= sv * sv
    cxu -= sx * su
    cxv -= sx * sv
    cyu -= sy * su
    cyv -= sy * sv
    cuv -= su * sv
    st[ST_X] = mx
    st[ST_Y] = my
    st[ST_VX] = mvx
    st[ST_VY] = mvy
    st[ST_CXX] = cxx
    st[ST_CXY] = cxy
    st[ST_CYY] = cyy
    st[ST_CVXX] = cvx
    st[ST_CVYY] = cvy
    st[ST_CXU] = cxu
    st[ST_CXV] = cxv
    st[ST_CYU] = cyu
    st[ST_CYV] = cyv
    st[ST_CUV] = cuv
    st[ST_ESS] = 1.0 / s2
    st[ST_LL_BEST] = best
    st[ST_BETA] = beta
    st[ST_P_STATIC] = still
    if still > 1e-12:
        # the standing particles' own moments (their roughening keeps them apart from the
        # moving ones, whose spread would otherwise stop a still tag's cloud from shrinking)
        inv_s = 1.0 / still
        ax = ssx * inv_s
        ay = ssy * inv_s
        st[ST_SX] = x0 + ax
        st[ST_SY] = y0 + ay
        st[ST_SXX] = sxx_ * inv_s - ax * ax
        st[ST_SXY] = sxy_ * inv_s - ax * ay
        st[ST_SYY] = syy_ * inv_s - ay * ay
    else:
        st[ST_SX] = mx
        st[ST_SY] = my
        st[ST_SXX] = cxx
        st[ST_SXY] = cxy
        st[ST_SYY] = cyy
    st[ST_PV] = mpv
    st[ST_RHO_T] = e_t
    st[ST_RHO_P] = e_all - e_t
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
def _resample(px, py, vx, vy, mo, logw, pv, n, w, u1, u2, fp, idx, tmp, table, st):
    """Resample n particles with weights w, then resize to the KLD count; returns the new count.

    tmp (6, >= n_max), idx (int64, >= n_max), table (int64, >= 4 n_max) are scratch.
    """
    _systematic(w, n, n, u1, idx)
    for i in range(n):
        j = idx[i]
        tmp[0, i] = px[j]
        tmp[1, i] = py[j]
        tmp[2, i] = vx[j]
        tmp[3, i] = vy[j]
        tmp[4, i] = mo[j]
        tmp[5, i] = pv[j]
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
        pv[i] = tmp[5, j]
        logw[i] = lw
    st[ST_N] = n_new
    st[ST_BINS] = k
    st[ST_RESAMPLED] = 1.0
    return n_new


@njit(cache=True, nogil=True, inline="always")
def _cholesky4(st, lo, floor2):
    """Lower Cholesky factor lo (4, 4) of the weighted covariance of (x, y, vx, vy) in st, the
    position variances at least floor2, with a tiny ridge (a degenerate cloud, e.g. all standing,
    has no velocity spread)."""
    c = ((max(st[ST_CXX], floor2), st[ST_CXY], st[ST_CXU], st[ST_CXV]),
         (st[ST_CXY], max(st[ST_CYY], floor2), st[ST_CYU], st[ST_CYV]),
         (st[ST_CXU], st[ST_CYU], st[ST_CVXX], st[ST_CUV]),
         (st[ST_CXV], st[ST_CYV], st[ST_CUV], st[ST_CVYY]))
    for i in range(4):
        for j in range(i + 1):
            s = c[i][j]
            for k in range(j):
                s -= lo[i, k] * lo[j, k]
            if i == j:
                lo[i, i] = math.sqrt(max(s, 0.0) + 1e-12)
            else:
                lo[i, j] = s / lo[j, j]
        for j in range(i + 1, 4):
            lo[i, j] = 0.0


@njit(cache=True, nogil=True, fastmath=True)
def _roughen(px, py, vx, vy, mo, n, zr, st, fp, lo):
    """Regularisation after resampling with Liu-West shrinkage: s' = a s + (1 - a) mean + h L z
    for the state s = (x, y, vx, vy), a = sqrt(1 - h**2), L the Cholesky factor of the cloud's
    joint covariance in st, h = rough * n**(-1/6) (Silverman's rule). The jitter fights
    impoverishment and the shrinkage keeps the cloud's mean and covariance, so repeated resampling
    does not inflate it. Position and velocity are jittered together: far to the side of the
    array only bearings are measured well, and range and speed are known only jointly (a cloud
    spread along range must keep speeds that match), so independent jitter would collapse it.
    Standing particles are a component of their own: they keep a zero velocity and are jittered
    and shrunk with their own position moments (ST_SX .. ST_SYY), so that the moving particles'
    spread does not stop a still tag's cloud from shrinking as its blinks average down.

    zr (>= 8n,) uniforms: each jitter is sqrt(6) (u1 + u2 - 1), a triangular kernel of unit
    variance (compact like the optimal Epanechnikov kernel, and a third of the cost of normals);
    lo (4, 4) scratch.
    """
    h = min(fp[FP_ROUGH] * n ** (-1.0 / 6.0), 0.9)
    a = math.sqrt(1.0 - h * h)
    mx = (1.0 - a) * st[ST_X]
    my = (1.0 - a) * st[ST_Y]
    mu = (1.0 - a) * st[ST_VX]
    mv = (1.0 - a) * st[ST_VY]
    # the jitter never shrinks below the covariance floor: a cloud that collapsed onto a few
    # particles is spread again instead of staying collapsed
    _cholesky4(st, lo, fp[FP_COV_FLOOR] ** 2)
    l00 = h * lo[0, 0]
    l10 = h * lo[1, 0]
    l11 = h * lo[1, 1]
    l20 = h * lo[2, 0]
    l21 = h * lo[2, 1]
    l22 = h * lo[2, 2]
    l30 = h * lo[3, 0]
    l31 = h * lo[3, 1]
    l32 = h * lo[3, 2]
    l33 = h * lo[3, 3]
    # the standing component: its own 2 x 2 position factor (at least the floor)
    fl2 = fp[FP_COV_FLOOR] ** 2
    s11 = max(st[ST_SXX], fl2)
    s22 = max(st[ST_SYY], fl2)
    q00 = math.sqrt(s11 + 1e-12)
    q10 = st[ST_SXY] / q00
    q11 = math.sqrt(max(s22 - q10 * q10, 0.0) + 1e-12)
    q00 *= h
    q10 *= h
    q11 *= h
    sx = (1.0 - a) * st[ST_SX]
    sy = (1.0 - a) * st[ST_SY]
    r6 = math.sqrt(6.0)
    for k in range(n):
        z1 = r6 * (zr[8 * k] + zr[8 * k + 1] - 1.0)
        z2 = r6 * (zr[8 * k + 2] + zr[8 * k + 3] - 1.0)
        z3 = r6 * (zr[8 * k + 4] + zr[8 * k + 5] - 1.0)
        z4 = r6 * (zr[8 * k + 6] + zr[8 * k + 7] - 1.0)
        m = 1.0 if mo[k] > 0.0 else 0.0
        px[k] = a * px[k] + m * (mx + l00 * z1) + (1.0 - m) * (sx + q00 * z1)
        py[k] = a * py[k] + m * (my + l10 * z1 + l11 * z2) + (1.0 - m) * (sy + q10 * z1 + q11 * z2)
        vx[k] = m * (a * vx[k] + mu + l20 * z1 + l21 * z2 + l22 * z3)
        vy[k] = m * (a * vy[k] + mv + l30 * z1 + l31 * z2 + l32 * z3 + l33 * z4)


@njit(cache=True, nogil=True)
def _misfit(x, y, tag_z, ants, kwave, alpha, beta, gamma, delta_m, rho, phase, vt, vp, lp):
    """-2 log L per degree of freedom of the position (x, y), leaving out its worst receiver.

    The divergence detector watches this for the best particle: one NLOS receiver (all its pairs
    at the cap) does not raise it, a wrong peak (every receiver somewhat off) does.
    """
    return _misfits(x, y, tag_z, ants, kwave, alpha, beta, gamma, delta_m, rho, phase, vt, vp, lp)[0]


@njit(cache=True, nogil=True)
def _misfits(x, y, tag_z, ants, kwave, alpha, beta, gamma, delta_m, rho, phase, vt, vp, lp):
    """(:func:`_misfit`, the same with every receiver) at (x, y)."""
    nr = ants.shape[0]
    return _misfit_ws(x, y, tag_z, ants, kwave, alpha, beta, gamma, delta_m, rho, phase, vt, vp, lp,
                      np.empty((3, nr, 1)), np.empty((4, max(nr, 1))), np.empty(RESIDUALS_WS_SIZE))


@njit(cache=True, nogil=True)
def _misfit_ws(x, y, tag_z, ants, kwave, alpha, beta, gamma, delta_m, rho, phase, vt, vp, lp,
               work, tmp, ws):
    """:func:`_misfits` with caller-owned scratch: work (3, R, >= 1), tmp (>= 4, >= R), ws."""
    px = tmp[0]
    py = tmp[1]
    px[0] = x
    py[0] = y
    _residuals_ws(px, py, 1, tag_z, ants, kwave, alpha, beta, gamma, delta_m, rho, phase, work, ws)
    return _misfit_at(work, 0, vt, vp, lp, tmp)


@njit(cache=True, nogil=True)
def _misfit_at(work, k, vt, vp, lp, tmp):
    """The misfits of particle k, without its worst receiver and with every receiver, from the
    residuals work (3, R, > k) of :func:`_residuals_ws`; tmp (>= 4, >= R) scratch. A filter step
    takes them from its likelihood pass."""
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
    full /= max(dof, 1.0)
    best = full
    for i in range(nr):
        mt = nt - vt[i]
        mp = npp - vp[i]
        d = max(mt - 1.0, 0.0) + max(mp - 1.0, 0.0)
        if d < 3.0 or (mt < 3.0 and vt[i] > 0.0) or (mp < 3.0 and vp[i] > 0.0):
            continue  # too few receivers left to judge the fit
        c = 2.0 * (((tt - st_[i]) / mt if mt >= 2.0 else 0.0) + ((tp - sp_[i]) / mp if mp >= 2.0 else 0.0))
        best = min(best, c / d)
    return best, full


@njit(cache=True, nogil=True)
def _nis(mx, my, c11, c12, c22, lin):
    """Normalised innovation squared of a blink against the predicted cloud: v' (C + J^-1)^-1 v,
    v = mu - m, with the predicted mean m and covariance C and the blink's linearised likelihood
    lin = (mu, J) (:func:`_linearise`). Chi-squared with 2 degrees of freedom (mean 2) while the
    cloud's spread is honest; larger when the cloud lags the tag (a start, a manoeuvre). Capped
    at 1e4."""
    dj = lin[2] * lin[4] - lin[3] * lin[3]
    if not dj > 0.0:
        return 2.0
    s11 = c11 + lin[4] / dj
    s12 = c12 - lin[3] / dj
    s22 = c22 + lin[2] / dj
    ds = s11 * s22 - s12 * s12
    if not ds > 0.0:
        return 2.0
    v1 = lin[0] - mx
    v2 = lin[1] - my
    return min((s22 * v1 * v1 - 2.0 * s12 * v1 * v2 + s11 * v2 * v2) / ds, 1e4)


@njit(cache=True, nogil=True)
def _pf_step(px, py, vx, vy, mo, logw, pv, rs, fp,
             tag_z, ants, kwave, alpha, beta, gamma, delta_m, rho, phase, vt, vp, lp,
             fs, st, n, dt, guide):
    """One blink: predict by dt (skipped when dt <= 0), weight with the tempered likelihood,
    moments into st, and when the ESS falls below ess_frac * n: resample, resize (KLD), roughen.

    The per-blink scalars n (particles), dt (s) and guide come last, so a caller can keep the rest
    of the arguments in one tuple. With guide (a converged cloud) and dt within one sub-step, the
    positions are drawn from the guided proposal (:func:`_predict_guided`) when the blink's
    likelihood linearises (:func:`_linearise`). Returns the new particle count. rs (4,) uint64 generator state;
    draws, in this order: per predict sub-step 2n normals and 3n uniforms (only when dt > 0),
    2 uniforms (resampler) and 8 n_new uniforms (roughening), only when resampling. lp: the
    likelihood tunables at the estimated noise. fs: scratch buffer (:func:`scratch_size`) for at
    least n_max particles.
    """
    ll, w, tmp, z, u, ws, work, llt, mats, tab, idx, table = _views(fs, ants.shape[0])
    st[ST_RESAMPLED] = 0.0
    st[ST_N] = n
    st[ST_BINS] = 0.0
    st[ST_NIS] = 2.0
    guided = False
    if dt > 0.0:
        lin = mats[3].reshape(NREG * NREG)
        guided = guide and fp[FP_GUIDE_SHARE] > 0.0 and dt <= fp[FP_SUBSTEP] * 1.001
        if guided:
            # the predicted cloud from the last posterior (resampling and roughening keep its
            # moments): mean x + v dt, covariance Cxx + dt (Cxv + Cvx) + dt^2 (Cvv + P) + the
            # walking regime's position spread over dt
            pw = fp[FP_Q + 2] * dt * dt * dt * RB_SXX
            pvv = st[ST_PV]
            c11 = st[ST_CXX] + 2.0 * dt * st[ST_CXU] + dt * dt * (st[ST_CVXX] + pvv) + pw
            c12 = st[ST_CXY] + dt * (st[ST_CXV] + st[ST_CYU]) + dt * dt * st[ST_CUV]
            c22 = st[ST_CYY] + 2.0 * dt * st[ST_CYV] + dt * dt * (st[ST_CVYY] + pvv) + pw
            dc = c11 * c22 - c12 * c12
            guided = dc > 0.0 and _linearise(st[ST_X] + st[ST_VX] * dt, st[ST_Y] + st[ST_VY] * dt, c22 / dc,
                                             -c12 / dc, c11 / dc, tag_z, ants, kwave, alpha, beta, gamma,
                                             delta_m, rho, phase, vt, vp, lp, fp, lin, tmp)
            if guided:
                st[ST_NIS] = _nis(st[ST_X] + st[ST_VX] * dt, st[ST_Y] + st[ST_VY] * dt, c11, c12, c22, lin)
        if guided:
            _transitions(fp, dt, mats, st)
            _fill_normal_into(rs, z, 2 * n)
            _fill_uniform(rs, u, 3 * n)
            _predict_guided(px, py, vx, vy, mo, pv, logw, n, dt, z, u, fp, mats[0], lin, tab)
        else:
            _predict_steps(px, py, vx, vy, mo, pv, n, dt, rs, z, u, fp, mats, st)
    st[ST_GUIDED] = 1.0 if guided else 0.0
    _loglik_split_ws(px, py, n, tag_z, ants, kwave, alpha, beta, gamma, delta_m, rho, phase, vt, vp, lp,
                     work, ll, llt, ws)
    # a guided step put the particles where the likelihood is: a low ESS there means the
    # prediction disagreed with the blink, which is information, not a cloud too coarse for it
    if not _normalise_and_moments(px, py, vx, vy, mo, pv, logw, ll, llt, n, 1.0, w, st, fp, guided):
        _normalise_and_moments(px, py, vx, vy, mo, pv, logw, ll, llt, n, _temper(logw, ll, n, fp, w, guided),
                               w, st, fp)
    # the noise statistic: rho = 2 E[-ll_channel] / nu, 1 on average when the noise is right
    nt = 0.0
    npp = 0.0
    for i in range(vt.shape[0]):
        nt += vt[i]
        npp += vp[i]
    st[ST_NU_T] = nt - 1.0 if nt >= 2.0 else 0.0
    st[ST_NU_P] = npp - 1.0 if npp >= 2.0 else 0.0
    st[ST_RHO_T] = 2.0 * st[ST_RHO_T] / st[ST_NU_T] if nt >= 2.0 else 0.0
    st[ST_RHO_P] = 2.0 * st[ST_RHO_P] / st[ST_NU_P] if npp >= 2.0 else 0.0
    kb = 0
    for k in range(1, n):
        if ll[k] > ll[kb]:
            kb = k
    # from the residuals of the likelihood pass (their bias series differs from an exact
    # evaluation by < 1e-6 rad); tmp is free until the resampler
    st[ST_COST], st[ST_FULL] = _misfit_at(work, kb, vt, vp, lp, tmp)
    if st[ST_ESS] < fp[FP_ESS_FRAC] * n:
        _fill_uniform(rs, u, 2)
        n = _resample(px, py, vx, vy, mo, logw, pv, n, w, u[0], u[1], fp, idx, tmp, table, st)
        _fill_uniform(rs, z, 8 * n)
        _roughen(px, py, vx, vy, mo, n, z, st, fp, mats[1])
    return n


@njit(cache=True, nogil=True)
def _clear_windows(bk):
    """Forget the divergence evidence and empty the fast window."""
    bk[BK_CUSUM] = 0.0
    bk[BK_N_FAST] = 0.0
    bk[BK_LEN_FAST] = 0.0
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
def _push_windows(bk, fp, cost, full):
    """Record a tight blink's misfits.

    The evidence of a diverged cloud is a CUSUM of the misfit with every receiver (full):
    S = max(0, S + min(full, clip) - allowance), once the noise estimate has settled (16
    converged blinks). On the truth the misfit is ~0.8 and S stays
    near zero; a cloud that fits every receiver but one (a point beside the array where one
    receiver is always off) or lags a manoeuvre adds ~1-2 per blink. The clip keeps a single
    NLOS receiver (a different one each time, ~6 % of blinks) from adding more than a little.
    The fast window flags the misfit without the worst receiver above its threshold (a wrong
    phase ambiguity); its median exceeds the threshold exactly when more than half its flags
    are set."""
    kf = int(fp[FP_DIV_FAST_BLINKS])
    if bk[BK_NOISE_N] >= 2.0 * fp[FP_NOISE_WARMUP]:
        # in units of the noise estimate: only once it has settled (a 2x mis-declared noise
        # reads as a misfit of 4 until then)
        bk[BK_CUSUM] = max(0.0, bk[BK_CUSUM] + min(full, fp[FP_DIV_CLIP]) - fp[FP_DIV_COST])
    _push_ring(bk, BK_RING, kf, BK_N_FAST, BK_LEN_FAST, BK_HEAD_FAST,
               1.0 if cost > fp[FP_DIV_FAST_COST] else 0.0)


@njit(cache=True, nogil=True)
def _diverged(bk, fp):
    """Enough evidence of a diverged cloud, or a full fast window whose median misfit is above
    its threshold."""
    kf = fp[FP_DIV_FAST_BLINKS]
    return bk[BK_CUSUM] > fp[FP_DIV_EVIDENCE] or (bk[BK_LEN_FAST] == kf and 2.0 * bk[BK_N_FAST] > kf)


@njit(cache=True, nogil=True)
def _blink_begin(bk, fp, t, nt, npp):
    """What to do with a blink at time t (s) with nt TOAs and npp phases: (action, dt, t_last).

    An ACT_* code, the prediction interval dt (s) and the filter's new last blink time. Changes
    nothing: the caller commits t_last when it goes ahead. Both update paths decide here.
    """
    usable = max(nt, npp) >= fp[FP_MIN_RX]
    t_last = bk[BK_T_LAST]
    if bk[BK_N] == 0.0 or not math.isfinite(t_last):
        return (ACT_SEED if usable else ACT_IGNORE), 0.0, (t if usable else t_last)
    dt = t - t_last
    if dt > fp[FP_GAP_RESEED] or dt < -fp[FP_LATE_TOL]:
        # long silence, or the tag's time base was reset
        return (ACT_SEED if usable else ACT_SEED_IDLE), 0.0, t
    if dt < 0.0:
        dt = 0.0  # a late blink is fused as if simultaneous; time never runs backwards
        t = t_last
    if not usable:
        return ACT_PREDICT, dt, t
    if dt > fp[FP_GAP_GROW]:
        return ACT_GROW, dt, t
    return ACT_FUSE, dt, t


@njit(cache=True, nogil=True)
def _digamma_half(nu):
    """E[log(chi2_nu / nu)] = psi(nu / 2) + log(2 / nu) for integer nu >= 1 (exact sums)."""
    k = int(nu)
    if k % 2 == 0:
        psi = -0.5772156649015329
        for i in range(1, k // 2):
            psi += 1.0 / i
    else:
        psi = -0.5772156649015329 - 2.0 * math.log(2.0)
        for i in range(1, (k - 1) // 2 + 1):
            psi += 2.0 / (2 * i - 1)
    return psi + math.log(2.0 / k)


@njit(cache=True, nogil=True)
def _noise_lp(bk, fp):
    """The likelihood tunables at the estimated noise into bk[BK_LP:] (caps stay in sigmas)."""
    bk[BK_LP] = fp[FP_LP] / bk[BK_NOISE_T]
    bk[BK_LP + 1] = fp[FP_LP + 1]
    bk[BK_LP + 2] = fp[FP_LP + 2] / bk[BK_NOISE_P]
    bk[BK_LP + 3] = fp[FP_LP + 3]


@njit(cache=True, nogil=True)
def _noise_reset(bk, fp):
    """Start the noise estimate at the declared noise (and keep the covariance floor at hand)."""
    bk[BK_FLOOR2] = fp[FP_COV_FLOOR] ** 2
    bk[BK_NOISE_T] = 1.0
    bk[BK_NOISE_P] = 1.0
    bk[BK_NOISE_N] = 0.0
    _noise_lp(bk, fp)


@njit(cache=True, nogil=True)
def _noise_update(bk, fp, st):
    """Fold a converged blink's noise statistics into the estimate (variance scales per channel).

    rho is the posterior mean of the channel's pair sum over its degrees of freedom, in units of
    the noise in use: ~chi2_nu / nu when that noise is right (for a linear-Gaussian model its
    expectation is exactly 1: the EM identity). The estimate moves in the log domain by a
    stochastic-approximation step, gain max(gain, 1 / (k + warmup)) (a running mean at first),
    each step clipped to +-clip so that an NLOS receiver or a bad blink moves it little, and
    bounded to [lo^2, hi^2].
    """
    k = bk[BK_NOISE_N]
    gain = max(fp[FP_NOISE_GAIN], 1.0 / (k + fp[FP_NOISE_WARMUP]))
    c = fp[FP_NOISE_CLIP]
    lo = 2.0 * math.log(fp[FP_NOISE_LO])
    hi = 2.0 * math.log(fp[FP_NOISE_HI])
    for ch in range(2):
        rho = st[ST_RHO_T] if ch == 0 else st[ST_RHO_P]
        nu = st[ST_NU_T] if ch == 0 else st[ST_NU_P]
        i = BK_NOISE_T if ch == 0 else BK_NOISE_P
        if nu < 2.0 or not rho > 0.0:
            continue
        x = math.log(rho) - _digamma_half(nu)
        x = min(max(x, -c), c)
        bk[i] = math.exp(min(max(math.log(bk[i]) + gain * x, lo), hi))
    bk[BK_NOISE_N] = k + 1.0
    _noise_lp(bk, fp)


@njit(cache=True, nogil=True)
def _guide_ok(bk, fp):
    """Whether the next step may use the guided proposal: the cloud has converged to one peak
    (largest sigma below FP_GUIDE_SIGMA, a few blinks after a seed). Wider than the 'tracking'
    threshold: far from the array, and at low rates, the range spread of a converged cloud is
    several cm, and a prior proposal there wastes most particles."""
    return bk[ST_SIGMA] < fp[FP_GUIDE_SIGMA] and bk[BK_SINCE_SEED] >= fp[FP_TRACK_AFTER]


@njit(cache=True, nogil=True)
def _blink_state(bk, fp):
    """The state after a fused blink from the cloud's largest sigma (st) and the counters."""
    st = bk[:ST_SIZE]
    if st[ST_SIGMA] < fp[FP_TRACK_SIGMA] and bk[BK_SINCE_SEED] >= fp[FP_TRACK_AFTER]:
        code = STATE_TRACKING
        bk[BK_LOST] = 0.0
    else:
        code = STATE_LOST if bk[BK_LOST] != 0.0 else STATE_CONVERGING
    bk[BK_STATE] = code
    return code


@njit(cache=True, nogil=True)
def _fix_tuple(bk, fp, code):
    """The fix of the last step. Its covariance starts from the cloud's, P, plus the Monte Carlo
    error of the weighted mean, P / ESS (the error of the reported position is both), plus a floor
    of FP_COV_FLOOR per axis (a few particles that carry all the weight say nothing finer). Two
    doubts widen it, both from the blinks themselves:

    - lag: scaled by the running mean of NIS / 2 (:func:`_nis`) when above 1. A cloud that lags a
      start or a turn sees blinks further from its prediction than its spread allows, blink after
      blink, while its own spread stays tight (covariance matching, as in adaptive Kalman filters);
    - a wrong peak: plus D^2 p on the diagonal, D = FP_COV_PEAK (how far the competing peaks of
      the phase and range ambiguities lie) and p = logistic((m - level) / width) from the running
      mean m of the best particle's misfit (-2 log L per degree of freedom, every receiver, ~0.8
      on the truth). A cloud on a wrong peak beside the array fits every receiver a little
      worse, blink after blink, without a misfit large enough to re-seed yet.
    """
    st = bk[:ST_SIZE]
    lam = max(bk[BK_NIS_EW], 1.0)
    f = lam * (1.0 + 1.0 / max(st[ST_ESS], 1.0))
    z = (bk[BK_MISFIT_EW] - fp[FP_COV_MISFIT_LEVEL]) / fp[FP_COV_MISFIT_WIDTH]
    peak = fp[FP_COV_PEAK] ** 2 / (1.0 + math.exp(-min(max(z, -50.0), 50.0)))
    fl = lam * bk[BK_FLOOR2] + peak  # BK_FLOOR2: FP_COV_FLOOR squared (set with the noise estimate)
    return (code, st[ST_X], st[ST_Y], st[ST_VX], st[ST_VY], f * st[ST_CXX] + fl, f * st[ST_CXY],
            f * st[ST_CYY] + fl, st[ST_P_STATIC])


@njit(cache=True, nogil=True)
def _doubt_reset(bk):
    """No doubt yet: innovation as expected, misfit as on the truth."""
    bk[BK_NIS_EW] = 1.0
    bk[BK_MISFIT_EW] = 0.8


@njit(cache=True, nogil=True)
def _doubt_update(bk, fp):
    """Fold the last step's innovation (ST_NIS) and misfit (ST_FULL, clipped at FP_DIV_CLIP) into
    the running means that widen the reported covariance (:func:`_fix_tuple`)."""
    g = fp[FP_COV_NIS_GAIN]
    bk[BK_NIS_EW] += g * (0.5 * bk[ST_NIS] - bk[BK_NIS_EW])
    g = fp[FP_COV_MISFIT_GAIN]
    bk[BK_MISFIT_EW] += g * (min(bk[ST_FULL], fp[FP_DIV_CLIP]) - bk[BK_MISFIT_EW])


@njit(cache=True, nogil=True)
def _blink_end(bk, fp, n):
    """After a step that left n particles: counters, the covariance's doubt, divergence windows,
    state, noise estimate.

    Returns (code, x, y, vx, vy, cxx, cxy, cyy, p_static): a STATE_* code with the fix's mean
    (m, m/s), covariance (m^2) and standing weight, or UPDATE_RESEED / UPDATE_RESEED_KEEP when
    the caller must re-seed. The fused kernel and the general path both end every blink here.
    """
    st = bk[:ST_SIZE]
    bk[BK_N] = n
    bk[BK_SINCE_SEED] += 1.0
    cost = st[ST_COST]
    bk[BK_COST] = cost
    _doubt_update(bk, fp)
    if st[ST_SIGMA] < fp[FP_TRACK_SIGMA]:
        _push_windows(bk, fp, cost, st[ST_FULL])
        bk[BK_LOOSE] = 0.0
    else:
        _clear_windows(bk)
        bk[BK_LOOSE] += 1.0
    if _diverged(bk, fp):
        return _fix_tuple(bk, fp, UPDATE_RESEED_KEEP)
    if bk[BK_LOOSE] > fp[FP_CONVERGE_MAX]:
        return _fix_tuple(bk, fp, UPDATE_RESEED)
    code = _blink_state(bk, fp)
    # only blinks that fit like noise: a wrong ambiguity or a wrong model (an uncalibrated
    # receiver) must be found by the divergence rules, not absorbed into the noise estimate
    if code == STATE_TRACKING and st[ST_BETA] == 1.0 and cost <= fp[FP_DIV_FAST_COST]:
        _noise_update(bk, fp, st)
    return _fix_tuple(bk, fp, code)


@njit(cache=True, nogil=True)
def _blink_restart(bk, fp, n):
    """After the re-seeded cloud fused the blink that diverged: counters and state."""
    bk[BK_N] = n
    bk[BK_SINCE_SEED] = 1.0
    bk[BK_LOOSE] = 0.0
    bk[BK_LOST] = 1.0
    bk[BK_COST] = bk[ST_COST]
    return _fix_tuple(bk, fp, _blink_state(bk, fp))


_F8 = types.float64
_C1 = types.Array(_F8, 1, "C")
_C2 = types.Array(_F8, 2, "C")
UPDATE_SIGNATURE = types.Tuple((types.int64,) + (_F8,) * 8)(
    _C1, _C1, _F8, _C2, types.Array(types.uint64, 1, "C"), _C1, _C1, _C1)
"""The one compiled form of :func:`_pf_update`: other argument types raise TypeError instead of
compiling a second specialisation (the caller converts and retries through the general path)."""


@njit(UPDATE_SIGNATURE, cache=True, nogil=True)
def _pf_update(toa, phase, t, state, rs, pk, bk, fs):
    """One plain blink of a running filter, start to finish: check and pack it, decide
    (:func:`_blink_begin`), step the cloud, end the blink (:func:`_blink_end`).

    toa (R,) s and phase (R,) rad (NaN = missed), t (s); state (7, cap) rows px, py, vx, vy, mo,
    logw, pv; rs (4,) generator state; pk the model (:func:`model_size`): fp (FP_SIZE,), bias rows
    (4, R) alpha, beta, gamma, delta_m of ModelArrays, antennas (R, 3) m; bk the bookkeeping
    (BK_*, st in its first ST_SIZE entries, the packed blink in its last 4 R); fs scratch for
    >= cap particles. Few arguments: each array costs ~100 ns of dispatch from Python.
    Returns :func:`_blink_end`'s tuple, or UPDATE_SLOW with nothing changed for everything that
    is not a plain blink of a running filter: bad input, the first blink, a gap longer than
    gap_grow_after_s, too few receivers, a capacity to adjust.
    """
    slow = (UPDATE_SLOW, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    nr = (pk.shape[0] - FP_SIZE) // 7
    fp = pk[:FP_SIZE]
    bias = pk[FP_SIZE:FP_SIZE + 4 * nr].reshape((4, nr))
    ants = pk[FP_SIZE + 4 * nr:FP_SIZE + 7 * nr].reshape((nr, 3))
    cap = state.shape[1]
    n = int(bk[BK_N])
    if toa.shape[0] != nr or phase.shape[0] != nr or not math.isfinite(t) or n == 0 \
            or _scratch_cap(fs, nr) < cap:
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
    if nt < 0:
        return slow
    act, dt, t_last = _blink_begin(bk, fp, t, nt, npp)
    if act != ACT_FUSE:
        return slow
    bk[BK_T_LAST] = t_last
    n = _pf_step(state[0], state[1], state[2], state[3], state[4], state[5], state[6], rs, fp, fp[FP_TAG_Z],
                 ants, fp[FP_KWAVE], bias[0], bias[1], bias[2], bias[3], rho, ph, vt, vp,
                 bk[BK_LP:BK_LP + LP_SIZE], fs, bk[:ST_SIZE], n, dt, _guide_ok(bk, fp))
    return _blink_end(bk, fp, n)
