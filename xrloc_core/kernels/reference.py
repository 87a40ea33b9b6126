"""The filter step of :mod:`.pf` in plain numpy: same algorithm, same draws, no numba maths.

It exists to check the kernels (tests compare both on the same generator state) and to measure
what numba buys (``xrloc bench core``). Random numbers come from the same xoshiro256** stream
(:mod:`.rng`) in the same order, so a step here and a kernel step from equal inputs agree up to
floating-point rounding. Array arguments are modified in place like the kernel's. The maths is
written out again from the formulas in :mod:`.pf`'s docstrings (matrix exponential by eigen-
decomposition, 2 x 2 algebra with numpy.linalg), not transcribed from the kernels' loops.
"""

from __future__ import annotations

import math

import numpy as np

from . import pf
from .likelihood import BIAS_MIN_DISTANCE_M
from .rng import _fill_normal_into, _fill_uniform

TWO_PI = 2.0 * math.pi


def loglik_split(px: np.ndarray, py: np.ndarray, tag_z: float, ants: np.ndarray, kwave: float,
                 alpha: np.ndarray, beta: np.ndarray, gamma: np.ndarray, delta_m: np.ndarray,
                 rho: np.ndarray, phase: np.ndarray, vt: np.ndarray, vp: np.ndarray, lp: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Robust log-likelihood (n,) of particles px, py (n,) and its TDoA part (n,) - vectorised
    over particles and pairs."""
    d = np.sqrt((px[:, None] - ants[None, :, 0]) ** 2 + (py[:, None] - ants[None, :, 1]) ** 2
                + (tag_z - ants[None, :, 2]) ** 2)
    rt = rho - d - delta_m
    db = np.maximum(d, BIAS_MIN_DISTANCE_M)
    rp = phase - kwave * d - alpha - beta * db ** gamma
    c = np.cos(rp)
    s = np.sin(rp)
    nr = len(ants)
    i, j = np.triu_indices(nr, 1)
    lt = np.zeros(len(px))
    lph = np.zeros(len(px))
    nt = vt.sum()
    if nt >= 2:
        ok = (vt[i] > 0) & (vt[j] > 0)
        e = rt[:, i[ok]] - rt[:, j[ok]]
        lt -= np.minimum(e * e * lp[0], lp[1]).sum(axis=1) / nt
    npp = vp.sum()
    if npp >= 2:
        ok = (vp[i] > 0) & (vp[j] > 0)
        q = (1.0 - c[:, i[ok]] * c[:, j[ok]] - s[:, i[ok]] * s[:, j[ok]]) * lp[2]
        lph -= np.minimum(q, lp[3]).sum(axis=1) / npp
    return lt + lph, lt


def loglik(*args) -> np.ndarray:
    """Robust log-likelihood (n,) (arguments as :func:`loglik_split`)."""
    return loglik_split(*args)[0]


def _ess(logw: np.ndarray, ll: np.ndarray, beta: float, stride: int = 1) -> float:
    a = (logw + beta * ll)[::stride]
    e = np.exp(a - a.max())
    return float(e.sum() ** 2 / (e * e).sum()) * len(ll) / len(a)


def _temper(logw: np.ndarray, ll: np.ndarray, fp: np.ndarray, guided: bool) -> float:
    n = len(ll)
    target = (fp[pf.FP_TEMPER_GUIDED] if guided else fp[pf.FP_TEMPER_FRAC]) * n
    if _ess(logw, ll, 1.0) >= target:
        return 1.0
    stride = max(1, n // pf.TEMPER_SAMPLE)
    lo = math.log(fp[pf.FP_BETA_MIN])
    hi = 0.0
    if _ess(logw, ll, math.exp(lo), stride) < target:
        return math.exp(lo)
    for _ in range(pf.TEMPER_STEPS):
        mid = 0.5 * (lo + hi)
        if _ess(logw, ll, math.exp(mid), stride) >= target:
            lo = mid
        else:
            hi = mid
    if stride > 1 and _ess(logw, ll, math.exp(lo)) < target:   # checked on every particle
        lo, hi = math.log(fp[pf.FP_BETA_MIN]), lo
        for _ in range(pf.TEMPER_STEPS):
            mid = 0.5 * (lo + hi)
            if _ess(logw, ll, math.exp(mid)) >= target:
                lo = mid
            else:
                hi = mid
    return math.exp(lo)


def transitions(fp: np.ndarray, h: float) -> np.ndarray:
    """Cumulative regime transition probabilities (NREG, NREG) over h rounded to the 0.1 % grid:
    exp(G h) by eigendecomposition of the generator G."""
    hq = math.exp(math.floor(1000.0 * math.log(h) + 0.5) / 1000.0)
    g = fp[pf.FP_GEN:pf.FP_GEN + pf.NREG * pf.NREG].reshape(pf.NREG, pf.NREG)
    lam, vec = np.linalg.eig(g * hq)
    t = np.real(vec @ np.diag(np.exp(lam)) @ np.linalg.inv(vec))
    cum = np.cumsum(t, axis=1)
    cum[:, -1] = 2.0
    return cum


def _regimes(mo: np.ndarray, um: np.ndarray, cum: np.ndarray) -> np.ndarray:
    rows = cum[mo.astype(np.int64)]
    return (um[:len(mo), None] >= rows[:, :pf.NREG - 1]).sum(axis=1)


def _walls(x, y, u, v, fp):
    rf = (np.arange(len(x)) & 1).astype(float)
    x0, x1, y0, y1 = fp[pf.FP_XMIN], fp[pf.FP_XMAX], fp[pf.FP_YMIN], fp[pf.FP_YMAX]
    u = np.where(x < x0, np.maximum(u, 0) + rf * np.maximum(-u, 0),
                 np.where(x > x1, np.minimum(u, 0) - rf * np.maximum(u, 0), u))
    x = np.where(x < x0, x0 + rf * (x0 - x), np.where(x > x1, x1 - rf * (x - x1), x))
    v = np.where(y < y0, np.maximum(v, 0) + rf * np.maximum(-v, 0),
                 np.where(y > y1, np.minimum(v, 0) - rf * np.maximum(v, 0), v))
    y = np.where(y < y0, y0 + rf * (y0 - y), np.where(y > y1, y1 - rf * (y - y1), y))
    return np.clip(x, x0, x1), np.clip(y, y0, y1), u, v


def _turn(px, py, u, v, h, ut, fp):
    """Turns before a wall (:func:`.pf._turn`): the turn point uniform over the distance left
    within the zone, reached after tau = ut d / s; odd particles turn back, even ones stop there.
    ut (2n,) uniforms, two per particle. Returns (mean velocity over h, velocity after) per axis."""
    zone = fp[pf.FP_WALL_ZONE]
    rf = (np.arange(len(px)) & 1).astype(float)
    out = []
    for pos, vel, lo, hi, uu in ((px, u, fp[pf.FP_XMIN], fp[pf.FP_XMAX], ut[0::2]),
                                 (py, v, fp[pf.FP_YMIN], fp[pf.FP_YMAX], ut[1::2])):
        d = np.maximum(np.where(vel < 0, pos - lo, hi - pos), 0.0)
        s = np.abs(vel)
        turn = (d < zone) & (uu * d < s * h)
        tau = np.where(turn, uu * d / np.where(turn, s, 1.0), h)
        out.append((vel * (tau - rf * (h - tau)) / h, np.where(turn, -rf * vel, vel)))
    (mu, u1), (mv, v1) = out
    return mu, mv, u1, v1


def _motion(nr_: np.ndarray, fp: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per particle: Sxx, Sxv and the steady-state P of its new regime (P = q h / sqrt 12)."""
    q = np.where(nr_ > 0, fp[pf.FP_Q + nr_], 0.0)
    p = q * h / math.sqrt(12.0)
    sxx = p * h * h + q * h ** 3 / 3.0
    sxv = p * h + q * h * h / 2.0
    return sxx, sxv, p


def _cap(u, v, fp):
    sp = np.hypot(u, v)
    c = np.where(sp > fp[pf.FP_V_MAX], fp[pf.FP_V_MAX] / np.maximum(sp, 1e-300), 1.0)
    return u * c, v * c


def predict(px, py, vx, vy, mo, pv, h, za, um, fp, cum) -> None:
    """numpy twin of :func:`.pf._predict` (one step of h seconds)."""
    r = mo.astype(np.int64)
    nr_ = _regimes(mo, um, cum)
    moving = (nr_ > 0) & (r > 0)
    sxx, sxv, p = _motion(nr_, fp, h)
    n = len(px)
    m0, n0, u0, v0 = _turn(px, py, np.where(moving, vx, 0.0), np.where(moving, vy, 0.0), h, um[n:3 * n], fp)
    dx = np.sqrt(sxx) * za[0::2][:len(px)]
    dy = np.sqrt(sxx) * za[1::2][:len(px)]
    gain = np.divide(sxv, sxx, out=np.zeros_like(sxx), where=sxx > 0)
    u, v = _cap(u0 + gain * dx, v0 + gain * dy, fp)
    x, y, u, v = _walls(px + m0 * h + dx, py + n0 * h + dy, u, v, fp)
    px[:], py[:], vx[:], vy[:], pv[:], mo[:] = x, y, u, v, p, nr_


def linearise(x: float, y: float, w: np.ndarray, tag_z, ants, kwave, alpha, beta, gamma, delta_m, rho, phase,
              vt, vp, lp, fp) -> np.ndarray | None:
    """numpy twin of :func:`.pf._linearise`: (mx, my, j11, j12, j22) or None. w (2, 2) the
    predicted cloud's information."""
    x0 = np.array([x, y])
    pos = x0.copy()
    cov = np.linalg.inv(w)
    max_step2 = max(fp[pf.FP_GUIDE_MAX_STEP] ** 2, 16.0 * np.linalg.eigvalsh(cov)[-1])
    s_t = 1.0 / math.sqrt(2.0 * lp[0])
    s_p = 1.0 / math.sqrt(lp[2])
    jm = g = None
    for it in range(pf.GUIDE_ITERATIONS + 1):
        diff = np.array([pos[0] - ants[:, 0], pos[1] - ants[:, 1], tag_z - ants[:, 2]]).T
        d = np.linalg.norm(diff, axis=1)
        grad = diff[:, :2] / d[:, None]
        db = np.maximum(d, BIAS_MIN_DISTANCE_M)
        b = np.where(beta != 0, beta * db ** gamma, 0.0)
        res = [rho - delta_m - d, phase - alpha - kwave * d - b]
        slope = [np.ones(len(d)), kwave + np.where(d > BIAS_MIN_DISTANCE_M, b * gamma / db, 0.0)]
        lim = fp[pf.FP_GUIDE_OUTLIER] if it > 0 else np.inf
        jm = np.zeros((2, 2))
        g = np.zeros(2)
        for ch, (valid, sig) in enumerate(((vt > 0, s_t), (vp > 0, s_p))):
            if valid.sum() < 3:
                continue
            r = res[ch][valid]
            ref = r.mean() if ch == 0 else math.atan2(np.sin(r).sum(), np.cos(r).sum())
            c = r - ref if ch == 0 else (r - ref + math.pi) % TWO_PI - math.pi
            keep = np.abs(c) <= lim * sig
            if keep.sum() < 3 or keep.sum() < valid.sum() - 1:
                return None
            ref += c[keep].mean()
            c = r - ref if ch == 0 else (r - ref + math.pi) % TWO_PI - math.pi
            keep = np.abs(c) <= lim * sig
            uu = -(slope[ch][valid] * grad[valid].T).T[keep]          # dc/dp (k, 2)
            uc = uu - uu.mean(axis=0)
            jm += uc.T @ uc / sig ** 2
            g -= uc.T @ c[keep] / sig ** 2
        if np.linalg.det(jm) <= 1e-12 * np.trace(jm) ** 2 or np.trace(jm) <= 0:
            return None
        if it == pf.GUIDE_ITERATIONS:
            break
        step = np.linalg.solve(jm + w, g - w @ (pos - x0))
        if step @ step < 1e-10:
            break
        pos = pos + step
        if np.sum((pos - x0) ** 2) > max_step2:
            return None
    mean = pos + np.linalg.solve(jm, g)
    return np.array([mean[0], mean[1], jm[0, 0], jm[0, 1], jm[1, 1]])


def predict_guided(px, py, vx, vy, mo, pv, logw, h, za, um, fp, cum, lin) -> None:
    """numpy twin of :func:`.pf._predict_guided`: per particle and regime r, prior N(m_r, S_r I)
    of the new position; the guided share draws its regime in proportion to T(r_old, r) p~_r and
    its position from N(m + S B^-1 J (mu - m), S B^-1), with the log weight correction
    log sum_r T p~_r - log L~(x); the rest draws both from the prior."""
    n = len(px)
    r_old = mo.astype(np.int64)
    was = r_old > 0
    jm = np.array([[lin[2], lin[3]], [lin[3], lin[4]]]) / fp[pf.FP_GUIDE_INFLATION]
    mu = lin[:2]
    share = math.floor(16.0 * fp[pf.FP_GUIDE_SHARE] + 0.5)
    guided = ((np.arange(n) & 15) + 0.5) < share
    eye = np.eye(2)
    # the mean velocity over the step of a particle that moves on (a turn before a wall)
    m0, n0, u1, v1 = _turn(px, py, np.where(was, vx, 0.0), np.where(was, vy, 0.0), h, um[n:3 * n], fp)
    stay = np.column_stack([px, py])
    move = stay + h * np.column_stack([m0, n0])
    # the regime: from the prior, or (guided) in proportion to T(r_old, r) p~_r
    trans = np.diff(np.concatenate([np.zeros((pf.NREG, 1)), cum[:, :-1], np.ones((pf.NREG, 1))], axis=1), axis=1)
    lq = np.empty((n, pf.NREG))
    for r in range(pf.NREG):
        q = fp[pf.FP_Q + r] if r > 0 else 0.0
        sxx = q * h ** 3 * (1.0 / 3.0 + 1.0 / math.sqrt(12.0))
        d = mu - (move if r > 0 else stay)
        d = np.where(was[:, None] | (r == 0), d, mu - stay)
        f = np.linalg.inv(np.linalg.inv(jm) + sxx * eye)
        lq[:, r] = (np.log(np.maximum(trans[r_old, r], 1e-300)) - 0.5 * np.log(np.linalg.det(eye + sxx * jm))
                    - 0.5 * np.einsum("ni,ij,nj->n", d, f, d))
    lm = lq.max(axis=1)
    e = np.exp(lq - lm[:, None])
    tot = e.sum(axis=1)
    ce = np.cumsum(e, axis=1)
    ng = (um[:n, None] * tot[:, None] >= ce[:, :pf.NREG - 1]).sum(axis=1)
    nr_ = np.where(guided, ng, _regimes(mo, um, cum))
    moving = (nr_ > 0) & was
    sxx, sxv, p = _motion(nr_, fp, h)
    m = np.where(moving[:, None], move, stay)
    u0 = np.where(moving, u1, 0.0)
    v0 = np.where(moving, v1, 0.0)
    z = np.column_stack([za[0:2 * n:2], za[1:2 * n:2]])
    # batched 2 x 2 algebra over the particles: B = I + S J, cov = S B^-1, mean = m + cov J (mu - m)
    bm = eye + sxx[:, None, None] * jm
    cov = sxx[:, None, None] * np.linalg.inv(bm)
    d = mu - m
    mean = m + np.einsum("nij,jk,nk->ni", cov, jm, d)
    lo = np.zeros((n, 2, 2))
    pos = sxx > 0
    lo[pos] = np.linalg.cholesky(cov[pos])
    new = np.where(guided[:, None], mean + np.einsum("nij,nj->ni", lo, z), m + np.sqrt(sxx)[:, None] * z)
    e = new - mu
    corr = np.where(guided, 0.5 * np.einsum("ni,ij,nj->n", e, jm, e) + lm + np.log(tot), 0.0)
    logw += corr
    gain = np.divide(sxv, sxx, out=np.zeros_like(sxx), where=sxx > 0)
    u, v = _cap(u0 + gain * (new[:, 0] - m[:, 0]), v0 + gain * (new[:, 1] - m[:, 1]), fp)
    x, y, u, v = _walls(new[:, 0], new[:, 1], u, v, fp)
    px[:], py[:], vx[:], vy[:], pv[:], mo[:] = x, y, u, v, p, nr_


def _predicted_information(st: np.ndarray, fp: np.ndarray, dt: float) -> np.ndarray:
    c = np.array([[st[pf.ST_CXX], st[pf.ST_CXY]], [st[pf.ST_CXY], st[pf.ST_CYY]]])
    cxv = np.array([[st[pf.ST_CXU], st[pf.ST_CXV]], [st[pf.ST_CYU], st[pf.ST_CYV]]])
    cvv = np.array([[st[pf.ST_CVXX], st[pf.ST_CUV]], [st[pf.ST_CUV], st[pf.ST_CVYY]]]) + st[pf.ST_PV] * np.eye(2)
    pw = fp[pf.FP_Q + 2] * dt ** 3 * (1.0 / 3.0 + 1.0 / math.sqrt(12.0))
    pred = c + dt * (cxv + cxv.T) + dt * dt * cvv + pw * np.eye(2)
    return np.linalg.inv(pred)


def step(px: np.ndarray, py: np.ndarray, vx: np.ndarray, vy: np.ndarray, mo: np.ndarray,
         logw: np.ndarray, pv: np.ndarray, n: int, dt: float, guide: bool, rs: np.ndarray, fp: np.ndarray,
         tag_z: float, ants: np.ndarray, kwave: float, alpha: np.ndarray, beta: np.ndarray, gamma: np.ndarray,
         delta_m: np.ndarray, rho: np.ndarray, phase: np.ndarray, vt: np.ndarray, vp: np.ndarray,
         lp: np.ndarray, st: np.ndarray) -> int:
    """numpy twin of :func:`.pf._pf_step`: the same quantities, without the kernel's scratch
    arrays, with n, dt and guide after the particle arrays. st must hold the last step's
    results (the guided proposal starts from them)."""
    st[pf.ST_RESAMPLED] = 0.0
    st[pf.ST_N] = n
    st[pf.ST_BINS] = 0.0
    st[pf.ST_NIS] = 2.0
    P = [a[:n] for a in (px, py, vx, vy, mo, pv)]
    guided = False
    if dt > 0.0:
        lin = None
        if guide and fp[pf.FP_GUIDE_SHARE] > 0.0 and dt <= fp[pf.FP_SUBSTEP] * 1.001:
            w = _predicted_information(st, fp, dt)
            lin = linearise(st[pf.ST_X] + st[pf.ST_VX] * dt, st[pf.ST_Y] + st[pf.ST_VY] * dt, w, tag_z, ants,
                            kwave, alpha, beta, gamma, delta_m, rho, phase, vt, vp, lp, fp)
        if lin is not None:
            guided = True
            # the blink's normalised innovation against the predicted cloud
            v = lin[:2] - [st[pf.ST_X] + st[pf.ST_VX] * dt, st[pf.ST_Y] + st[pf.ST_VY] * dt]
            jm = np.array([[lin[2], lin[3]], [lin[3], lin[4]]])
            st[pf.ST_NIS] = min(float(v @ np.linalg.solve(np.linalg.inv(w) + np.linalg.inv(jm), v)), 1e4)
            cum = transitions(fp, dt)
            za = np.empty(2 * n + 2)
            um = np.empty(3 * n)
            _fill_normal_into(rs, za, 2 * n)
            _fill_uniform(rs, um, 3 * n)
            lw = logw[:n].copy()
            predict_guided(*P[:5], P[5], lw, dt, za, um, fp, cum, lin)
            logw[:n] = lw
        else:
            ns = max(1, int(math.ceil(dt / fp[pf.FP_SUBSTEP] - 1e-3)))
            h = dt / ns
            cum = transitions(fp, h)
            for _ in range(ns):
                za = np.empty(2 * n + 2)
                um = np.empty(3 * n)
                _fill_normal_into(rs, za, 2 * n)
                _fill_uniform(rs, um, 3 * n)
                predict(*P, h, za, um, fp, cum)
    st[pf.ST_GUIDED] = 1.0 if guided else 0.0
    x, y, u, v, m, pvv = P
    ll, llt = loglik_split(x, y, tag_z, ants, kwave, alpha, beta, gamma, delta_m, rho, phase, vt, vp, lp)
    b = _temper(logw[:n], ll, fp, guided)
    lw = logw[:n] + b * ll
    mx = lw.max()
    lw -= mx + math.log(np.exp(lw - mx).sum())
    w = np.exp(lw)
    w /= w.sum()
    logw[:n] = lw
    s4 = np.column_stack([x, y, u, v])
    mean = w @ s4
    d4 = s4 - mean
    cov = (d4 * w[:, None]).T @ d4
    st[[pf.ST_X, pf.ST_Y, pf.ST_VX, pf.ST_VY]] = mean
    st[pf.ST_CXX], st[pf.ST_CXY], st[pf.ST_CYY] = cov[0, 0], cov[0, 1], cov[1, 1]
    st[pf.ST_CVXX], st[pf.ST_CVYY], st[pf.ST_CUV] = cov[2, 2], cov[3, 3], cov[2, 3]
    st[pf.ST_CXU], st[pf.ST_CXV], st[pf.ST_CYU], st[pf.ST_CYV] = cov[0, 2], cov[0, 3], cov[1, 2], cov[1, 3]
    st[pf.ST_ESS] = 1.0 / (w @ w)
    st[pf.ST_LL_BEST] = ll.max()
    st[pf.ST_BETA] = b
    st[pf.ST_P_STATIC] = w @ (m == 0)
    standing = m == 0
    if st[pf.ST_P_STATIC] > 1e-12:
        ws = w * standing / st[pf.ST_P_STATIC]
        ms = ws @ s4[:, :2]
        ds = s4[:, :2] - ms
        cs = (ds * ws[:, None]).T @ ds
    else:
        ms, cs = mean[:2], cov[:2, :2]
    st[pf.ST_SX], st[pf.ST_SY] = ms
    st[pf.ST_SXX], st[pf.ST_SXY], st[pf.ST_SYY] = cs[0, 0], cs[0, 1], cs[1, 1]
    st[pf.ST_PV] = w @ pvv
    nt, npp = vt.sum(), vp.sum()
    st[pf.ST_NU_T] = nt - 1.0 if nt >= 2 else 0.0
    st[pf.ST_NU_P] = npp - 1.0 if npp >= 2 else 0.0
    st[pf.ST_RHO_T] = -2.0 * (w @ llt) / st[pf.ST_NU_T] if nt >= 2 else 0.0
    st[pf.ST_RHO_P] = -2.0 * (w @ (ll - llt)) / st[pf.ST_NU_P] if npp >= 2 else 0.0
    st[pf.ST_SIGMA] = math.sqrt(max(np.linalg.eigvalsh(cov[:2, :2])[1], 0.0))
    kb = int(np.argmax(ll))
    st[pf.ST_COST], st[pf.ST_FULL] = pf._misfits(x[kb], y[kb], tag_z, ants, kwave, alpha, beta, gamma, delta_m,
                                                 rho, phase, vt, vp, lp)
    if st[pf.ST_ESS] >= fp[pf.FP_ESS_FRAC] * n:
        return n
    ur = np.empty(2)
    _fill_uniform(rs, ur, 2)
    cum = np.cumsum(w)
    idx = np.minimum(np.searchsorted(cum, (np.arange(n) + ur[0]) / n, side="left"), n - 1)
    res = [a[idx] for a in (x, y, u, v, m, pvv)]
    inv = 1.0 / fp[pf.FP_KLD_BIN]
    keys = np.floor(res[0] * inv).astype(np.int64) * 1_000_003 + np.floor(res[1] * inv).astype(np.int64)
    k = len(np.unique(keys))
    if k < 2:
        want = 1.0
    else:
        a = 2.0 / (9.0 * (k - 1))
        want = (k - 1) / (2.0 * fp[pf.FP_KLD_EPS]) * (1.0 - a + math.sqrt(a) * fp[pf.FP_KLD_Z]) ** 3
    n_new = min(max(int(math.ceil(want)), int(fp[pf.FP_N_MIN])), int(fp[pf.FP_N_MAX]))
    sel = np.minimum(((np.arange(n_new) + ur[1]) * n / n_new).astype(np.int64), n - 1)
    x, y, u, v, m, pvv = (r[sel] for r in res)
    zr = np.empty(8 * n_new)
    _fill_uniform(rs, zr, 8 * n_new)
    zr = math.sqrt(6.0) * (zr[0::2] + zr[1::2] - 1.0)  # triangular kernel, unit variance
    h = min(fp[pf.FP_ROUGH] * n_new ** (-1.0 / 6.0), 0.9)
    a = math.sqrt(1.0 - h * h)
    fl = fp[pf.FP_COV_FLOOR] ** 2
    cr = cov.copy()
    cr[0, 0], cr[1, 1] = max(cr[0, 0], fl), max(cr[1, 1], fl)
    lo = np.linalg.cholesky(cr + 1e-12 * np.eye(4))
    jit = (lo @ np.column_stack([zr[0::4], zr[1::4], zr[2::4], zr[3::4]]).T).T * h
    moving = (m > 0).astype(float)
    # standing particles: their own position moments
    csr = np.array([[max(cs[0, 0], fl), cs[0, 1]], [cs[0, 1], max(cs[1, 1], fl)]])
    los = np.linalg.cholesky(csr + 1e-12 * np.eye(2))
    jit_s = (los @ np.column_stack([zr[0::4], zr[1::4]]).T).T * h
    px[:n_new] = a * x + moving * ((1 - a) * mean[0] + jit[:, 0]) + (1 - moving) * ((1 - a) * ms[0] + jit_s[:, 0])
    py[:n_new] = a * y + moving * ((1 - a) * mean[1] + jit[:, 1]) + (1 - moving) * ((1 - a) * ms[1] + jit_s[:, 1])
    vx[:n_new] = moving * (a * u + (1 - a) * mean[2] + jit[:, 2])
    vy[:n_new] = moving * (a * v + (1 - a) * mean[3] + jit[:, 3])
    mo[:n_new] = m
    pv[:n_new] = pvv
    logw[:n_new] = -math.log(n_new)
    st[pf.ST_N] = n_new
    st[pf.ST_BINS] = k
    st[pf.ST_RESAMPLED] = 1.0
    return n_new
