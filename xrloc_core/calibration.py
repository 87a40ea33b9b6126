"""Three-point (or more) hardware-bias calibration: the solver and the calibration file.

A tag is held still at K >= 3 surveyed points and blinks many times at each. With d_ik the distance
from point k to receiver i and r the reference receiver, the model (:mod:`xrloc_core.model`) predicts::

    phase_i - phase_r = 2 pi (d_ik - d_rk) / lambda + (alpha_i - alpha_r) + f_i(d_ik) - f_r(d_rk)  (mod 2 pi)
    toa_i   - toa_r   = (d_ik - d_rk) / c + (delta_i - delta_r)
    f_i(d)            = beta_i * d**gamma_i = B_i * (d / D0)**gamma_i,    D0 = 2 m

A common offset of all alphas and of all deltas is unobservable (it cancels in every difference), so
the reference receiver's alpha and delta are fixed to 0 and every other value is relative to it.
Its beta and gamma stay free: f_r(d_rk) differs from f_i(d_ik) because the receivers see the tag at
different distances.

Per point and receiver the blinks are reduced with circular statistics: the circular mean of
``phase_i - phase_r`` (immune to wrapping), its circular spread and the standard error of the mean;
the surveyed position's uncertainty is added to that error; TOA differences use the median (an NLOS
blink only adds delay). The fit is a maximum a posteriori
estimate under a von Mises likelihood (``sum w (1 - cos residual)``, so wrapping needs no unwrapping)
and a prior from the hardware ranges, in two stages:

1. Profile search. For a fixed reference curve (B_r, gamma_r) the receivers decouple, and for a fixed
   gamma_i the likelihood of receiver i is a periodogram in B_i with alpha_i in closed form
   (``max_a sum w cos(t - B u - a) = |sum w exp(j (t - B u))|``). A grid over (gamma_i, B_i) therefore
   visits every integer-wrap branch explicitly; an outer grid covers (gamma_r, B_r).
2. Levenberg-Marquardt on all 3N - 1 parameters (wrapped residuals, bounds by projection) from the best
   few grid candidates; the inverse Gauss-Newton Hessian at the optimum is the posterior covariance.

With three points there are 3 (N - 1) phase equations for 3 N - 1 unknowns: each non-reference
receiver is fitted exactly and the reference curve (two numbers) is set by the prior alone. The
problem stays well posed through (a) hard bounds on gamma and beta from the hardware ranges, (b) a
weak Gaussian prior on gamma and on log B (the bias at 2 m), (c) the reference constraint, and (d) a
reference receiver in the middle of the array, where a wrong reference curve matters least. Four or
more points over-determine the fit, and the residuals then reveal a bad point.
"""

from __future__ import annotations

import math
import os
import tomllib
from dataclasses import dataclass, field
from datetime import datetime, timezone
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from .constants import C_M_S
from .errors import CalibrationError
from .files import write_text
from .geometry import ArrayGeometry, Setup
from .measurement import Measurement
from .model import TWO_PI, HardwareBias, wrap_pi

SCHEMA_VERSION = 1
"""Version of the calibration file layout; files with a newer version are refused."""
FILE_KIND = "xrloc-calibration"

MIN_POINTS = 3
"""Three unknowns per receiver (alpha, beta, gamma) need three distinct distances."""
MIN_BLINKS = 20
"""Below this the circular mean of a 3.5 deg per-receiver noise is worse than 1 deg."""
MAX_MISSING_RECEIVERS = 1
"""A point where more receivers miss the tag is likely obstructed (NLOS) rather than unlucky."""
MIN_POINT_SEPARATION_M = 0.30
"""Advice: closer points carry nearly the same equations (the posterior decides whether it matters)."""
SAME_POINT_M = 0.01
"""Two points this close are the same point entered twice: refused as an input error."""
MIN_RANGE_SPAN_M = 0.60
"""Advice: beta and gamma are separated only by how the bias changes with distance."""
MIN_RANGE_LEVEL_GAP_M = 0.15
"""Advice: points whose distances to the array differ less than this count as one distance level."""
MAX_PREDICTED_PHASE_ERROR_DEG = 5.0
"""Refuse when the posterior predicts a phase-bias error above this (RMS over the room, receiver
relative to the reference): 1.4 times the per-receiver phase noise of the design (3.5 deg), beyond
which calibration error, not noise, dominates every PDoA. In simulation every point set whose fit
missed the true bias by more than 5 deg predicted above this (tests/unit/test_calibration.py)."""
MAX_PREDICTED_POSITION_ERROR_M = 0.03
"""Refuse when calibration error alone is predicted to move fixes by more than this (median over
the room): more than the filter's own p90 on a walk, so the calibration would dominate."""
WARN_SHARE = 0.5
"""Warn, with the predicted figure, when either prediction exceeds this share of its limit."""
BRANCH_MARGIN = 0.5
"""Refuse when another integer-wrap branch (a bias field differing by more than
BRANCH_DISTINCT_DEG over the room) fits within this cost (half chi-square units: a likelihood
ratio below e^0.5 = 1.6): the data and the prior cannot tell the two calibrations apart. (Three
points fit every branch exactly and the prior alone ranks them: good three-point fits in
simulation had their nearest rival 0.7 or more behind.)"""
BRANCH_DISTINCT_DEG = 30.0
"""Two solutions whose bias fields differ by more than this RMS over the room are different
branches, not the same solution twice."""
NEAR_ARRAY_WARN_M = 0.50
"""The paper blames the bias on ADC saturation close to the receivers; closer points are suspect."""
SPREAD_WARN_RAD = math.radians(20.0)
"""A per-receiver circular spread beyond 4x the design noise means multipath or a moving tag."""
RESIDUAL_WARN_SIGMA = 5.0
"""With four or more points, a residual beyond this many standard errors flags a bad point."""
ROOM_MARGIN_M = 0.05
"""Surveyed points may sit this far outside the room rectangle (walls, tape-measure slack)."""
SURVEY_SIGMA_M = 1.0e-3
"""Uncertainty of a surveyed position: 1 mm moves a phase difference by up to about 2 deg."""
BIAS_D0_M = 2.0
"""Distance at which B = f(D0) is parametrised: mid-room, so B and gamma are nearly uncorrelated."""
PHASE_SE_FLOOR_RAD = 1e-9
"""Keeps the weights of noise-free (simulated, exactly surveyed) data finite."""
TOA_SE_FLOOR_S = 1e-18
"""Same for TOA: far below the 15.65 ps stamp resolution."""

_GRID_GAMMA = 24
_GRID_B = 256
_GRID_REF_GAMMA = 12
_GRID_REF_B = 40
_REF_CHUNK = 48
_STARTS = 4
_LM_ITERATIONS = 100
_ACCURACY_GRID = 13


