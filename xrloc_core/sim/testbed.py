"""An evaluation room written apart from the filter: its own motion physics and its own blinks.

The filter's accuracy is judged here, on motion and noise it was not built around. Nothing in this
module uses the filter's motion model, the measurement functions of :mod:`xrloc_core.model` (only
its bias record) or :mod:`xrloc_core.sim.blinks`: trajectories are integrated from their own equations of motion and blinks are computed from the
time of flight, the carrier frequency and the tag's clock.

Trajectories (:class:`Track`, sampled every :data:`TRACK_STEP_S` and interpolated):

- ``ou``: Ornstein-Uhlenbeck velocity per axis (correlation time ``tau_s``, stationary spread
  ``sigma_m_s``), integrated exactly over each step, reflected at the walls (mirror position,
  reversed normal velocity);
- ``circle``: constant speed on a circle that fits the room;
- ``lemniscate``: constant speed along a lemniscate of Bernoulli (reparametrised by arc length);
- ``hand_held``: a slow Ornstein-Uhlenbeck drift plus a tremor of a few millimetres at 3-9 Hz;
- ``stop_and_go``: legs between random points with minimum-jerk speed profiles (velocity and
  acceleration continuous), with stops of 0.5-3 s between them;
- ``static``: a point anywhere in the room at least 0.3 m from the walls.

Blinks (:func:`blinks`): the tag transmits on its own crystal (rate error in ppm, a little jitter);
each receiver stamps the arrival time ``t_tx + d / c`` quantised to the DW1000 tick and measures the
carrier phase ``phi_tx + 2 pi f_c d / c``, both with Gaussian noise ``noise_scale`` times the
declared per-receiver sigma. A receiver misses a blink with ``miss_prob``; with ``nlos_prob`` it
sees an indirect path instead, late by 0.3-3 ns (its phase follows the longer path plus a random
reflection phase). With a ``bias`` the receivers carry hardware biases of the paper's form
(section 4.2): the phase gains ``alpha_i + beta_i d_i**gamma_i`` and the arrival time ``delta_i``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..constants import C_M_S, DW_TICK_S
from ..geometry import Setup
from ..measurement import Measurement
from ..model import HardwareBias

TRACK_STEP_S = 1e-3
"""Integration and sampling step of every trajectory: 1 ms keeps interpolation errors below 1 um."""
WALL_MARGIN_M = 0.3
"""Trajectories keep this far from the walls (static points, circle and leg end points)."""
NLOS_EXCESS_S = (0.3e-9, 3.0e-9)
"""Extra delay of an indirect path: 9 cm to 90 cm of detour."""
CLOCK_PPM = 20.0
"""Tag crystal error: blink intervals are off by up to +-20 ppm."""
JITTER_S = 50e-6
"""Blink times jitter by up to 50 us (firmware scheduling)."""

KINDS = ("ou", "circle", "lemniscate", "hand_held", "stop_and_go", "static")


@dataclass(frozen=True, eq=False)
class Track:
    """A trajectory sampled every ``step_s``: positions (K, 2) m, velocities (K, 2) m/s and a
    ``still`` flag (K,) (the tag stands exactly still), from time 0."""

    step_s: float
    pos: np.ndarray
    vel: np.ndarray
    still: np.ndarray
    kind: str = ""

    @property
    def duration_s(self) -> float:
        return (len(self.pos) - 1) * self.step_s

    def at(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Positions (M, 2), velocities (M, 2) and still flags (M,) at times t (M,) s (linear
        interpolation between samples; held at the end)."""
        t = np.asarray(t, dtype=np.float64)
        u = np.clip(t / self.step_s, 0.0, len(self.pos) - 1.0)
        k = np.minimum(u.astype(np.int64), len(self.pos) - 2)
        f = (u - k)[:, None]
        pos = self.pos[k] * (1.0 - f) + self.pos[k + 1] * f
        vel = self.vel[k] * (1.0 - f) + self.vel[k + 1] * f
        still = self.still[k] & self.still[k + 1]
        return pos, vel, still


