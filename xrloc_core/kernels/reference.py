"""The filter step of :mod:`.pf` in plain numpy: same algorithm, same draws, no numba maths.

It exists to check the kernels (tests compare both on the same generator state) and to measure
what numba buys (``xrloc bench core``). Random numbers come from the same xoshiro256** stream
(:mod:`.rng`) in the same order, so a step here and a kernel step from equal inputs agree up to
floating-point rounding. Array arguments are modified in place like the kernel's.
"""

from __future__ import annotations

import math

import numpy as np

from . import pf
from .rng import _fill_normal, _fill_uniform


def loglik(px: np.ndarray, py: np.ndarray, tag_z: float, ants: np.ndarray, kwave: float,
           alpha: np.ndarray, beta: np.ndarray, gamma: np.ndarray, delta_m: np.ndarray,
           rho: np.ndarray, phase: np.ndarray, vt: np.ndarray, vp: np.ndarray, lp: np.ndarray
           ) -> np.ndarray:
    """Robust log-likelihood (n,) of particles px, py (n,) - vectorised over particles and pairs."""
    d = np.sqrt((px[:, None] - ants[None, :, 0]) ** 2 + (py[:, None] - ants[None, :, 1]) ** 2
                + (tag_z - ants[None, :, 2]) ** 2)
    rt = rho - d - delta_m
    db = np.maximum(d, 0.05 * 2.0 / 3.0)  # BIAS_MIN_DISTANCE_M of the kernel
    rp = phase - kwave * d - alpha - beta * db ** gamma
    c = np.cos(rp)
    s = np.sin(rp)
    nr = len(ants)
    i, j = np.triu_indices(nr, 1)
    out = np.zeros(len(px))
    nt = vt.sum()
    if nt >= 2:
        ok = (vt[i] > 0) & (vt[j] > 0)
        e = rt[:, i[ok]] - rt[:, j[ok]]
        out -= np.minimum(e * e * lp[0], lp[1]).sum(axis=1) / nt
    npp = vp.sum()
    if npp >= 2:
        ok = (vp[i] > 0) & (vp[j] > 0)
        q = (1.0 - c[:, i[ok]] * c[:, j[ok]] - s[:, i[ok]] * s[:, j[ok]]) * lp[2]
        out -= np.minimum(q, lp[3]).sum(axis=1) / npp
    return out


def _ess(logw: np.ndarray, ll: np.ndarray, beta: float, stride: int = 1) -> float:
    a = (logw + beta * ll)[::stride]
    e = np.exp(a - a.max())
    return float(e.sum() ** 2 / (e * e).sum()) * len(ll) / len(a)


def _temper(logw: np.ndarray, ll: np.ndarray, fp: np.ndarray) -> float:
    n = len(ll)
    target = fp[pf.FP_TEMPER_FRAC] * n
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
    return math.exp(lo)


def _predict(px, py, vx, vy, mo, dt, za, um, fp) -> None:
    moving = mo > 0
    stop = moving & (um < fp[pf.FP_P_STOP])
    start = ~moving & (um < fp[pf.FP_P_START])
    manoeuvre = (moving & ~stop & (um < fp[pf.FP_P_STOP] + fp[pf.FP_P_MAN])) | start
    sigma = np.where(manoeuvre, fp[pf.FP_SIGMA_A_MAN], fp[pf.FP_SIGMA_A])
    act = (moving & ~stop) | start
    ax = sigma * za[0::2]
    ay = sigma * za[1::2]
    x = np.where(act, px + vx * dt + 0.5 * dt * dt * ax, px)
    y = np.where(act, py + vy * dt + 0.5 * dt * dt * ay, py)
    u = np.where(act, vx + ax * dt, 0.0)
    v = np.where(act, vy + ay * dt, 0.0)
    sp = np.hypot(u, v)
    scale = np.where(sp > fp[pf.FP_V_MAX], fp[pf.FP_V_MAX] / np.maximum(sp, 1e-300), 1.0)
    u = u * scale
    v = v * scale
    lo_x, hi_x = x < fp[pf.FP_XMIN], x > fp[pf.FP_XMAX]
    lo_y, hi_y = y < fp[pf.FP_YMIN], y > fp[pf.FP_YMAX]
    vx[:] = np.where(lo_x, np.maximum(u, 0.0), np.where(hi_x, np.minimum(u, 0.0), u))
    vy[:] = np.where(lo_y, np.maximum(v, 0.0), np.where(hi_y, np.minimum(v, 0.0), v))
    px[:] = np.clip(x, fp[pf.FP_XMIN], fp[pf.FP_XMAX])
    py[:] = np.clip(y, fp[pf.FP_YMIN], fp[pf.FP_YMAX])
    mo[:] = act


