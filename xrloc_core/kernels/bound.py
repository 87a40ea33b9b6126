"""Numba kernel of the ideal tracker's error recursion (private; see :mod:`xrloc_core.bound`).

State s = (x, y, vx, vy). Per step k the motion is, for each axis independently,
``(x, v)_{k} = F_k (x, v)_{k-1} + w_k`` with the 2 x 2 transition F_k and the model's process
covariance Q_k; the measurement is the position with information J_k (2 x 2, zero: none). The
Kalman filter's covariance P runs the usual Riccati recursion; its error e = estimate - truth splits
into a deterministic part b (the realised motion w_k the model did not predict: lag) and a random
part with covariance M (measurement noise only)::

    P-  = F P F' + Q        b-  = F b - w        M-  = F M F'
    S   = P-_pp + R         K   = P-_{:,p} S^-1  (R = J^-1)
    P   = P- - K S K'       b   = A b-           M   = A M- A' + K R K'   (A = I - K H)
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True, inline="always")
def _lift(f, out):
    """The 4 x 4 transition of (x, y, vx, vy) from the per-axis 2 x 2 matrix f."""
    for i in range(4):
        for j in range(4):
            out[i, j] = 0.0
    for a in range(2):
        for b in range(2):
            out[2 * a, 2 * b] = f[a, b]
            out[2 * a + 1, 2 * b + 1] = f[a, b]


@njit(cache=True, nogil=True, inline="always")
def _sandwich(a, p, out, tmp):
    """out = a p a' for 4 x 4 matrices; tmp scratch."""
    for i in range(4):
        for j in range(4):
            s = 0.0
            for k in range(4):
                s += a[i, k] * p[k, j]
            tmp[i, j] = s
    for i in range(4):
        for j in range(4):
            s = 0.0
            for k in range(4):
                s += tmp[i, k] * a[j, k]
            out[i, j] = s


@njit(cache=True, nogil=True)
def _track_errors(f, q, j, w, p0, b0, mean, cov, pcov):
    """Run the recursion over M steps.

    f, q (M, 2, 2) per-axis transition and process covariance of the step into each point (the
    first is ignored); j (M, 2, 2) position information; w (M, 4) the realised motion not in F
    (w[0] ignored); p0 (4, 4) prior covariance and b0 (4,) prior error before the first point.
    Writes the position error mean (M, 2), its covariance without the lag (M, 2, 2) and the
    filter's own covariance (M, 2, 2).
    """
    m = f.shape[0]
    p = p0.copy()
    b = b0.copy()
    mm = np.zeros((4, 4))
    fl = np.zeros((4, 4))
    ql = np.zeros((4, 4))
    tmp = np.zeros((4, 4))
    pm = np.zeros((4, 4))
    mq = np.zeros((4, 4))
    a = np.zeros((4, 4))
    k4 = np.zeros((4, 2))
    bb = np.zeros(4)
    for t in range(m):
        if t > 0:
            _lift(f[t], fl)
            _lift(q[t], ql)
            _sandwich(fl, p, pm, tmp)
            for r in range(4):
                for c in range(4):
                    p[r, c] = pm[r, c] + ql[r, c]
            _sandwich(fl, mm, mq, tmp)
            for r in range(4):
                for c in range(4):
                    mm[r, c] = mq[r, c]
            for r in range(4):
                s = 0.0
                for c in range(4):
                    s += fl[r, c] * b[c]
                bb[r] = s - w[t, r]
            for r in range(4):
                b[r] = bb[r]
        det_j = j[t, 0, 0] * j[t, 1, 1] - j[t, 0, 1] * j[t, 1, 0]
        if det_j > 1e-30 * (j[t, 0, 0] + j[t, 1, 1]) ** 2 and j[t, 0, 0] + j[t, 1, 1] > 0.0:
            r00 = j[t, 1, 1] / det_j
            r11 = j[t, 0, 0] / det_j
            r01 = -j[t, 0, 1] / det_j
            s00 = p[0, 0] + r00
            s01 = p[0, 1] + r01
            s11 = p[1, 1] + r11
            det_s = s00 * s11 - s01 * s01
            i00 = s11 / det_s
            i01 = -s01 / det_s
            i11 = s00 / det_s
            for r in range(4):
                k4[r, 0] = p[r, 0] * i00 + p[r, 1] * i01
                k4[r, 1] = p[r, 0] * i01 + p[r, 1] * i11
            # A = I - K H, H = [I2 0]
            for r in range(4):
                for c in range(4):
                    a[r, c] = (1.0 if r == c else 0.0) - (k4[r, c] if c < 2 else 0.0)
            # P = A P- (the optimal gain), symmetrised
            for r in range(4):
                for c in range(4):
                    s = 0.0
                    for k in range(4):
                        s += a[r, k] * p[k, c]
                    tmp[r, c] = s
            for r in range(4):
                for c in range(4):
                    pm[r, c] = 0.5 * (tmp[r, c] + tmp[c, r])
            for r in range(4):
                for c in range(4):
                    p[r, c] = pm[r, c]
            _sandwich(a, mm, mq, tmp)
            for r in range(4):
                for c in range(4):
                    mm[r, c] = mq[r, c] + (k4[r, 0] * (r00 * k4[c, 0] + r01 * k4[c, 1])
                                           + k4[r, 1] * (r01 * k4[c, 0] + r11 * k4[c, 1]))
            for r in range(4):
                s = 0.0
                for c in range(4):
                    s += a[r, c] * b[c]
                bb[r] = s
            for r in range(4):
                b[r] = bb[r]
        mean[t, 0] = b[0]
        mean[t, 1] = b[1]
        for r in range(2):
            for c in range(2):
                cov[t, r, c] = mm[r, c]
                pcov[t, r, c] = p[r, c]