@dataclass(frozen=True)
class BiasPrior:
    """Hardware ranges used as bounds, and the weak prior that keeps three points well posed.

    Bounds are the released code's fitted ranges (beta 0.09 .. 1.0 deg/mm**gamma, gamma 0.74 .. 1.0)
    widened by about 20 %; the Gaussian prior is on gamma and on the log of the bias at 2 m.
    """

    gamma_bounds: tuple[float, float] = (0.70, 1.05)
    beta_bounds_deg_mm: tuple[float, float] = (0.06, 1.2)
    gamma_mean: float = 0.87
    gamma_sigma: float = 0.10
    bias_2m_deg: float = 250.0
    bias_2m_log_sigma: float = 0.6

    def __post_init__(self) -> None:
        g0, g1 = self.gamma_bounds
        b0, b1 = self.beta_bounds_deg_mm
        if not (0 < g0 < g1 and 0 < b0 < b1 and self.gamma_sigma > 0 and self.bias_2m_log_sigma > 0
                and self.bias_2m_deg > 0):
            raise ValueError(f"inconsistent bias prior {self}")

    def log_b_bounds(self, gamma: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Bounds of log B (B in rad, the bias at :data:`BIAS_D0_M`) at exponents ``gamma``."""
        scale = np.log(np.radians(1.0)) + gamma * math.log(BIAS_D0_M * 1000.0)
        return math.log(self.beta_bounds_deg_mm[0]) + scale, math.log(self.beta_bounds_deg_mm[1]) + scale

    def penalty(self, log_b: np.ndarray, gamma: np.ndarray) -> np.ndarray:
        """Half the squared prior z-scores (same units as half a chi-square)."""
        zg = (gamma - self.gamma_mean) / self.gamma_sigma
        zb = (log_b - math.log(math.radians(self.bias_2m_deg))) / self.bias_2m_log_sigma
        return 0.5 * (zg * zg + zb * zb)


@dataclass(frozen=True, eq=False)
class PointSamples:
    """Blinks of a tag held at one surveyed point.

    ``position`` (3,) metres; ``toa`` (M, N) seconds and ``phase`` (M, N) radians as in
    :class:`~xrloc_core.measurement.Measurement` (any common offset per blink, NaN where missed).
    """

    name: str
    position: np.ndarray
    toa: np.ndarray
    phase: np.ndarray

    def __post_init__(self) -> None:
        pos = np.asarray(self.position, dtype=np.float64).reshape(-1)
        if pos.shape != (3,) or not np.all(np.isfinite(pos)):
            raise CalibrationError(f"point {self.name!r}: position must be three finite numbers (metres)")
        toa = np.asarray(self.toa, dtype=np.float64)
        phase = np.asarray(self.phase, dtype=np.float64)
        if toa.ndim != 2 or phase.shape != toa.shape:
            raise CalibrationError(f"point {self.name!r}: toa and phase must both have shape (blinks, receivers), "
                                   f"got {toa.shape} and {phase.shape}")
        object.__setattr__(self, "position", pos)
        object.__setattr__(self, "toa", toa)
        object.__setattr__(self, "phase", phase)

    @property
    def n_blinks(self) -> int:
        return int(self.toa.shape[0])


@dataclass(frozen=True)
class PointResidual:
    """What the fit says about one point. Arrays (N,) per receiver; NaN for the reference or a missing receiver."""

    name: str
    position: tuple[float, float, float]
    n_blinks: int
    phase_spread_rad: np.ndarray
    """Circular standard deviation of ``phase_i - phase_r`` over the blinks (one blink's noise)."""
    phase_residual_rad: np.ndarray
    """Circular mean minus the fitted model, wrapped."""
    toa_residual_s: np.ndarray


@dataclass(frozen=True)
class Calibration:
    """A solved or loaded calibration: the bias, its uncertainty and how well it fits.

    Arrays are (N,). Standard deviations come from the posterior covariance of the fit.
    """

    bias: HardwareBias
    reference: int
    fingerprint: str
    created_utc: str
    points: tuple[PointResidual, ...]
    phase_rms_rad: np.ndarray
    toa_rms_s: np.ndarray
    alpha_std_rad: np.ndarray
    beta_std: np.ndarray
    """Standard deviation of ``bias.beta``, SI (rad / m**gamma)."""
    gamma_std: np.ndarray
    delta_std_s: np.ndarray
    predicted_phase_error_rad: float
    """RMS over the room of the predicted error of a receiver's bias relative to the reference."""
    predicted_position_error_m: float
    """Median over the room of the position error that calibration error alone would cause."""
    warnings: tuple[str, ...] = field(default=())


@dataclass(frozen=True)
class _PointStats:
    name: str
    position: np.ndarray
    n_blinks: int
    ranges: np.ndarray          # (N,) m
    phase: np.ndarray           # (N,) circular mean of phase_i - phase_r, rad; NaN if missing
    spread: np.ndarray          # (N,) circular std, rad
    phase_se: np.ndarray        # (N,) standard error of the mean incl. survey error, rad
    tdoa: np.ndarray            # (N,) mean toa_i - toa_r, s
    tdoa_se: np.ndarray         # (N,) s
    valid: np.ndarray           # (N,) bool: receiver usable at this point


# -- input helpers ---------------------------------------------------------------------------------

def points_from_mapping(doc: Mapping[str, Any], tag_z: float, path: str | None = None) -> dict[str, np.ndarray]:
    """Validate the ``[points]`` table (``name = [x, y, z]`` or ``[x, y]`` metres; z defaults to ``tag_z``)."""
    where = path or "<points>"
    table = doc.get("points")
    if not isinstance(table, Mapping) or not table:
        raise CalibrationError(f"{where}: expected a [points] table with name = [x, y, z] entries (metres)")
    out: dict[str, np.ndarray] = {}
    for name, raw in table.items():
        ok = isinstance(raw, list) and len(raw) in (2, 3) and all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in raw)
        if not ok:
            raise CalibrationError(f"{where}: points.{name}: expected [x, y, z] in metres, got {raw!r}")
        xyz = [float(v) for v in raw] + ([tag_z] if len(raw) == 2 else [])
        out[str(name)] = np.array(xyz)
    return out


def samples_from_measurements(measurements: Iterable[Measurement], points: Mapping[str, Sequence[float]],
                              n_receivers: int | None = None, tag_z: float | None = None) -> list[PointSamples]:
    """Group measurements by their ``point`` label into :class:`PointSamples`, in ``points`` order.

    ``points`` maps names to [x, y, z] metres, or to [x, y] when ``tag_z`` gives the height.

    Measurements without a label are ignored; a label missing from ``points`` is an error (a typo
    would otherwise silently drop that point's blinks). Points without blinks get an empty sample,
    which the solver refuses with a message naming the point.
    """
    groups: dict[str, list[Measurement]] = {name: [] for name in points}
    n = n_receivers
    for m in measurements:
        if m.point is None:
            continue
        if m.point not in groups:
            raise CalibrationError(f"blinks are labelled point {m.point!r}, which is not among the surveyed "
                                   f"points ({', '.join(points) or 'none'}); add it to the points file")
        if n is None:
            n = len(m.toa)
        if len(m.toa) != n or len(m.phase) != n:
            raise CalibrationError(f"a blink at point {m.point!r} has {len(m.toa)} receivers, expected {n}")
        groups[m.point].append(m)
    n = n or 0
    out = []
    for name, pos in points.items():
        ms = groups[name]
        p = np.asarray(pos, dtype=np.float64).reshape(-1)
        if p.shape == (2,) and tag_z is not None:
            p = np.append(p, tag_z)
        toa = np.array([m.toa for m in ms]).reshape(len(ms), n)
        phase = np.array([m.phase for m in ms]).reshape(len(ms), n)
        out.append(PointSamples(name, p, toa, phase))
    return out


def default_reference(array: ArrayGeometry) -> int:
    """The receiver nearest the array's centroid (lowest index on a tie): a wrong reference curve
    then matters least, because the other receivers see the tag at distances closest to its own."""
    c = array.antennas.mean(axis=0)
    d = np.linalg.norm(array.antennas - c, axis=1)
    return int(np.flatnonzero(d <= d.min() + 1e-9)[0])


# -- statistics and geometry checks --------------------------------------------------------------

def _point_stats(setup: Setup, s: PointSamples, ref: int, survey_sigma_m: float) -> _PointStats:
    ants = setup.array.antennas
    n = setup.array.n
    if s.toa.shape[1] != n:
        raise CalibrationError(f"point {s.name!r}: blinks have {s.toa.shape[1]} receivers, the array has {n}")
    diff = s.position - ants
    rng_m = np.linalg.norm(diff, axis=1)
    unit = diff / rng_m[:, None]
    # A survey error moves d_i - d_r by (u_i - u_r) . e; its phase and time equivalents add to the noise.
    lever = np.linalg.norm(unit - unit[ref], axis=1) * survey_sigma_m
    phase = np.full(n, np.nan)
    spread = np.full(n, np.nan)
    se = np.full(n, np.nan)
    tdoa = np.full(n, np.nan)
    tdoa_se = np.full(n, np.nan)
    valid = np.zeros(n, dtype=bool)
    lam = setup.array.wavelength_m
    for i in range(n):
        if i == ref:
            continue
        ok = np.isfinite(s.phase[:, i]) & np.isfinite(s.phase[:, ref])
        ok_t = np.isfinite(s.toa[:, i]) & np.isfinite(s.toa[:, ref])
        if min(ok.sum(), ok_t.sum()) < MIN_BLINKS:
            continue
        z = np.exp(1j * (s.phase[ok, i] - s.phase[ok, ref]))
        zm = z.mean()
        r_len = min(abs(zm), 1.0 - 1e-15)
        phase[i] = math.atan2(zm.imag, zm.real)
        spread[i] = math.sqrt(-2.0 * math.log(r_len))
        se[i] = max(math.hypot(spread[i] / math.sqrt(ok.sum()), TWO_PI * lever[i] / lam), PHASE_SE_FLOOR_RAD)
        # Median and MAD: an NLOS blink only ever adds delay, and would drag a mean along.
        dt = s.toa[ok_t, i] - s.toa[ok_t, ref]
        tdoa[i] = float(np.median(dt))
        sd = 1.4826 * float(np.median(np.abs(dt - tdoa[i])))
        tdoa_se[i] = max(math.hypot(1.2533 * sd / math.sqrt(ok_t.sum()), lever[i] / C_M_S), TOA_SE_FLOOR_S)
        valid[i] = True
    return _PointStats(s.name, s.position, s.n_blinks, rng_m, phase, spread, se, tdoa, tdoa_se, valid)


def _check(setup: Setup, samples: Sequence[PointSamples]) -> list[str]:
    """Refuse inputs the fit cannot use; return warnings for the doubtful ones."""
    warnings: list[str] = []
    if len(samples) < MIN_POINTS:
        raise CalibrationError(f"need at least {MIN_POINTS} surveyed points, got {len(samples)}: hold the tag at "
                               f"three or more points at different distances from the array")
    names = [s.name for s in samples]
    if len(set(names)) != len(names):
        raise CalibrationError(f"point names must be unique, got {names}")
    room = setup.room
    for s in samples:
        x, y = s.position[:2]
        if not room.contains(x, y, ROOM_MARGIN_M):
            raise CalibrationError(f"point {s.name!r} at ({x:.3f}, {y:.3f}) m is outside the room "
                                   f"{room.min}..{room.max}: check the points file (metres, array frame)")
        if s.n_blinks < MIN_BLINKS:
            raise CalibrationError(f"point {s.name!r} has {s.n_blinks} blinks, at least {MIN_BLINKS} are needed: "
                                   f"record longer at that point")
        near = float(np.min(np.linalg.norm(s.position - setup.array.antennas, axis=1)))
        if near < NEAR_ARRAY_WARN_M:
            warnings.append(f"point {s.name!r} is {near:.2f} m from a receiver; receivers may saturate this "
                            f"close, prefer points at least {NEAR_ARRAY_WARN_M} m away")
    pos = np.array([s.position for s in samples])
    sep = np.linalg.norm(pos[:, None] - pos[None], axis=-1) + np.eye(len(pos)) * 1e9
    a, b = np.unravel_index(np.argmin(sep), sep.shape)
    if sep[a, b] < SAME_POINT_M:
        raise CalibrationError(f"points {names[a]!r} and {names[b]!r} are at the same place ({sep[a, b] * 100:.1f} cm "
                               f"apart): one of them was entered twice; give each point its own position")
    return warnings + geometry_advice(setup, pos, names)


def geometry_advice(setup: Setup, positions: np.ndarray, names: Sequence[str]) -> list[str]:
    """The rules of thumb for a good point set (positions (K, 3) m), as advice: whether the fit is
    good enough is decided from its posterior (:func:`solve_calibration`)."""
    out = []
    pos = np.asarray(positions, dtype=np.float64)
    sep = np.linalg.norm(pos[:, None] - pos[None], axis=-1) + np.eye(len(pos)) * 1e9
    a, b = np.unravel_index(np.argmin(sep), sep.shape)
    if sep[a, b] < MIN_POINT_SEPARATION_M:
        out.append(f"points {names[a]!r} and {names[b]!r} are only {sep[a, b]:.2f} m apart: points at least "
                   f"{MIN_POINT_SEPARATION_M} m apart carry more information")
    centre = setup.array.antennas.mean(axis=0)
    dist = np.sort(np.linalg.norm(pos - centre, axis=1))
    levels = 1 + int(np.sum(np.diff(dist) >= MIN_RANGE_LEVEL_GAP_M))
    if dist[-1] - dist[0] < MIN_RANGE_SPAN_M or levels < MIN_POINTS:
        out.append(f"the points are at similar distances from the array ({', '.join(f'{d:.2f}' for d in dist)} m): "
                   f"beta and gamma are told apart by how the bias changes with distance; points spanning at "
                   f"least {MIN_RANGE_SPAN_M} m, at {MIN_POINTS} distances {MIN_RANGE_LEVEL_GAP_M} m or more apart, "
                   f"fit better")
    return out


def _check_receivers(stats: Sequence[_PointStats], ref: int, n: int) -> list[str]:
    warnings: list[str] = []
    for st in stats:
        missing = [i for i in range(n) if i != ref and not st.valid[i]]
        if len(missing) == n - 1:
            raise CalibrationError(f"at point {st.name!r} the reference receiver {ref} (or every other receiver) "
                                   f"has fewer than {MIN_BLINKS} usable blinks: re-record there, or choose "
                                   f"another reference receiver")
        if len(missing) > MAX_MISSING_RECEIVERS:
            raise CalibrationError(f"at point {st.name!r} receivers {missing} missed the tag (more than "
                                   f"{MAX_MISSING_RECEIVERS}): clear the line of sight and re-record there")
        for i in range(n):
            if st.valid[i] and st.spread[i] > SPREAD_WARN_RAD:
                warnings.append(f"point {st.name!r}, receiver {i}: phase spread {math.degrees(st.spread[i]):.1f} deg "
                                f"is large (multipath or a moving tag?)")
    for i in range(n):
        if i == ref:
            continue
        k = sum(bool(st.valid[i]) for st in stats)
        if k < MIN_POINTS:
            raise CalibrationError(f"receiver {i} has usable blinks at only {k} of the points ({MIN_POINTS} "
                                   f"needed): check its antenna and cable, then re-record")
    return warnings


# -- the fit ---------------------------------------------------------------------------------------

class _Problem:
    """Stacked phase data and the model, parameters theta = per receiver (a_i, log B_i, gamma_i)
    with a_ref removed: theta has 3 N - 1 entries."""

    def __init__(self, stats: Sequence[_PointStats], ref: int, n: int, lam: float, prior: BiasPrior) -> None:
        self.ref, self.n, self.prior = ref, n, prior
        self.d = np.array([st.ranges for st in stats])                      # (K, N)
        self.valid = np.array([st.valid for st in stats])                   # (K, N)
        y = np.array([st.phase for st in stats]) - TWO_PI * (self.d - self.d[:, [ref]]) / lam
        self.y = np.where(self.valid, wrap_pi(np.nan_to_num(y)), 0.0)      # (K, N) observed bias difference
        se = np.array([st.phase_se for st in stats])
        self.w = np.where(self.valid, 1.0 / np.where(self.valid, se, 1.0) ** 2, 0.0)
        self.free_a = np.array([i for i in range(n) if i != ref])

    # theta <-> (a, log_b, gamma)
    def unpack(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        a = np.zeros(self.n)
        a[self.free_a] = theta[: self.n - 1]
        return a, theta[self.n - 1: 2 * self.n - 1], theta[2 * self.n - 1:]

    def pack(self, a: np.ndarray, log_b: np.ndarray, gamma: np.ndarray) -> np.ndarray:
        return np.concatenate([a[self.free_a], log_b, gamma])

    def project(self, theta: np.ndarray) -> np.ndarray:
        a, lb, g = self.unpack(theta)
        g = np.clip(g, *self.prior.gamma_bounds)
        lo, hi = self.prior.log_b_bounds(g)
        return self.pack(wrap_pi(a), np.clip(lb, lo, hi), g)

    def curves(self, log_b: np.ndarray, gamma: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """f_i(d_ki) (K, N) and log(d_ki / D0) (K, N)."""
        ld = np.log(self.d / BIAS_D0_M)
        return np.exp(log_b + gamma * ld), ld

    def residuals(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Weighted wrapped residuals (K, N) and prior z-scores (2 N,)."""
        a, lb, g = self.unpack(theta)
        f, _ = self.curves(lb, g)
        model = a + f - f[:, [self.ref]]
        res = np.sqrt(self.w) * wrap_pi(self.y - model)
        p = self.prior
        zp = np.concatenate([(g - p.gamma_mean) / p.gamma_sigma,
                             (lb - math.log(math.radians(p.bias_2m_deg))) / p.bias_2m_log_sigma])
        return res, zp

    def cost(self, theta: np.ndarray) -> float:
        res, zp = self.residuals(theta)
        return 0.5 * float(np.sum(res * res) + np.sum(zp * zp))

    def jacobian(self, theta: np.ndarray) -> np.ndarray:
        """d(stacked residuals)/d theta, shape (K N + 2 N, 3 N - 1)."""
        a, lb, g = self.unpack(theta)
        f, ld = self.curves(lb, g)
        k, n, r = self.d.shape[0], self.n, self.ref
        dm = np.zeros((k, n, 3 * n))  # d model_ki / d (a_j, logB_j, gamma_j) over all j incl. a_ref
        idx = np.arange(n)
        dm[:, idx, idx] = 1.0
        dm[:, idx, n + idx] = f
        dm[:, idx, 2 * n + idx] = f * ld
        dm[:, :, n + r] -= f[:, [r]]
        dm[:, :, 2 * n + r] -= (f * ld)[:, [r]]
        dm[:, r, :] = 0.0  # the reference's own row is identically zero
        keep = np.concatenate([self.free_a, np.arange(n, 3 * n)])
        jd = -np.sqrt(self.w)[..., None] * dm[:, :, keep]
        jp = np.zeros((2 * n, 3 * n - 1))
        jp[np.arange(n), 2 * n - 1 + np.arange(n)] = 1.0 / self.prior.gamma_sigma
        jp[n + np.arange(n), n - 1 + np.arange(n)] = 1.0 / self.prior.bias_2m_log_sigma
        return np.vstack([jd.reshape(k * n, -1), jp])

    def stacked(self, theta: np.ndarray) -> np.ndarray:
        res, zp = self.residuals(theta)
        return np.concatenate([res.ravel(), zp])


def _grid_candidates(pb: _Problem) -> list[np.ndarray]:
    """Stage 1: profile search over the reference curve and every receiver's (gamma, B) branch."""
    prior, n, ref = pb.prior, pb.n, pb.ref
    g_grid = np.linspace(*prior.gamma_bounds, _GRID_GAMMA)
    lo, hi = prior.log_b_bounds(g_grid)
    b_grid = np.linspace(np.exp(lo), np.exp(hi), _GRID_B, axis=1)            # (G, B) linear in B: even phase steps
    lb_grid = np.log(b_grid)
    pen = prior.penalty(lb_grid, g_grid[:, None]).ravel()                   # (G B,)
    gr = np.linspace(*prior.gamma_bounds, _GRID_REF_GAMMA)
    lo_r, hi_r = prior.log_b_bounds(gr)
    lbr = np.linspace(lo_r, hi_r, _GRID_REF_B, axis=1)                       # (Gr, Br) log-spaced reference
    ref_g = np.repeat(gr, _GRID_REF_B)
    ref_lb = lbr.ravel()
    ld = np.log(pb.d / BIAS_D0_M)                                            # (K, N)
    c = np.exp(ref_lb[None, :] + ref_g[None, :] * ld[:, [ref]])              # (K, R) reference curve at points
    total = prior.penalty(ref_lb, ref_g).copy()                              # (R,)
    best = {}
    for i in range(n):
        if i == ref:
            continue
        w = pb.w[:, i]
        # E[(g, b), k] = w_k exp(-j B u_k); V[k, R] = exp(j (y_k + c_kR)); |E V| is the profiled likelihood.
        u = np.exp(g_grid[:, None] * ld[None, :, i])                         # (G, K)
        e = (w[None, None, :] * np.exp(-1j * b_grid[:, :, None] * u[:, None, :])).reshape(-1, len(w))
        v = np.exp(1j * (pb.y[:, [i]] + c))
        score = np.empty(len(ref_g))
        arg = np.empty(len(ref_g), dtype=np.int64)
        for s in range(0, len(ref_g), _REF_CHUNK):
            cost = w.sum() - np.abs(e @ v[:, s:s + _REF_CHUNK]) + pen[:, None]
            arg[s:s + _REF_CHUNK] = np.argmin(cost, axis=0)
            score[s:s + _REF_CHUNK] = cost[arg[s:s + _REF_CHUNK], np.arange(cost.shape[1])]
        total += score
        best[i] = (arg, e, v)
    order = np.argsort(total, kind="stable")
    starts = []
    for rk in order[:_STARTS]:
        a = np.zeros(n)
        lb = np.empty(n)
        g = np.empty(n)
        lb[ref], g[ref] = ref_lb[rk], ref_g[rk]
        for i, (arg, e, v) in best.items():
            gi, bi = divmod(int(arg[rk]), _GRID_B)
            g[i], lb[i] = g_grid[gi], lb_grid[gi, bi]
            a[i] = float(np.angle(e[arg[rk]] @ v[:, rk]))
        starts.append(pb.pack(a, lb, g))
    return starts


def _levenberg_marquardt(pb: _Problem, theta: np.ndarray) -> tuple[np.ndarray, float]:
    """Stage 2: LM with projection on the bounds; returns the optimum and its cost."""
    theta = pb.project(theta)
    cost = pb.cost(theta)
    lam = 1e-3
    for _ in range(_LM_ITERATIONS):
        j = pb.jacobian(theta)
        r = pb.stacked(theta)
        h = j.T @ j
        grad = j.T @ r
        improved = False
        while lam < 1e12:
            step = np.linalg.solve(h + lam * np.diag(np.diag(h) + 1e-12), -grad)
            cand = pb.project(theta + step)
            c_new = pb.cost(cand)
            if c_new < cost:
                improved = True
                break
            lam *= 10.0
        if not improved:
            break
        gain = cost - c_new
        theta, cost = cand, c_new
        lam = max(lam / 10.0, 1e-9)
        if gain < 1e-12 * max(cost, 1.0):
            break
    return theta, cost


def _room_points(setup: Setup) -> np.ndarray:
    """The room grid over which calibrations are judged (M, 3), at least NEAR_ARRAY_WARN_M from
    every receiver."""
    room, ants = setup.room, setup.array.antennas
    xs = np.linspace(room.min[0], room.max[0], _ACCURACY_GRID)
    ys = np.linspace(room.min[1], room.max[1], _ACCURACY_GRID)
    gx, gy = np.meshgrid(xs, ys)
    p = np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, room.tag_z)])
    d = np.linalg.norm(p[:, None, :] - ants[None], axis=-1)
    return p[d.min(axis=1) >= NEAR_ARRAY_WARN_M]


def _field(pb: _Problem, theta: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Each receiver's phase bias relative to the reference (M, N) rad at distances d (M, N)."""
    a, lb, g = pb.unpack(theta)
    f = np.exp(lb + g * np.log(d / BIAS_D0_M))
    return a + f - f[:, [pb.ref]]


def _competing_branch(setup: Setup, pb: _Problem, theta: np.ndarray, cost: float
                      ) -> tuple[float, int, float] | None:
    """The best fit on another integer-wrap branch: (its cost minus ``cost``, the receiver, the
    RMS difference of that receiver's bias field over the room in rad), or None.

    For each non-reference receiver, with the reference curve and the others fixed at the optimum,
    the profile grid of (gamma_i, B_i) (alpha_i in closed form) visits every wrap branch; its best
    local minimum whose field differs from the optimum's by more than BRANCH_DISTINCT_DEG is
    refined with Levenberg-Marquardt on all parameters, and kept if it is still distinct.
    """
    prior, n, ref = pb.prior, pb.n, pb.ref
    d_room = np.linalg.norm(_room_points(setup)[:, None, :] - setup.array.antennas[None], axis=-1)
    if len(d_room) == 0:
        return None
    best_field = _field(pb, theta, d_room)
    g_grid = np.linspace(*prior.gamma_bounds, _GRID_GAMMA)
    lo, hi = prior.log_b_bounds(g_grid)
    b_grid = np.linspace(np.exp(lo), np.exp(hi), _GRID_B, axis=1)            # (G, B)
    lb_grid = np.log(b_grid)
    pen = prior.penalty(lb_grid, g_grid[:, None])                           # (G, B)
    a0, lb0, g0 = pb.unpack(theta)
    ld = np.log(pb.d / BIAS_D0_M)                                            # (K, N)
    ldr = np.log(d_room / BIAS_D0_M)                                         # (M, N)
    c = np.exp(lb0[ref] + g0[ref] * ld[:, ref])                              # reference curve at the points
    cr = np.exp(lb0[ref] + g0[ref] * ldr[:, ref])                            # ... over the room
    distinct = math.radians(BRANCH_DISTINCT_DEG)
    found = None
    for i in range(n):
        if i == ref:
            continue
        w = pb.w[:, i]
        u = np.exp(g_grid[:, None] * ld[None, :, i])                         # (G, K)
        z = (w[None, None, :] * np.exp(1j * (pb.y[None, None, :, i] + c[None, None, :]
                                              - b_grid[:, :, None] * u[:, None, :]))).sum(axis=2)
        prof = w.sum() - np.abs(z) + pen                                     # (G, B)
        alpha = np.angle(z)
        # every cell's field over the room against the optimum's (this receiver only)
        ur = np.exp(g_grid[:, None] * ldr[None, :, i])                       # (G, M)
        fld = alpha[:, :, None] + b_grid[:, :, None] * ur[:, None, :] - cr[None, None, :]
        diff = np.sqrt(np.mean(wrap_pi(fld - best_field[None, None, :, i]) ** 2, axis=2))
        pad = np.pad(prof, 1, constant_values=np.inf)
        local = np.ones_like(prof, dtype=bool)
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                if dx or dy:
                    local &= prof <= pad[1 + dy:1 + dy + prof.shape[0], 1 + dx:1 + dx + prof.shape[1]]
        cand = np.flatnonzero((local & (diff > distinct)).ravel())
        if len(cand) == 0:
            continue
        k = cand[np.argmin(prof.ravel()[cand])]
        gi, bi = divmod(int(k), _GRID_B)
        a1, lb1, g1 = a0.copy(), lb0.copy(), g0.copy()
        a1[i], lb1[i], g1[i] = alpha[gi, bi], lb_grid[gi, bi], g_grid[gi]
        alt, alt_cost = _levenberg_marquardt(pb, pb.pack(a1, lb1, g1))
        sep = float(np.sqrt(np.mean(wrap_pi(_field(pb, alt, d_room)[:, i] - best_field[:, i]) ** 2)))
        if sep > distinct and (found is None or alt_cost - cost < found[0]):
            found = (alt_cost - cost, i, sep)
    return found


def _predicted_accuracy(setup: Setup, pb: _Problem, theta: np.ndarray, cov: np.ndarray) -> tuple[float, float]:
    """Propagate the posterior covariance to the bias difference over the room, then to position
    through the PDoA-only linearisation (the TDoA is assumed to have resolved the phase wraps)."""
    ants, n, ref = setup.array.antennas, pb.n, pb.ref
    p = _room_points(setup)
    diff = p[:, None, :] - ants[None]
    d = np.linalg.norm(diff, axis=-1)
    if len(p) == 0:
        return float("nan"), float("nan")
    a, lb, g = pb.unpack(theta)
    ld = np.log(d / BIAS_D0_M)
    f = np.exp(lb + g * ld)
    m = len(p)
    gm = np.zeros((m, n, 3 * n))
    idx = np.arange(n)
    gm[:, idx, idx] = 1.0
    gm[:, idx, n + idx] = f
    gm[:, idx, 2 * n + idx] = f * ld
    gm[:, :, n + ref] -= f[:, [ref]]
    gm[:, :, 2 * n + ref] -= (f * ld)[:, [ref]]
    others = pb.free_a
    gm = gm[:, others][:, :, np.concatenate([others, np.arange(n, 3 * n)])]  # (M, N-1, 3N-1)
    sig = np.einsum("mip,pq,mjq->mij", gm, cov, gm)                           # (M, N-1, N-1)
    phase_rms = math.sqrt(float(np.mean(np.trace(sig, axis1=1, axis2=2))) / (n - 1))
    unit = diff[:, :, :2] / d[..., None]
    h = TWO_PI / setup.array.wavelength_m * (unit[:, others] - unit[:, [ref]])  # (M, N-1, 2)
    pos_err = np.empty(m)
    for q in range(m):
        amat = np.linalg.pinv(h[q])
        pos_err[q] = math.sqrt(max(float(np.trace(amat @ sig[q] @ amat.T)), 0.0))
    return phase_rms, float(np.median(pos_err))


def solve_calibration(setup: Setup, samples: Sequence[PointSamples], *, reference: int | None = None,
                      prior: BiasPrior = BiasPrior(), survey_sigma_m: float = SURVEY_SIGMA_M,
                      created_utc: str | None = None) -> Calibration:
    """Fit per-receiver alpha, beta, gamma and delta from blinks at K >= 3 surveyed points.

    ``reference`` defaults to :func:`default_reference`; its alpha and delta are 0 by definition.
    Raises :class:`CalibrationError` for unusable input (too few points or blinks, points outside the
    room or entered twice, receivers missing), and when the fit's own posterior says the calibration
    would be poor: a predicted phase-bias error above :data:`MAX_PREDICTED_PHASE_ERROR_DEG`, a
    predicted localization error above :data:`MAX_PREDICTED_POSITION_ERROR_M`, or another wrap
    branch fitting within :data:`BRANCH_MARGIN`. Doubtful input (the geometric rules of thumb, a
    prediction above half a limit) is reported in :attr:`Calibration.warnings`.
    """
    n = setup.array.n
    ref = default_reference(setup.array) if reference is None else int(reference)
    if not 0 <= ref < n:
        raise CalibrationError(f"reference receiver {reference} does not exist (the array has {n}: 0 .. {n - 1})")
    if not survey_sigma_m >= 0:
        raise CalibrationError(f"survey uncertainty must be >= 0 m, got {survey_sigma_m}")
    samples = list(samples)
    warnings = _check(setup, samples)
    stats = [_point_stats(setup, s, ref, survey_sigma_m) for s in samples]
    warnings += _check_receivers(stats, ref, n)

    pb = _Problem(stats, ref, n, setup.array.wavelength_m, prior)
    results = [_levenberg_marquardt(pb, t0) for t0 in _grid_candidates(pb)]
    theta, best_cost = min(results, key=lambda tc: tc[1])
    j = pb.jacobian(theta)
    cov = np.linalg.pinv(j.T @ j)
    ph_err, pos_err = _predicted_accuracy(setup, pb, theta, cov)
    advice = geometry_advice(setup, np.array([st.position for st in stats]), [st.name for st in stats])
    hint = (" (" + "; ".join(advice) + ")") if advice else ""
    if not (ph_err <= math.radians(MAX_PREDICTED_PHASE_ERROR_DEG) and pos_err <= MAX_PREDICTED_POSITION_ERROR_M):
        raise CalibrationError(
            f"these points would give a poor calibration: predicted phase-bias error {math.degrees(ph_err):.1f} deg "
            f"(limit {MAX_PREDICTED_PHASE_ERROR_DEG:g}) and localization error {pos_err * 100:.1f} cm (limit "
            f"{MAX_PREDICTED_POSITION_ERROR_M * 100:g}) from calibration alone{hint}; add a point at another "
            f"distance from the array, or re-record")
    rival = _competing_branch(setup, pb, theta, best_cost)
    if rival is not None and rival[0] < BRANCH_MARGIN:
        raise CalibrationError(
            f"two calibrations fit these points almost equally well (cost difference {rival[0]:.2f}, limit "
            f"{BRANCH_MARGIN:g}): receiver {rival[1]}'s bias differs by {math.degrees(rival[2]):.0f} deg between "
            f"them{hint}; add a point at another distance from the array to tell them apart")
    a, lb, g = pb.unpack(theta)

    # TOA offsets: a weighted mean per receiver, linear and unambiguous.
    tau = np.array([st.tdoa - (st.ranges - st.ranges[ref]) / C_M_S for st in stats])  # (K, N)
    tw = np.array([np.where(st.valid, 1.0 / np.where(st.valid, st.tdoa_se, 1.0) ** 2, 0.0) for st in stats])
    tw_sum = tw.sum(axis=0)
    delta = np.where(tw_sum > 0, np.sum(np.nan_to_num(tau) * tw, axis=0) / np.where(tw_sum > 0, tw_sum, 1.0), 0.0)
    delta_std = np.where(tw_sum > 0, 1.0 / np.sqrt(np.where(tw_sum > 0, tw_sum, 1.0)), 0.0)
    delta[ref] = delta_std[ref] = 0.0

    beta = np.exp(lb) / BIAS_D0_M ** g
    bias = HardwareBias(a, beta, g, delta)
    f, _ = pb.curves(lb, g)
    phase_res = np.where(pb.valid, wrap_pi(pb.y - (a + f - f[:, [ref]])), np.nan)
    toa_res = np.where(pb.valid, tau - delta, np.nan)
    points = tuple(PointResidual(st.name, tuple(float(v) for v in st.position), st.n_blinks,
                                 st.spread.copy(), phase_res[k].copy(), toa_res[k].copy())
                   for k, st in enumerate(stats))
    count = np.maximum(pb.valid.sum(axis=0), 1)
    phase_rms = np.sqrt(np.sum(np.nan_to_num(phase_res) ** 2, axis=0) / count)
    toa_rms = np.sqrt(np.sum(np.nan_to_num(toa_res) ** 2, axis=0) / count)

    var = np.diag(cov)
    a_std = np.zeros(n)
    a_std[pb.free_a] = np.sqrt(np.maximum(var[: n - 1], 0.0))
    lb_std = np.sqrt(np.maximum(var[n - 1: 2 * n - 1], 0.0))
    g_std = np.sqrt(np.maximum(var[2 * n - 1:], 0.0))
    # beta = B / D0**gamma: first-order propagation of (log B, gamma) with their covariance.
    cov_lb_g = np.array([cov[n - 1 + i, 2 * n - 1 + i] for i in range(n)])
    ln_d0 = math.log(BIAS_D0_M)
    beta_std = beta * np.sqrt(np.maximum(lb_std ** 2 + (ln_d0 * g_std) ** 2 - 2 * ln_d0 * cov_lb_g, 0.0))

    if len(stats) == MIN_POINTS:
        warnings.append(f"{MIN_POINTS} points determine the fit exactly, so the residuals cannot reveal a bad "
                        f"point; a 4th or 5th point would check it")
    else:
        se = np.array([st.phase_se for st in stats])
        with np.errstate(invalid="ignore"):
            z = np.abs(phase_res) / se
        for k, i in zip(*np.nonzero(np.nan_to_num(z) > RESIDUAL_WARN_SIGMA)):
            warnings.append(f"point {stats[k].name!r}, receiver {i}: phase residual "
                            f"{math.degrees(phase_res[k, i]):.1f} deg is {z[k, i]:.0f} standard errors: "
                            f"check that point's survey and line of sight")
    if ph_err > WARN_SHARE * math.radians(MAX_PREDICTED_PHASE_ERROR_DEG) \
            or pos_err > WARN_SHARE * MAX_PREDICTED_POSITION_ERROR_M:
        warnings.append(f"predicted calibration quality is marginal: phase-bias error {math.degrees(ph_err):.1f} deg, "
                        f"localization error {pos_err * 100:.1f} cm from calibration alone; a point at another "
                        f"distance from the array would improve it")
    return Calibration(
        bias=bias, reference=ref, fingerprint=setup.array.fingerprint(),
        created_utc=created_utc or datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        points=points, phase_rms_rad=phase_rms, toa_rms_s=toa_rms,
        alpha_std_rad=a_std, beta_std=beta_std, gamma_std=g_std, delta_std_s=delta_std,
        predicted_phase_error_rad=ph_err, predicted_position_error_m=pos_err, warnings=tuple(warnings))


def calibration_report(cal: Calibration) -> str:
    """Human-readable residuals and expected accuracy (``xrloc calibrate`` prints this)."""
    n = cal.bias.n
    a, b, g, dl = cal.bias.to_deg_mm()
    lines = [f"calibration for array {cal.fingerprint}, reference receiver {cal.reference} "
             f"(its alpha and delta are 0 by definition), {len(cal.points)} points", "",
             "receiver  alpha_deg  beta_deg/mm^g  gamma   delta_ns   phase_rms_deg  toa_rms_ps"]
    for i in range(n):
        lines.append(f"{i:>8}  {a[i]:9.2f}  {b[i]:13.4f}  {g[i]:5.3f}  {dl[i] * 1e9:9.3f}  "
                     f"{math.degrees(cal.phase_rms_rad[i]):13.2f}  {cal.toa_rms_s[i] * 1e12:10.1f}")
    lines += ["", "point      blinks  phase residual per receiver (deg)"]
    for p in cal.points:
        res = " ".join("    -" if not math.isfinite(v) else f"{math.degrees(v):5.1f}" for v in p.phase_residual_rad)
        lines.append(f"{p.name:<10} {p.n_blinks:>6}  {res}")
    lines += ["", f"predicted phase-bias error: {math.degrees(cal.predicted_phase_error_rad):.2f} deg rms "
                  f"(receiver relative to the reference, over the room)",
              f"predicted localization error from calibration alone: "
              f"{cal.predicted_position_error_m * 100:.2f} cm median"]
    lines += [f"warning: {w}" for w in cal.warnings]
    return "\n".join(lines)


# -- the calibration file ---------------------------------------------------------------------------

_CONSISTENCY_RAD = 1e-6
"""The [si] table must agree with the deg/mm table this closely, or one of them was edited."""


def _floats(values: Iterable[float]) -> list[float]:
    return [float(v) for v in values]


def calibration_to_mapping(cal: Calibration) -> dict[str, Any]:
    """A plain dict (TOML/JSON-able; NaN marks a missing receiver) of the calibration file's content.

    ``[receivers]`` holds the values in the released code's units (bias in degrees with d in
    millimetres, delays in ns) and is what loading uses; ``[si]`` repeats them in SI for reference.
    """
    a, b, g, dl = cal.bias.to_deg_mm()
    return {
        "kind": FILE_KIND,
        "schema": SCHEMA_VERSION,
        "array_fingerprint": cal.fingerprint,
        "created_utc": cal.created_utc,
        "reference": cal.reference,
        "receivers": {
            "alpha_deg": _floats(a),
            "beta_deg_per_mm_gamma": _floats(b),
            "gamma": _floats(g),
            "delta_ns": _floats(dl * 1e9),
            "alpha_std_deg": _floats(np.degrees(cal.alpha_std_rad)),
            "beta_std_deg_per_mm_gamma": _floats(np.degrees(cal.beta_std) / 1000.0 ** g),
            "gamma_std": _floats(cal.gamma_std),
            "delta_std_ns": _floats(cal.delta_std_s * 1e9),
            "phase_rms_deg": _floats(np.degrees(cal.phase_rms_rad)),
            "toa_rms_ps": _floats(cal.toa_rms_s * 1e12),
        },
        "si": {
            "alpha_rad": _floats(cal.bias.alpha),
            "beta_rad_per_m_gamma": _floats(cal.bias.beta),
            "gamma": _floats(cal.bias.gamma),
            "delta_s": _floats(cal.bias.delta),
        },
        "accuracy": {
            "predicted_phase_error_deg": float(math.degrees(cal.predicted_phase_error_rad)),
            "predicted_position_error_m": float(cal.predicted_position_error_m),
        },
        "warnings": list(cal.warnings),
        "points": [{
            "name": p.name,
            "position_m": _floats(p.position),
            "blinks": p.n_blinks,
            "phase_spread_deg": _floats(np.degrees(p.phase_spread_rad)),
            "phase_residual_deg": _floats(np.degrees(p.phase_residual_rad)),
            "toa_residual_ps": _floats(p.toa_residual_s * 1e12),
        } for p in cal.points],
    }


def _get(doc: Mapping[str, Any], key: str, kind: type | tuple[type, ...], where: str) -> Any:
    if key not in doc:
        raise CalibrationError(f"{where}: missing {key!r}; regenerate the file with xrloc calibrate")
    v = doc[key]
    if (isinstance(v, bool) and kind is not bool) or not isinstance(v, kind):
        raise CalibrationError(f"{where}: {key!r} has the wrong type ({type(v).__name__})")
    return v


def _array(doc: Mapping[str, Any], key: str, n: int, where: str, *, finite: bool = True,
           optional: bool = False) -> np.ndarray:
    if optional and key not in doc:
        return np.full(n, np.nan)
    raw = _get(doc, key, list, where)
    if len(raw) != n or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in raw):
        raise CalibrationError(f"{where}: {key!r} must be a list of {n} numbers (one per receiver)")
    out = np.array(raw, dtype=np.float64)
    if finite and not np.all(np.isfinite(out)):
        raise CalibrationError(f"{where}: {key!r} must be finite")
    return out


def calibration_from_mapping(doc: Mapping[str, Any], array: ArrayGeometry, source: str | None = None) -> Calibration:
    """Validate a parsed calibration file for ``array``; a calibration of another array is refused."""
    where = source or "<calibration>"
    if not isinstance(doc, Mapping):
        raise CalibrationError(f"{where}: a calibration must be a table")
    if doc.get("kind") != FILE_KIND:
        raise CalibrationError(f"{where}: not an xrloc calibration file (kind = {doc.get('kind')!r})")
    schema = _get(doc, "schema", int, where)
    if schema > SCHEMA_VERSION or schema < 1:
        raise CalibrationError(f"{where}: schema {schema} is not supported (this xrloc reads 1 .. {SCHEMA_VERSION}); "
                               f"upgrade xrloc or recalibrate")
    fp = _get(doc, "array_fingerprint", str, where)
    if fp != array.fingerprint():
        raise CalibrationError(f"{where}: made for array {fp}, but this array is {array.fingerprint()} (antenna "
                               f"positions or frequency differ): recalibrate with xrloc calibrate, or use the "
                               f"ARRAY.toml the calibration was made for")
    n = array.n
    ref = _get(doc, "reference", int, where)
    if not 0 <= ref < n:
        raise CalibrationError(f"{where}: reference receiver {ref} does not exist (the array has {n})")
    rx = _get(doc, "receivers", Mapping, where)
    rw = f"{where}: [receivers]"
    alpha = _array(rx, "alpha_deg", n, rw)
    beta = _array(rx, "beta_deg_per_mm_gamma", n, rw)
    gamma = _array(rx, "gamma", n, rw)
    delta = _array(rx, "delta_ns", n, rw) * 1e-9
    if np.any(gamma <= 0) or np.any(beta < 0):
        raise CalibrationError(f"{rw}: gamma must be positive and beta non-negative")
    if alpha[ref] != 0.0 or delta[ref] != 0.0:
        raise CalibrationError(f"{rw}: the reference receiver {ref} must have alpha = 0 and delta = 0")
    bias = HardwareBias.from_deg_mm(alpha, beta, gamma, delta)
    if "si" in doc:
        si = _get(doc, "si", Mapping, where)
        sw = f"{where}: [si]"
        si_vals = [_array(si, k, n, sw) for k in ("alpha_rad", "beta_rad_per_m_gamma", "gamma", "delta_s")]
        mine = [bias.alpha, bias.beta, bias.gamma, bias.delta]
        scale = [1.0, 1.0, 1.0, 1e-9]
        for name, x, y, s in zip(("alpha", "beta", "gamma", "delta"), si_vals, mine, scale):
            if not np.allclose(x, y, rtol=1e-9, atol=_CONSISTENCY_RAD * s):
                raise CalibrationError(f"{where}: [si] {name} disagrees with [receivers]: one of them was edited; "
                                       f"edit [receivers] only and delete [si], or recalibrate")
    acc = doc.get("accuracy", {})
    if not isinstance(acc, Mapping):
        raise CalibrationError(f"{where}: [accuracy] must be a table")
    raw_points = doc.get("points", [])
    if not isinstance(raw_points, list):
        raise CalibrationError(f"{where}: [[points]] must be an array of tables")
    points = []
    for k, p in enumerate(raw_points):
        pw = f"{where}: points[{k}]"
        if not isinstance(p, Mapping):
            raise CalibrationError(f"{pw}: must be a table")
        pos = _array(p, "position_m", 3, pw)
        points.append(PointResidual(
            str(_get(p, "name", str, pw)), tuple(float(v) for v in pos), int(_get(p, "blinks", int, pw)),
            np.radians(_array(p, "phase_spread_deg", n, pw, finite=False, optional=True)),
            np.radians(_array(p, "phase_residual_deg", n, pw, finite=False, optional=True)),
            _array(p, "toa_residual_ps", n, pw, finite=False, optional=True) * 1e-12))
    warnings = doc.get("warnings", [])
    if not isinstance(warnings, list) or not all(isinstance(w, str) for w in warnings):
        raise CalibrationError(f"{where}: 'warnings' must be a list of strings")

    def opt(key: str, scale: float) -> np.ndarray:
        return _array(rx, key, n, rw, finite=False, optional=True) * scale

    def acc_num(key: str) -> float:
        v = acc.get(key, float("nan"))
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise CalibrationError(f"{where}: accuracy.{key} must be a number")
        return float(v)

    return Calibration(
        bias=bias, reference=ref, fingerprint=fp, created_utc=str(doc.get("created_utc", "")),
        points=tuple(points), phase_rms_rad=opt("phase_rms_deg", math.pi / 180), toa_rms_s=opt("toa_rms_ps", 1e-12),
        alpha_std_rad=opt("alpha_std_deg", math.pi / 180),
        beta_std=np.radians(opt("beta_std_deg_per_mm_gamma", 1.0)) * 1000.0 ** gamma,
        gamma_std=opt("gamma_std", 1.0), delta_std_s=opt("delta_std_ns", 1e-9),
        predicted_phase_error_rad=math.radians(acc_num("predicted_phase_error_deg")),
        predicted_position_error_m=acc_num("predicted_position_error_m"), warnings=tuple(warnings))


# A tiny TOML emitter for this one schema: xrloc_core takes no third-party dependency beyond numpy
# and numba, and the standard library only reads TOML.

def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        out = ['"']
        for ch in v:
            if ch in '"\\':
                out.append("\\" + ch)
            elif ord(ch) < 0x20 or ord(ch) == 0x7F:
                out.append(f"\\u{ord(ch):04x}")
            else:
                out.append(ch)
        return "".join(out) + '"'
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def _toml_key(k: str) -> str:
    return k if k and all(c.isalnum() or c in "-_" for c in k) and k.isascii() else _toml_value(k)


def calibration_to_toml(cal: Calibration) -> str:
    """The calibration file's text (TOML, see docs/calibration.md)."""
    doc = calibration_to_mapping(cal)
    lines = ["# xrloc hardware-bias calibration. Phase bias = alpha + beta * d**gamma (degrees, d in mm),",
             "# TOA offset delta; all relative to the reference receiver. Generated by xrloc calibrate."]
    tables = {k: v for k, v in doc.items() if isinstance(v, dict)}
    arrays_of_tables = {k: v for k, v in doc.items() if isinstance(v, list) and v and isinstance(v[0], dict)}
    for k, v in doc.items():
        if k not in tables and k not in arrays_of_tables:
            lines.append(f"{_toml_key(k)} = {_toml_value(v)}")
    for name, table in tables.items():
        lines += ["", f"[{_toml_key(name)}]"]
        lines += [f"{_toml_key(k)} = {_toml_value(v)}" for k, v in table.items()]
    for name, items in arrays_of_tables.items():
        for item in items:
            lines += ["", f"[[{_toml_key(name)}]]"]
            lines += [f"{_toml_key(k)} = {_toml_value(v)}" for k, v in item.items()]
    return "\n".join(lines) + "\n"


def calibration_from_toml(text: str, array: ArrayGeometry, source: str | None = None) -> Calibration:
    """Parse calibration text (as stored by the daemon) for ``array``."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise CalibrationError(f"{source or '<calibration>'}: not valid TOML: {exc}") from None
    return calibration_from_mapping(doc, array, source)


def save_calibration(path: str | os.PathLike[str], cal: Calibration) -> None:
    """Write the calibration file (:func:`xrloc_core.files.write_text`: atomically when ``path`` is a
    regular file or new, in place when it is a FIFO or a device, through a symlink to its target)."""
    write_text(path, calibration_to_toml(cal), newline="\n")


def read_calibration(path: str | os.PathLike[str], array: ArrayGeometry) -> Calibration:
    """Read and validate a calibration file for ``array`` (all of it: bias, residuals, accuracy)."""
    path = os.fspath(path)
    try:
        with open(path, "r", encoding="utf-8") as fh:
            text = fh.read()
    except FileNotFoundError:
        raise CalibrationError(f"{path}: calibration file not found; create it with xrloc calibrate") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise CalibrationError(f"{path}: cannot read the calibration file ({exc})") from None
    return calibration_from_toml(text, array, path)


def load_calibration(path: str | os.PathLike[str], array: ArrayGeometry) -> HardwareBias:
    """The :class:`HardwareBias` stored in a calibration file, for ``TagFilter(bias=...)``."""
    return read_calibration(path, array).bias