def _box(setup: Setup, margin: float) -> tuple[np.ndarray, np.ndarray]:
    r = setup.room
    return np.array(r.min, dtype=float) + margin, np.array(r.max, dtype=float) - margin


def ou(setup: Setup, rng: np.random.Generator, duration_s: float, tau_s: float = 1.0,
       sigma_m_s: float = 1.0) -> Track:
    """Ornstein-Uhlenbeck velocity, reflected at the walls (the room less 5 cm)."""
    lo, hi = _box(setup, 0.05)
    k = int(round(duration_s / TRACK_STEP_S)) + 1
    h = TRACK_STEP_S
    a = math.exp(-h / tau_s)
    # exact joint step of (x, v) for one axis: v' = a v + sv z1, x' = x + tau (1 - a) v + ...
    q = 2.0 * sigma_m_s ** 2 / tau_s
    qvv = sigma_m_s ** 2 * (1.0 - a * a)
    qxv = q * tau_s ** 2 * (1.0 - a) ** 2 / 2.0
    qxx = q * tau_s ** 2 * (h - 2.0 * tau_s * (1.0 - a) + tau_s / 2.0 * (1.0 - a * a))
    lq = np.linalg.cholesky(np.array([[qxx, qxv], [qxv, qvv]]))
    z = rng.standard_normal((k, 2, 2)) @ lq.T          # (K, axis, [x, v])
    pos = np.empty((k, 2))
    vel = np.empty((k, 2))
    p = lo + rng.random(2) * (hi - lo)
    v = rng.normal(0.0, sigma_m_s, 2)
    b = tau_s * (1.0 - a)
    for i in range(k):
        pos[i] = p
        vel[i] = v
        p = p + b * v + z[i, :, 0]
        v = a * v + z[i, :, 1]
        for ax in range(2):
            if p[ax] < lo[ax]:
                p[ax] = 2 * lo[ax] - p[ax]
                v[ax] = -v[ax]
            elif p[ax] > hi[ax]:
                p[ax] = 2 * hi[ax] - p[ax]
                v[ax] = -v[ax]
    return Track(h, pos, vel, np.zeros(k, dtype=bool), "ou")


def circle(setup: Setup, rng: np.random.Generator, duration_s: float, speed_m_s: float = 1.0,
           radius_m: float | None = None) -> Track:
    """Constant speed on a circle inside the room (radius 0.3-1 m unless given)."""
    lo, hi = _box(setup, WALL_MARGIN_M)
    r_max = float(min(hi - lo)) / 2.0
    r = min(radius_m if radius_m is not None else rng.uniform(0.3, 1.0), r_max)
    c = lo + r + rng.random(2) * (hi - lo - 2 * r)
    t = np.arange(int(round(duration_s / TRACK_STEP_S)) + 1) * TRACK_STEP_S
    w = rng.choice([-1.0, 1.0]) * speed_m_s / r
    a0 = rng.uniform(0.0, 2 * math.pi)
    ang = a0 + w * t
    pos = c + r * np.column_stack([np.cos(ang), np.sin(ang)])
    vel = r * w * np.column_stack([-np.sin(ang), np.cos(ang)])
    return Track(TRACK_STEP_S, pos, vel, np.zeros(len(t), dtype=bool), "circle")


def lemniscate(setup: Setup, rng: np.random.Generator, duration_s: float, speed_m_s: float = 1.0) -> Track:
    """Constant speed along a lemniscate of Bernoulli as wide as ~70 % of the room."""
    lo, hi = _box(setup, WALL_MARGIN_M)
    size = hi - lo
    half_w = 0.5 * min(size[0], 2.2 * size[1]) * rng.uniform(0.6, 0.9)
    # curve x = a cos s / (1 + sin^2 s), y = a sin s cos s / (1 + sin^2 s), tabulated finely
    s = np.linspace(0.0, 2 * math.pi, 20001)
    den = 1.0 + np.sin(s) ** 2
    xy = half_w * np.column_stack([np.cos(s) / den, np.sin(s) * np.cos(s) / den])
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    length = arc[-1]
    centre = lo + size / 2 + (rng.random(2) - 0.5) * np.maximum(size - np.array([2 * half_w, 0.8 * half_w]), 0)
    t = np.arange(int(round(duration_s / TRACK_STEP_S)) + 1) * TRACK_STEP_S
    d = (rng.uniform(0.0, length) + rng.choice([-1.0, 1.0]) * speed_m_s * t) % length
    pos = centre + np.column_stack([np.interp(d, arc, xy[:, 0]), np.interp(d, arc, xy[:, 1])])
    vel = np.gradient(pos, TRACK_STEP_S, axis=0)
    return Track(TRACK_STEP_S, pos, vel, np.zeros(len(t), dtype=bool), "lemniscate")


