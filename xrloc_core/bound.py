"""The ideal tracker: what any filter could reach for a geometry, noise, blink rate and motion.

Every accuracy figure of xrloc is printed beside this bound (``python -m xrloc_core.accuracy``,
docs/filter.md). Two parts:

1. **Single-blink Fisher information** of TDoA + PDoA at a position (:func:`fisher_information`).
   Per receiver i at distance d_i with unit vector u_i (its horizontal part g_i), the TOA carries
   ``g_i / (c s_toa)`` and the phase ``kappa_i g_i / s_phase`` per unit of position
   (``kappa_i = 2 pi / lambda + d/dd`` of the hardware bias). The unknown transmit time and phase
   are profiled out, which is exactly what pair differences do::

       J = sum_i h_i h_i' - (sum_i h_i)(sum_i h_i)' / n        for each channel, summed

   over the receivers that heard the blink (fewer than ``min_receivers``: no information). Phase
   ambiguities are taken as resolved and NLOS receivers as known (left out): it is a bound.
2. **A linearised Kalman filter of the motion** at the blink times (:func:`track_bound`), with the
   position measured with information J_k at each blink. Motion models per axis:
   :class:`WhiteAcceleration` (continuous white-noise acceleration, spectral density q),
   :class:`OrnsteinUhlenbeck` (velocity relaxing with time constant tau to a spread sigma), and a
   known still regime (velocity zero, no process noise). Along a given trajectory the filter's
   error is split into the part due to the motion the model did not predict (lag, computed from
   the true trajectory) and the measurement-noise part (its covariance), so the bound is exact for
   a trajectory of any shape; its medians and p90s pool the error distributions of every point.
   :func:`tuned_track_bound` gives, for motion no linear model describes exactly (circles, hand
   tremor), the best white-acceleration tracker over a grid of q (least mean squared error).
   :func:`steady_state_bound` is the same filter in steady state at fixed points (no trajectory).

Shapes: points (M, 2) m in the room's plane at ``room.tag_z``; covariances (M, 2, 2) m^2.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import Union

import numpy as np

from .constants import C_M_S
from .geometry import NoiseModel, Setup
from .kernels.bound import _track_errors
from .model import HardwareBias

MIN_RECEIVERS = 3
"""As the filter: a blink heard by fewer receivers carries no position."""
GROSS_ERROR_M = 0.20
PRIOR_POSITION_SIGMA_M = 10.0
"""Before the first blink the position is unknown (the whole room and more)."""
PRIOR_SPEED_SIGMA_M_S = 1.0
"""... and the velocity is taken as zero with this spread (the filter starts at rest too)."""
SAMPLES_PER_POINT = 64
"""Draws of each point's error distribution for the pooled quantiles (fixed, seeded), and more
when there are few points: at least SAMPLES_TOTAL in all."""
SAMPLES_TOTAL = 20_000
Q_GRID_M2_S3 = tuple(float(v) for v in np.geomspace(0.01, 300.0, 19))
"""White-acceleration densities tried by :func:`tuned_track_bound`: from a slow drift to a flick."""


@dataclass(frozen=True)
class WhiteAcceleration:
    """Constant velocity with continuous white-noise acceleration of spectral density ``q_m2_s3``
    per axis (m^2/s^3): velocity variance grows by q dt over dt."""

    q_m2_s3: float

    def step(self, dt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        dt = np.asarray(dt, dtype=np.float64)
        f = np.zeros(dt.shape + (2, 2))
        f[..., 0, 0] = f[..., 1, 1] = 1.0
        f[..., 0, 1] = dt
        q = np.empty(dt.shape + (2, 2))
        q[..., 0, 0] = self.q_m2_s3 * dt ** 3 / 3.0
        q[..., 0, 1] = q[..., 1, 0] = self.q_m2_s3 * dt ** 2 / 2.0
        q[..., 1, 1] = self.q_m2_s3 * dt
        return f, q


@dataclass(frozen=True)
class OrnsteinUhlenbeck:
    """Velocity per axis relaxing to zero with time constant ``tau_s`` under white noise, so that
    its stationary spread is ``sigma_m_s`` (acceleration density 2 sigma^2 / tau)."""

    tau_s: float
    sigma_m_s: float

    def step(self, dt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        dt = np.asarray(dt, dtype=np.float64)
        tau = self.tau_s
        a = np.exp(-dt / tau)
        qd = 2.0 * self.sigma_m_s ** 2 / tau
        f = np.zeros(dt.shape + (2, 2))
        f[..., 0, 0] = 1.0
        f[..., 0, 1] = tau * (1.0 - a)
        f[..., 1, 1] = a
        q = np.empty(dt.shape + (2, 2))
        q[..., 0, 0] = qd * tau ** 2 * (dt - 2.0 * tau * (1.0 - a) + tau / 2.0 * (1.0 - a * a))
        q[..., 0, 1] = q[..., 1, 0] = qd * tau ** 2 * (1.0 - a) ** 2 / 2.0
        q[..., 1, 1] = self.sigma_m_s ** 2 * (1.0 - a * a)
        return f, q


Motion = Union[WhiteAcceleration, OrnsteinUhlenbeck]


@dataclass(frozen=True, eq=False)
class TrackBound:
    """The ideal tracker's position error: pooled ``median_m``, ``p90_m`` and share above 20 cm
    (``gross_rate``); per point the error mean ``mean_m`` (M, 2) (lag), its covariance
    ``cov_m2`` (M, 2, 2) (noise), the root-mean-square error ``rms_m`` (M,), and the filter's own
    covariance ``filter_cov_m2`` (M, 2, 2). ``motion`` is the model used."""

    median_m: float
    p90_m: float
    gross_rate: float
    mean_m: np.ndarray
    cov_m2: np.ndarray
    rms_m: np.ndarray
    filter_cov_m2: np.ndarray
    motion: object


def _positions3(setup: Setup, points: np.ndarray) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] not in (2, 3) or not np.all(np.isfinite(p)):
        raise ValueError(f"points must be finite with shape (M, 2), got {p.shape}")
    if p.shape[1] == 2:
        p = np.column_stack([p, np.full(len(p), setup.room.tag_z)])
    return p


def _gradients(setup: Setup, points: np.ndarray, noise: NoiseModel, bias: HardwareBias | None
               ) -> tuple[np.ndarray, np.ndarray]:
    """Scaled gradients (M, N, 2) of TOA (m -> sigmas) and phase per receiver."""
    p = _positions3(setup, points)
    ants = setup.array.antennas
    diff = p[:, None, :] - ants[None, :, :]
    d = np.linalg.norm(diff, axis=-1)
    g = diff[..., :2] / np.maximum(d, 1e-9)[..., None]
    kappa = np.full(d.shape, 2.0 * math.pi / setup.array.wavelength_m)
    if bias is not None:
        if bias.n != setup.array.n:
            raise ValueError(f"bias has {bias.n} receivers, the array has {setup.array.n}")
        db = np.maximum(d, 1e-6)
        kappa = kappa + bias.beta * bias.gamma * db ** (bias.gamma - 1.0)
    ht = g / (C_M_S * noise.sigma_toa_s)
    hp = g * (kappa / noise.sigma_phase_rad)[..., None]
    return ht, hp


def _centred_info(h: np.ndarray, use: np.ndarray) -> np.ndarray:
    """sum h h' - (sum h)(sum h)' / n over receivers with use (M, N) (M, 2, 2)."""
    w = use.astype(np.float64)
    n = w.sum(axis=1)
    s = np.einsum("mn,mni->mi", w, h)
    j = np.einsum("mn,mni,mnk->mik", w, h, h)
    return j - np.einsum("mi,mk->mik", s, s) / np.maximum(n, 1.0)[:, None, None]


def fisher_information(setup: Setup, points: np.ndarray, *, noise: NoiseModel | None = None,
                       bias: HardwareBias | None = None, available: np.ndarray | None = None,
                       miss_prob: float = 0.0, min_receivers: int = MIN_RECEIVERS) -> np.ndarray:
    """Single-blink Fisher information (M, 2, 2) in 1/m^2 of TDoA + PDoA at points (M, 2) m.

    ``noise`` is the true noise (pair sigmas; default the setup's). Receivers heard: ``available``
    (M, N) bools per blink, or, if None, the expectation over every receiver missing
    independently with ``miss_prob`` (subsets with up to three missing; the rest is negligible).
    """
    noise = noise or setup.noise
    ht, hp = _gradients(setup, points, noise, bias)
    m, n = ht.shape[:2]
    if available is not None:
        use = np.asarray(available, dtype=bool)
        if use.shape != (m, n):
            raise ValueError(f"available must have shape ({m}, {n}), got {use.shape}")
        j = _centred_info(ht, use) + _centred_info(hp, use)
        return np.where((use.sum(axis=1) >= min_receivers)[:, None, None], j, 0.0)
    if not 0.0 <= miss_prob < 1.0:
        raise ValueError(f"miss_prob must be in [0, 1), got {miss_prob}")
    j = np.zeros((m, 2, 2))
    for k in range(0, min(3, n - min_receivers) + 1 if miss_prob > 0 else 1):
        for gone in itertools.combinations(range(n), k):
            use = np.ones((m, n), dtype=bool)
            use[:, list(gone)] = False
            prob = miss_prob ** k * (1.0 - miss_prob) ** (n - k)
            j += prob * (_centred_info(ht, use) + _centred_info(hp, use))
    return j


def pooled_error_samples(mean: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """Seeded draws of the error length |e| pooled over points (flat), e ~ N(mean, cov) per point:
    means (M, 2) m, covariances (M, 2, 2) m^2; the same draws for every call."""
    per = min(max(SAMPLES_PER_POINT, -(-SAMPLES_TOTAL // max(len(mean), 1))), SAMPLES_TOTAL)
    z = np.random.default_rng(0).standard_normal((per, 2))
    c = cov + np.eye(2) * 1e-18
    l11 = np.sqrt(c[:, 0, 0])
    l21 = c[:, 1, 0] / l11
    l22 = np.sqrt(np.maximum(c[:, 1, 1] - l21 ** 2, 0.0))
    ex = mean[:, None, 0] + l11[:, None] * z[None, :, 0]
    ey = mean[:, None, 1] + l21[:, None] * z[None, :, 0] + l22[:, None] * z[None, :, 1]
    return np.hypot(ex, ey).ravel()


def _pooled(mean: np.ndarray, cov: np.ndarray) -> tuple[float, float, float]:
    """Median, p90 and share above 20 cm of |e| pooled over points, e ~ N(mean, cov) per point."""
    e = pooled_error_samples(mean, cov)
    return float(np.median(e)), float(np.percentile(e, 90)), float(np.mean(e > GROSS_ERROR_M))


def _steps(motion: Motion, dt: np.ndarray, still: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    f, q = motion.step(dt)
    # a step into a still point: velocity zero and no process noise (the regime is known)
    f[still] = np.array([[1.0, 0.0], [0.0, 0.0]])
    q[still] = 0.0
    return f, q


def track_bound(setup: Setup, times: np.ndarray, pos: np.ndarray, vel: np.ndarray, motion: Motion, *,
                still: np.ndarray | None = None, noise: NoiseModel | None = None,
                bias: HardwareBias | None = None, available: np.ndarray | None = None,
                miss_prob: float = 0.0, skip: int = 0, information: np.ndarray | None = None) -> TrackBound:
    """The ideal tracker along a trajectory: blink times (M,) s, true positions (M, 2) m and
    velocities (M, 2) m/s, the tracker's ``motion`` model, ``still`` (M,) bools where the tag is
    known to stand still; noise and receivers as :func:`fisher_information`. The pooled figures
    leave out the first ``skip`` blinks (the filter's convergence, counted separately).
    ``information`` (M, 2, 2) 1/m^2 replaces the TDoA + PDoA information of each blink: the same
    tracker for another measurement system (the baselines of ``xrloc eval``)."""
    t = np.asarray(times, dtype=np.float64)
    pos = np.asarray(pos, dtype=np.float64)
    vel = np.asarray(vel, dtype=np.float64)
    m = len(t)
    if m < 1 or pos.shape != (m, 2) or vel.shape != (m, 2) or np.any(np.diff(t) < 0):
        raise ValueError("times (M,) increasing, pos and vel (M, 2) are needed")
    still = np.zeros(m, dtype=bool) if still is None else np.asarray(still, dtype=bool)
    j = _information(setup, pos, noise, bias, available, miss_prob, information)
    return _bound_with_info(t, pos, vel, motion, still, j, skip)


def _information(setup, pos, noise, bias, available, miss_prob, information) -> np.ndarray:
    if information is None:
        return fisher_information(setup, pos, noise=noise, bias=bias, available=available, miss_prob=miss_prob)
    j = np.ascontiguousarray(information, dtype=np.float64)
    if j.shape != (len(pos), 2, 2) or not np.all(np.isfinite(j)):
        raise ValueError(f"information must be finite with shape ({len(pos)}, 2, 2), got {j.shape}")
    return j


def _bound_with_info(t, pos, vel, motion, still, j, skip) -> TrackBound:
    m = len(t)
    dt = np.diff(t, prepend=t[0])
    f, q = _steps(motion, dt, still)
    s = np.column_stack([pos, vel])                                   # (M, 4): x, y, vx, vy
    w = np.zeros((m, 4))
    # realised motion the model does not predict: s_k - F_k s_{k-1}, per axis
    for ax in range(2):
        prev = s[:-1, [ax, 2 + ax]]
        pred = np.einsum("mij,mj->mi", f[1:], prev)
        w[1:, ax] = s[1:, ax] - pred[:, 0]
        w[1:, 2 + ax] = s[1:, 2 + ax] - pred[:, 1]
    p0 = np.diag([PRIOR_POSITION_SIGMA_M ** 2] * 2 + [PRIOR_SPEED_SIGMA_M_S ** 2] * 2)
    b0 = np.array([0.0, 0.0, -vel[0, 0], -vel[0, 1]])
    mean = np.zeros((m, 2))
    cov = np.zeros((m, 2, 2))
    pcov = np.zeros((m, 2, 2))
    _track_errors(np.ascontiguousarray(f), np.ascontiguousarray(q), np.ascontiguousarray(j), w, p0, b0,
                  mean, cov, pcov)
    sel = slice(min(skip, m - 1), None)
    med, p90, gross = _pooled(mean[sel], cov[sel])
    rms = np.sqrt((mean ** 2).sum(axis=1) + cov[:, 0, 0] + cov[:, 1, 1])
    return TrackBound(med, p90, gross, mean, cov, rms, pcov, motion)


def tuned_track_bound(setup: Setup, times: np.ndarray, pos: np.ndarray, vel: np.ndarray, *,
                      still: np.ndarray | None = None, noise: NoiseModel | None = None,
                      bias: HardwareBias | None = None, available: np.ndarray | None = None,
                      miss_prob: float = 0.0, skip: int = 0,
                      q_grid: tuple[float, ...] = Q_GRID_M2_S3, information: np.ndarray | None = None) -> TrackBound:
    """:func:`track_bound` of the best :class:`WhiteAcceleration` tracker for this trajectory:
    the q of ``q_grid`` with the smallest mean squared error over the counted blinks (the
    criterion a Kalman filter is optimal for); every figure is that tracker's. ``information``
    as in :func:`track_bound`."""
    t = np.asarray(times, dtype=np.float64)
    pos = np.asarray(pos, dtype=np.float64)
    vel = np.asarray(vel, dtype=np.float64)
    still = np.zeros(len(t), dtype=bool) if still is None else np.asarray(still, dtype=bool)
    j = _information(setup, pos, noise, bias, available, miss_prob, information)
    runs = [_bound_with_info(t, pos, vel, WhiteAcceleration(q), still, j, skip) for q in q_grid]
    sel = slice(min(skip, len(t) - 1), None)
    return min(runs, key=lambda r: float(np.mean(r.rms_m[sel] ** 2)))


def steady_state_bound(setup: Setup, points: np.ndarray, rate_hz: float, motion: Motion, *,
                       noise: NoiseModel | None = None, bias: HardwareBias | None = None,
                       miss_prob: float = 0.0, iterations: int = 20000, tol: float = 1e-10) -> TrackBound:
    """The ideal tracker in steady state at each of the points (M, 2): a tag moving with
    ``motion`` around that point, blinking at ``rate_hz``. Errors are zero-mean (no trajectory,
    no lag); the pooled figures are over the points."""
    if not (rate_hz > 0 and math.isfinite(rate_hz)):
        raise ValueError(f"rate_hz must be positive, got {rate_hz}")
    j = fisher_information(setup, points, noise=noise, bias=bias, miss_prob=miss_prob)
    m = len(j)
    f2, q2 = motion.step(np.array(1.0 / rate_hz))
    f = np.kron(f2, np.eye(2))
    q = np.kron(q2, np.eye(2))
    if not np.any(q):
        raise ValueError("a steady state needs a motion with process noise")
    h = np.zeros((2, 4))
    h[0, 0] = h[1, 1] = 1.0
    p = np.tile(np.diag([1.0, 1.0, 1.0, 1.0]), (m, 1, 1))
    jj = np.einsum("ai,mab,bk->mik", h, j, h)                       # H' J H (M, 4, 4)
    for _ in range(iterations):
        prior = f @ p @ f.T + q
        post = np.linalg.inv(np.linalg.inv(prior) + jj)
        done = np.max(np.abs(post - p)) <= tol * np.max(np.abs(post))
        p = post
        if done:
            break
    cov = p[:, :2, :2]
    mean = np.zeros((m, 2))
    med, p90, gross = _pooled(mean, cov)
    return TrackBound(med, p90, gross, mean, cov, np.sqrt(cov[:, 0, 0] + cov[:, 1, 1]), cov, motion)