def step(px: np.ndarray, py: np.ndarray, vx: np.ndarray, vy: np.ndarray, mo: np.ndarray,
         logw: np.ndarray, n: int, dt: float, rs: np.ndarray, fp: np.ndarray, tag_z: float,
         ants: np.ndarray, kwave: float, alpha: np.ndarray, beta: np.ndarray, gamma: np.ndarray,
         delta_m: np.ndarray, rho: np.ndarray, phase: np.ndarray, vt: np.ndarray, vp: np.ndarray,
         lp: np.ndarray, st: np.ndarray) -> int:
    """numpy twin of :func:`.pf._pf_step`: the same quantities, without the kernel's scratch
    arrays, and n, dt after the particle arrays."""
    st[pf.ST_RESAMPLED] = 0.0
    st[pf.ST_N] = n
    st[pf.ST_BINS] = 0.0
    P = [a[:n] for a in (px, py, vx, vy, mo)]
    if dt > 0.0:
        za = np.empty(2 * n)
        um = np.empty(n)
        _fill_normal(rs, za, 2 * n)
        _fill_uniform(rs, um, n)
        _predict(*P, dt, za, um, fp)
    x, y, u, v, m = P
    ll = loglik(x, y, tag_z, ants, kwave, alpha, beta, gamma, delta_m, rho, phase, vt, vp, lp)
    b = _temper(logw[:n], ll, fp)
    lw = logw[:n] + b * ll
    mx = lw.max()
    lw -= mx + math.log(np.exp(lw - mx).sum())
    w = np.exp(lw)
    w /= w.sum()
    logw[:n] = lw
    mean = [float(w @ a) for a in (x, y, u, v)]
    dx, dy, du, dv = x - mean[0], y - mean[1], u - mean[2], v - mean[3]
    st[[pf.ST_X, pf.ST_Y, pf.ST_VX, pf.ST_VY]] = mean
    st[pf.ST_CXX] = w @ (dx * dx)
    st[pf.ST_CXY] = w @ (dx * dy)
    st[pf.ST_CYY] = w @ (dy * dy)
    st[pf.ST_CVXX] = w @ (du * du)
    st[pf.ST_CVYY] = w @ (dv * dv)
    st[pf.ST_ESS] = 1.0 / (w @ w)
    st[pf.ST_LL_BEST] = ll.max()
    st[pf.ST_BETA] = b
    st[pf.ST_SIGMA] = math.sqrt(max(np.linalg.eigvalsh(np.array([[st[pf.ST_CXX], st[pf.ST_CXY]],
                                                                  [st[pf.ST_CXY], st[pf.ST_CYY]]]))[1], 0.0))
    kb = int(np.argmax(ll))
    st[pf.ST_COST] = pf._misfit(x[kb], y[kb], tag_z, ants, kwave, alpha, beta, gamma, delta_m, rho,
                                phase, vt, vp, lp)
    if st[pf.ST_ESS] >= fp[pf.FP_ESS_FRAC] * n:
        return n
    ur = np.empty(2)
    _fill_uniform(rs, ur, 2)
    cum = np.cumsum(w)
    idx = np.minimum(np.searchsorted(cum, (np.arange(n) + ur[0]) / n, side="left"), n - 1)
    res = [a[idx] for a in (x, y, u, v, m)]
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
    x, y, u, v, m = (r[sel] for r in res)
    zr = np.empty(8 * n_new)
    _fill_uniform(rs, zr, 8 * n_new)
    zr = math.sqrt(6.0) * (zr[0::2] + zr[1::2] - 1.0)  # triangular kernel, unit variance
    h = min(fp[pf.FP_ROUGH] * n_new ** (-1.0 / 6.0), 0.9)
    a = math.sqrt(1.0 - h * h)
    cov = np.array([[st[pf.ST_CXX] + 1e-12, st[pf.ST_CXY]], [st[pf.ST_CXY], st[pf.ST_CYY] + 1e-12]])
    l11 = math.sqrt(cov[0, 0])
    l21 = cov[0, 1] / l11
    l22 = math.sqrt(max(cov[1, 1] - l21 * l21, 1e-12))
    z1, z2, z3, z4 = zr[0::4], zr[1::4], zr[2::4], zr[3::4]
    px[:n_new] = a * x + (1 - a) * mean[0] + h * l11 * z1
    py[:n_new] = a * y + (1 - a) * mean[1] + h * (l21 * z1 + l22 * z2)
    vx[:n_new] = m * (a * u + (1 - a) * mean[2] + h * math.sqrt(st[pf.ST_CVXX]) * z3)
    vy[:n_new] = m * (a * v + (1 - a) * mean[3] + h * math.sqrt(st[pf.ST_CVYY]) * z4)
    mo[:n_new] = m
    logw[:n_new] = -math.log(n_new)
    st[pf.ST_N] = n_new
    st[pf.ST_BINS] = k
    st[pf.ST_RESAMPLED] = 1.0
    return n_new