def hand_held(setup: Setup, rng: np.random.Generator, duration_s: float, drift_m_s: float = 0.15,
              tremor_m: float = 0.004) -> Track:
    """A slow drift (Ornstein-Uhlenbeck, tau 3 s) with a tremor of three sinusoids per axis at
    3-9 Hz and ``tremor_m`` amplitude in all."""
    base = ou(setup, rng, duration_s, tau_s=3.0, sigma_m_s=drift_m_s)
    t = np.arange(len(base.pos)) * TRACK_STEP_S
    pos = base.pos.copy()
    vel = base.vel.copy()
    for ax in range(2):
        f = rng.uniform(3.0, 9.0, 3)
        amp = tremor_m * rng.dirichlet(np.ones(3))
        ph = rng.uniform(0, 2 * math.pi, 3)
        arg = 2 * math.pi * f[None, :] * t[:, None] + ph
        pos[:, ax] += (amp * np.sin(arg)).sum(axis=1)
        vel[:, ax] += (amp * 2 * math.pi * f * np.cos(arg)).sum(axis=1)
    return Track(TRACK_STEP_S, pos, vel, np.zeros(len(t), dtype=bool), "hand_held")


def stop_and_go(setup: Setup, rng: np.random.Generator, duration_s: float,
                peak_speed_m_s: tuple[float, float] = (0.5, 2.0), stop_s: tuple[float, float] = (0.5, 3.0)
                ) -> Track:
    """Legs between random points with a minimum-jerk profile (peak speed drawn per leg), a stop
    after each leg. Starts with a stop."""
    lo, hi = _box(setup, WALL_MARGIN_M)
    k = int(round(duration_s / TRACK_STEP_S)) + 1
    pos = np.empty((k, 2))
    vel = np.zeros((k, 2))
    still = np.zeros(k, dtype=bool)
    p = lo + rng.random(2) * (hi - lo)
    i = 0
    while i < k:
        n_stop = int(rng.uniform(*stop_s) / TRACK_STEP_S)
        j = min(k, i + n_stop)
        pos[i:j] = p
        still[i:j] = True
        i = j
        if i >= k:
            break
        q = lo + rng.random(2) * (hi - lo)
        dist = float(np.linalg.norm(q - p))
        if dist < 0.2:
            continue
        # minimum jerk: s(u) = 10u^3 - 15u^4 + 6u^5, peak speed 1.875 dist / T
        big_t = 1.875 * dist / rng.uniform(*peak_speed_m_s)
        n = max(int(big_t / TRACK_STEP_S), 2)
        u = np.arange(n) / n
        s = u ** 3 * (10 - 15 * u + 6 * u * u)
        ds = 30 * u * u * (1 - u) ** 2 / big_t
        j = min(k, i + n)
        pos[i:j] = p + s[:j - i, None] * (q - p)
        vel[i:j] = ds[:j - i, None] * (q - p)
        i = j
        p = q
    return Track(TRACK_STEP_S, pos, vel, still, "stop_and_go")


def static(setup: Setup, rng: np.random.Generator, duration_s: float, point=None) -> Track:
    """A still tag at ``point`` or anywhere at least 0.3 m from the walls."""
    lo, hi = _box(setup, WALL_MARGIN_M)
    p = np.asarray(point, dtype=float) if point is not None else lo + rng.random(2) * (hi - lo)
    k = int(round(duration_s / TRACK_STEP_S)) + 1
    return Track(TRACK_STEP_S, np.tile(p, (k, 1)), np.zeros((k, 2)), np.ones(k, dtype=bool), "static")


@dataclass(frozen=True)
class Blinks:
    """Measurements of one tag and the truth at each blink: positions (M, 2), velocities (M, 2),
    still flags (M,), and which receivers were missed or saw an indirect path (M, N) bools."""

    meas: list[Measurement]
    pos: np.ndarray
    vel: np.ndarray
    still: np.ndarray
    missed: np.ndarray
    nlos: np.ndarray

    @property
    def times(self) -> np.ndarray:
        return np.array([m.t for m in self.meas])


def blinks(setup: Setup, track: Track, rng: np.random.Generator, rate_hz: float, *,
           noise_scale: float = 1.0, miss_prob: float = 0.02, nlos_prob: float = 0.01,
           tag: str = "t1", bias: HardwareBias | None = None) -> Blinks:
    """Blinks of a tag following ``track`` at ``rate_hz`` on its own clock (see module docstring).

    Per-receiver noise is ``noise_scale`` times the declared pair sigmas of ``setup.noise`` over
    sqrt(2); ``miss_prob`` and ``nlos_prob`` are per receiver and blink; ``bias`` (N receivers)
    adds the receivers' hardware biases.
    """
    ants = setup.array.antennas
    n = len(ants)
    f_c = setup.array.frequency_hz
    period = (1.0 + rng.uniform(-CLOCK_PPM, CLOCK_PPM) * 1e-6) / rate_hz
    m = int(math.floor(track.duration_s / period)) + 1
    t = np.arange(m) * period + rng.uniform(0.0, JITTER_S, m)
    t = np.clip(t, 0.0, track.duration_s)
    pos, vel, still = track.at(t)
    p3 = np.column_stack([pos, np.full(m, setup.room.tag_z)])
    flight = np.sqrt(((p3[:, None, :] - ants[None, :, :]) ** 2).sum(axis=-1)) / C_M_S    # (M, N) s
    nlos = rng.random((m, n)) < nlos_prob
    extra = np.where(nlos, rng.uniform(*NLOS_EXCESS_S, (m, n)), 0.0)
    reflect = np.where(nlos, rng.uniform(0.0, 2 * math.pi, (m, n)), 0.0)
    s_toa = setup.noise.sigma_tdoa_s / math.sqrt(2.0) * noise_scale
    s_ph = setup.noise.sigma_pdoa_rad / math.sqrt(2.0) * noise_scale
    t_tx = 1e-3 + rng.uniform(0.0, 1e-3, (m, 1))               # transmit time on the receivers' clock
    arrival = t_tx + flight + extra + rng.normal(0.0, s_toa, (m, n))
    phi_tx = rng.uniform(-math.pi, math.pi, (m, 1))
    phase = phi_tx + 2 * math.pi * f_c * (flight + extra) + reflect + rng.normal(0.0, s_ph, (m, n))
    if bias is not None:
        if bias.n != n:
            raise ValueError(f"bias has {bias.n} receivers, the array has {n}")
        arrival = arrival + bias.delta
        phase = phase + bias.alpha + bias.beta * (flight * C_M_S) ** bias.gamma
    stamp = np.round(arrival / DW_TICK_S) * DW_TICK_S          # receivers stamp in DW1000 ticks
    phase = np.angle(np.exp(1j * phase))
    missed = rng.random((m, n)) < miss_prob
    stamp[missed] = np.nan
    phase[missed] = np.nan
    meas = [Measurement(tag, k, float(t[k]), stamp[k], phase[k]) for k in range(m)]
    return Blinks(meas, pos, vel, still, missed, nlos & ~missed)


def make_track(kind: str, setup: Setup, rng: np.random.Generator, duration_s: float, **kw) -> Track:
    """A trajectory of ``kind`` (one of :data:`KINDS`) with keyword settings of its generator."""
    gen = {"ou": ou, "circle": circle, "lemniscate": lemniscate, "hand_held": hand_held,
           "stop_and_go": stop_and_go, "static": static}.get(kind)
    if gen is None:
        raise ValueError(f"unknown trajectory {kind!r} (one of {', '.join(KINDS)})")
    return gen(setup, rng, duration_s, **kw)
