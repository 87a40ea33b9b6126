"""The paper's evaluation in simulation, every figure beside the published one and the bound.

The computations behind ``xrloc eval`` (docs/eval.md): XRLoc (SenSys 2023) section 7 (static and
moving accuracy, TDoA / PDoA microbenchmarks, aperture, antenna count, co-prime layout, bias
calibration, range and NLOS, the MAC) and the simulation of its section 2 (TWR, TDoA, AoA and their
fusion from a 1 m form factor, the heat map of its figure 2), with the baselines on the same
draws. Everything here is pure and seeded; :func:`plan` lists the tasks of a run, :func:`run_task`
computes one (in any process, in any order), :func:`assemble` pools their results into figures.

Draws. Trajectories and blinks come from :mod:`xrloc_core.sim.testbed` (the independent room, 2 %
missed and 1 % NLOS receivers per blink) or, for the project's own walk, from
:mod:`xrloc_core.sim.trajectory` and :mod:`xrloc_core.sim.blinks`. Run k uses the report seed
k of :func:`xrloc_core.accuracy.run_seed` (the filter was tuned on the other set) and the rooms
of :data:`xrloc_core.accuracy.ROOMS` in turn (or the room of ``--config``). Cases of one ``draw``
group share trajectories and noise streams run by run, so that their differences are paired.

Errors of the filter are counted from its first fix in state ``tracking`` and at the latest
from :data:`SETTLE_S` after the first blink (a single channel may never call itself tracking).
The bound of each run is the ideal linearised tracker of :mod:`xrloc_core.bound` along the same
trajectory and blinks (the same motion model rule as :mod:`xrloc_core.accuracy`) and the single-
blink Cramer-Rao bound at the counted blinks.

Baselines (:class:`System`, the paper's section 2 noise): TWR ranges with 150 ps of flight-time
noise, TDoA with 140 ps per pair, AoA with 1.5 deg per half-wavelength pair, each localized per
blink by maximum likelihood over the room (a grid, then Gauss-Newton). The brute-force grid search
of :mod:`xrloc_core.grid` on XRLoc's own blinks is the single-blink oracle.
"""

from __future__ import annotations

import math
import time
import zlib
from dataclasses import dataclass, field, replace
from typing import Any, Callable, Iterable, Sequence

import numpy as np

from .accuracy import ROOMS, run_seed
from .bound import (GROSS_ERROR_M, OrnsteinUhlenbeck, WhiteAcceleration, fisher_information,
                    pooled_error_samples, track_bound, tuned_track_bound)
from .calibration import PointSamples, solve_calibration
from .constants import C_M_S
from .errors import CalibrationError
from .filter import FilterParams, TagFilter
from .geometry import ArrayGeometry, NoiseModel, Room, Setup, paper_setup
from .grid import grid_search
from .measurement import Measurement
from .model import HardwareBias
from .sim import testbed
from .sim.bias import random_bias
from .sim.blinks import simulate_track
from .sim.trajectory import figure_eight, walk

# -- the paper's figures ---------------------------------------------------------------------------

PAPER: dict[str, tuple[float | None, float | None, str]] = {
    # key: (median cm, p90 cm, where in the paper)
    "static": (1.5, 5.5, "7.1"),
    "dynamic": (2.4, 5.3, "7.2"),
    "tdoa_only": (None, None, "7.4: printed as 2.4 cm but called an order of magnitude worse than the fusion"),
    "pdoa_only": (49.1, None, "7.4"),
    "aperture/1.0": (2.4, 5.3, "7.4 (the 1 m module: its moving figure)"),
    "aperture/0.8": (9.6, None, "7.4"),
    "aperture/0.6": (19.3, None, "7.4"),
    "aperture/0.4": (35.0, None, "7.4"),
    "antennas/6": (4.7, None, "7.4"),
    "antennas/5": (6.9, None, "7.4"),
    "antennas/4": (28.7, None, "7.4"),
    "calibration/with": (1.33, None, "7.4: 2.4 cm without is 1.8x the calibrated median"),
    "calibration/without": (2.4, None, "7.4"),
    "range/4": (6.8, None, "7.1"),
    "range/5": (15.2, None, "7.1"),
    "nlos/4": (35.3, None, "7.1"),
    "nlos/5": (34.0, None, "7.1"),
    "aoa_linear": (26.0, 43.3, "7.2 (ULoc AoA-L, moving)"),
    "aoa_linear/static": (14.6, 28.7, "7.1 (ULoc AoA-L, static)"),
    "aoa_diverse": (7.5, 17.4, "7.2 (ULoc AoA-D, moving)"),
    "aoa_diverse/static": (6.1, 13.7, "7.1 (ULoc AoA-D, static)"),
    "section2/twr_diverse": (2.9, None, "2.1, figure 2(a)"),
    "section2/twr_linear": (23.2, None, "2.1: 'over 8x' the diverse 2.9 cm"),
    "section2/tdoa_linear": (54.4, None, "2.1"),
    "section2/aoa_linear": (40.9, None, "2.1"),
    "section2/fusion": (23.3, None, "2.2, figure 2(c)"),
    "section2/xrloc": (3.3, None, "2, figure 2(d)"),
    "mac/with": (99.5, None, "7.3: over 99.5 %"),
    "mac/without": (76.0, None, "7.3: about 76 %, 56-87 % per tag"),
}
"""Published figures (median and p90 in cm, or success in %), with the paper's section."""

PAPER_LATENCY_MS = 1.2
"""Paper, section 3.3: 1.2 ms per location on a 12-core CPU (the exhaustive 1 mm grid: 61.2 s)."""

# -- settings ---------------------------------------------------------------------------------------

SETTLE_S = 1.0
"""Errors are counted from the first tracking fix, and at the latest from one second in."""
SINGLE_CHANNEL_PARAMS = FilterParams(track_sigma_m=1.0, converge_max_blinks=10 ** 6)
"""The filter with one channel: TDoA alone never shrinks the cloud below the 5 cm at which the
fused filter calls itself tracking, and would be re-seeded every 200 blinks as stuck; with the
thresholds out of the way each channel shows what it can do (PDoA alone behaves the same either way)."""
CAL_BLINKS = 300
"""Blinks per surveyed calibration point (3 s at 100 Hz, as docs/calibration.md)."""
CAL_POINTS = ((0.233, 0.333), (0.767, 0.467), (0.467, 0.867))
"""The three calibration points of docs/calibration.md, as shares of the room's width and depth
((0.7, 1.0), (2.3, 1.4), (1.4, 2.6) m in the 3 x 3 m room)."""
RANGES_M = (1.0, 2.0, 3.0, 4.0, 5.0)
RANGE_ROOM_M = (6.0, 6.0)
"""The range cases' room: 6 m wide and deep (the paper's large Env-2), the array centred on its wall."""
RANGE_HALF_ANGLE_DEG = 30.0
"""Static range points lie within +-30 deg of the array's broadside."""
BOARD_THICKNESS_M = 0.025
BOARD_PERMITTIVITY = 2.0
"""Paper, section 7: a 2.5 cm wooden board 30 cm in front of the module. Dry wood at 3.5 GHz has a
relative permittivity of about 2 (an assumption: 1.5-2.5 is typical)."""
BOARD_LOSS_DB = 6.0
"""Assumed loss of the direct path through the board: noise-limited TOA and phase errors grow as
the amplitude falls, 6 dB doubling both."""
BOARD_LOST_FIRST_PATH = 0.10
"""Assumed share of receivers per blink whose detector misses the weakened first path and takes a
reflection instead (the testbed's NLOS path: 0.3-3 ns late, a random reflection phase)."""
ORACLE_BLINKS = {"full": 30, "quick": 10}
"""Blinks per run given to the single-blink oracle (24 ms each) and to the baselines."""
HEAT_FILTER_BLINKS = 30
"""A fresh filter per heat-map trial, scored on its 30th blink (0.3 s at 100 Hz: converged)."""
SECTION2_TWR_SIGMA_S = 150e-12
SECTION2_TDOA_SIGMA_S = 140e-12
SECTION2_AOA_SIGMA_DEG = 1.5
"""Paper, section 2: TWR flight time 150 ps, TDoA 140 ps (pair), AoA 1.5 deg, all Gaussian."""
ML_COARSE_STEP_M = 0.05
"""The baselines' likelihoods are smooth: a 5 cm grid finds the basin, Gauss-Newton the optimum."""
ML_ITERATIONS = 12
CDF_QUANTILES = np.linspace(0.0, 1.0, 201)
"""Error distributions travel as 201 quantiles (the plots' CDFs)."""
MOVING_KINDS = ("ou_walk", "circle", "lemniscate", "hand_held", "stop_and_go")
"""The independent trajectory family's moving scenarios (names of :mod:`xrloc_core.accuracy`)."""


def _crc(text: str) -> int:
    return zlib.crc32(text.encode("utf-8"))


# -- array layouts ----------------------------------------------------------------------------------

@dataclass(frozen=True)
class ArrayLine:
    """The line an array lies on: ``centre`` (3,), unit ``direction`` (3,) along it, unit
    ``normal`` (2,) in the tag plane pointing into the room, and the ``aperture`` (m)."""

    centre: np.ndarray
    direction: np.ndarray
    normal: np.ndarray
    aperture: float

    def points(self, offsets: np.ndarray) -> np.ndarray:
        """Positions (K, 3) at signed offsets (K,) m from the centre along the line."""
        return self.centre[None, :] + np.asarray(offsets, dtype=np.float64)[:, None] * self.direction[None, :]


def array_line(setup: Setup) -> ArrayLine:
    """The principal line of the setup's antennas; the normal points to the room's middle."""
    a = setup.array.antennas
    c = a.mean(axis=0)
    _, _, vt = np.linalg.svd(a - c)
    u = vt[0] / np.linalg.norm(vt[0])
    if u[0] < 0 or (u[0] == 0 and u[1] < 0):
        u = -u
    proj = (a - c) @ u
    centre = c + u * (proj.max() + proj.min()) / 2.0
    n2 = np.array([-u[1], u[0]])
    norm = np.linalg.norm(n2)
    n2 = n2 / norm if norm > 1e-9 else np.array([0.0, 1.0])
    room = setup.room
    mid = np.array([(room.min[0] + room.max[0]) / 2, (room.min[1] + room.max[1]) / 2])
    if (mid - centre[:2]) @ n2 < 0:
        n2 = -n2
    return ArrayLine(centre, u, n2, float(proj.max() - proj.min()))


def coprime_offsets(m: int, n: int) -> np.ndarray:
    """A co-prime array of the pair (m, n) (Vaidyanathan and Pal 2011): n sensors every m units and
    m sensors every n units sharing the first, m + n - 1 sensors over (n - 1) m units, as offsets
    centred on zero and scaled to an aperture of 1."""
    if math.gcd(m, n) != 1 or min(m, n) < 2:
        raise ValueError(f"({m}, {n}) is not a co-prime pair of integers >= 2")
    pos = sorted({i * m for i in range(n)} | {j * n for j in range(m)})
    p = np.array(pos, dtype=np.float64)
    return (p - (p.max() + p.min()) / 2) / (p.max() - p.min())


COPRIME_PAIRS = {6: (3, 4), 4: (2, 3)}
"""Co-prime pairs for 6 sensors ({0, 3, 4, 6, 8, 9}) and 4 sensors ({0, 2, 3, 4})."""


def layout_setup(base: Setup, layout: tuple) -> Setup:
    """``base`` with its array replaced: ``("base",)`` keeps it, ``("uniform", n, aperture)`` puts n
    antennas evenly over ``aperture`` m of the base array's line (same centre), ``("coprime", n,
    aperture)`` a co-prime layout of n antennas (:data:`COPRIME_PAIRS`)."""
    if layout[0] == "base":
        return base
    kind, n, aperture = layout
    line = array_line(base)
    if kind == "uniform":
        offsets = np.linspace(-aperture / 2, aperture / 2, int(n))
    elif kind == "coprime":
        if n not in COPRIME_PAIRS:
            raise ValueError(f"no co-prime layout for {n} antennas (one of {sorted(COPRIME_PAIRS)})")
        offsets = coprime_offsets(*COPRIME_PAIRS[n]) * aperture
    else:
        raise ValueError(f"unknown layout {layout!r}")
    return replace(base, array=ArrayGeometry(line.points(offsets), base.array.frequency_hz))


def range_setup(base: Setup, size: tuple[float, float] = RANGE_ROOM_M) -> Setup:
    """The base array in a room ``size`` (wide along the array, deep along its normal) in front of
    it, so that points up to 5 m away fit. Needs an array parallel to the x axis (the usual frame)."""
    line = array_line(base)
    if abs(line.direction[1]) > 1e-6 or abs(line.normal[0]) > 1e-6:
        raise ValueError("the range cases need an array along the x axis (docs/formats.md frame)")
    cx, cy = float(line.centre[0]), float(line.centre[1])
    w, d = size
    if line.normal[1] > 0:
        room = Room((cx - w / 2, cy), (cx + w / 2, cy + d), base.room.tag_z)
    else:
        room = Room((cx - w / 2, cy - d), (cx + w / 2, cy), base.room.tag_z)
    return replace(base, room=room)


def base_setup(base: Setup | None, seed: int) -> Setup:
    """The run's setup: the given one, or the paper's module in the rooms of the accuracy runs in turn."""
    return base if base is not None else paper_setup(ROOMS[seed % len(ROOMS)])


# -- baseline measurement systems -------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class System:
    """A baseline measurement system in the tag plane (2-D positions, m). TWR: ranges to
    ``twr`` (A, 2) with ``twr_sigma_m``; TDoA: arrival times at ``tdoa`` (T, 2) with an unknown
    common offset and ``tdoa_sigma_m`` per receiver (pair sigma / sqrt 2); AoA: angles from the
    broadside ``aoa_normal`` (K, 2) of half-wavelength pairs centred at ``aoa`` (K, 2), axis
    ``aoa_axis`` (K, 2), with ``aoa_sigma_rad``."""

    name: str
    label: str
    twr: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    twr_sigma_m: float = 1.0
    tdoa: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    tdoa_sigma_m: float = 1.0
    aoa: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    aoa_axis: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    aoa_normal: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    aoa_sigma_rad: float = 1.0

    def simulate(self, pos: np.ndarray, rng: np.random.Generator) -> dict[str, np.ndarray]:
        """Measurements of tags at ``pos`` (M, 2): ``twr`` (M, A) m, ``tdoa`` (M, T) m of arrival
        (any common offset), ``aoa`` (M, K) rad."""
        m = len(pos)
        z = {}
        if len(self.twr):
            z["twr"] = _dist(pos, self.twr) + rng.normal(0.0, self.twr_sigma_m, (m, len(self.twr)))
        if len(self.tdoa):
            z["tdoa"] = (_dist(pos, self.tdoa) + rng.normal(0.0, self.tdoa_sigma_m, (m, len(self.tdoa)))
                         + rng.uniform(0.0, 100.0, (m, 1)))
        if len(self.aoa):
            z["aoa"] = self.angles(pos) + rng.normal(0.0, self.aoa_sigma_rad, (m, len(self.aoa)))
        return z

    def angles(self, pos: np.ndarray) -> np.ndarray:
        """Angles (..., K) of points (..., 2) from each pair's broadside, rad."""
        rel = pos[..., None, :] - self.aoa
        return np.arctan2((rel * self.aoa_axis).sum(-1), (rel * self.aoa_normal).sum(-1))

    def residuals(self, z: dict[str, np.ndarray], pos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Whitened residuals (M, R) and their Jacobian (M, R, 2) at positions (M, 2)."""
        res, jac = [], []
        if len(self.twr):
            d, g = _dist_grad(pos, self.twr)
            res.append((z["twr"] - d) / self.twr_sigma_m)
            jac.append(-g / self.twr_sigma_m)
        if len(self.tdoa):
            d, g = _dist_grad(pos, self.tdoa)
            r = z["tdoa"] - d
            res.append((r - r.mean(axis=1, keepdims=True)) / self.tdoa_sigma_m)
            jac.append(-(g - g.mean(axis=1, keepdims=True)) / self.tdoa_sigma_m)
        if len(self.aoa):
            rel = pos[:, None, :] - self.aoa
            a = (rel * self.aoa_axis).sum(-1)
            b = (rel * self.aoa_normal).sum(-1)
            r2 = np.maximum(a * a + b * b, 1e-12)
            th = np.arctan2(a, b)
            res.append(_wrap(z["aoa"] - th) / self.aoa_sigma_rad)
            grad = (b[..., None] * self.aoa_axis - a[..., None] * self.aoa_normal) / r2[..., None]
            jac.append(-grad / self.aoa_sigma_rad)
        return np.concatenate(res, axis=1), np.concatenate(jac, axis=1)

    def cost(self, z: dict[str, np.ndarray], cand: np.ndarray) -> np.ndarray:
        """Negative log-likelihood x 2 (M, G) of candidates (G, 2) for each of M blinks."""
        total = 0.0
        if len(self.twr):
            d = _dist(cand, self.twr)                                            # (G, A)
            total = total + (((z["twr"][:, None, :] - d[None]) / self.twr_sigma_m) ** 2).sum(-1)
        if len(self.tdoa):
            d = _dist(cand, self.tdoa)
            r = z["tdoa"][:, None, :] - d[None]
            r = r - r.mean(axis=-1, keepdims=True)
            total = total + ((r / self.tdoa_sigma_m) ** 2).sum(-1)
        if len(self.aoa):
            th = self.angles(cand)                                                # (G, K)
            total = total + ((_wrap(z["aoa"][:, None, :] - th[None]) / self.aoa_sigma_rad) ** 2).sum(-1)
        return total

    def information(self, pos: np.ndarray) -> np.ndarray:
        """Fisher information (M, 2, 2) 1/m^2 of one blink at positions (M, 2)."""
        dummy = {k: v for k, v in self.simulate(pos, np.random.default_rng(0)).items()}
        _, jac = self.residuals(dummy, pos)
        return np.einsum("mri,mrk->mik", jac, jac)

    def locate(self, z: dict[str, np.ndarray], room: Room, step_m: float = ML_COARSE_STEP_M,
               iterations: int = ML_ITERATIONS) -> np.ndarray:
        """Maximum-likelihood positions (M, 2) in the room: the best cell of a ``step_m`` grid,
        then Gauss-Newton steps (clipped to the room)."""
        xs = np.arange(room.min[0], room.max[0] + 1e-9, step_m)
        ys = np.arange(room.min[1], room.max[1] + 1e-9, step_m)
        cand = np.stack(np.meshgrid(xs, ys), axis=-1).reshape(-1, 2)
        m = len(next(iter(z.values())))
        est = np.empty((m, 2))
        for s in range(0, m, 64):                       # 64 blinks x ~3600 cells at a time
            sub = {k: v[s:s + 64] for k, v in z.items()}
            est[s:s + 64] = cand[np.argmin(self.cost(sub, cand), axis=1)]
        lo = np.array(room.min, dtype=np.float64)
        hi = np.array(room.max, dtype=np.float64)
        for _ in range(iterations):
            r, j = self.residuals(z, est)
            jtj = np.einsum("mri,mrk->mik", j, j) + np.eye(2) * 1e-9
            jtr = np.einsum("mri,mr->mi", j, r)
            est = np.clip(est - np.linalg.solve(jtj, jtr[..., None])[..., 0], lo, hi)
        return est


def _dist(pos: np.ndarray, anchors: np.ndarray) -> np.ndarray:
    return np.sqrt(((pos[..., None, :] - anchors) ** 2).sum(-1))


def _dist_grad(pos: np.ndarray, anchors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    rel = pos[:, None, :] - anchors
    d = np.sqrt((rel ** 2).sum(-1))
    return d, rel / np.maximum(d, 1e-9)[..., None]


def _wrap(x: np.ndarray) -> np.ndarray:
    return (x + math.pi) % (2 * math.pi) - math.pi


def baseline_systems(setup: Setup) -> dict[str, System]:
    """The baselines for a setup's array line and room (paper, sections 2 and 7):

    - ``twr_diverse``: TWR to six anchors at the walls (the four corners and the middles of the
      side walls, 5 cm in), the paper's figure 2(a);
    - ``twr_linear``: TWR to six antennas evenly over the array's line (figure 2(b));
    - ``tdoa_linear``: TDoA over the same six antennas;
    - ``aoa_linear``: AoA-L, three half-wavelength pairs over the array's line (ends and middle);
    - ``aoa_diverse``: AoA-D, three pairs at the middles of three walls (ULoc's triangle);
    - ``fusion``: TWR from the six antennas of the AoA-L pairs, their three AoAs and the TDoA
      between one antenna of each pair (figure 2(c)).
    """
    line = array_line(setup)
    room = setup.room
    lam = setup.array.wavelength_m
    u2 = line.direction[:2] / np.linalg.norm(line.direction[:2])
    n2 = line.normal
    c2 = line.centre[:2]
    ap = line.aperture
    s_twr = SECTION2_TWR_SIGMA_S * C_M_S
    s_toa = SECTION2_TDOA_SIGMA_S * C_M_S / math.sqrt(2.0)
    s_aoa = math.radians(SECTION2_AOA_SIGMA_DEG)
    ula = c2 + np.linspace(-ap / 2, ap / 2, 6)[:, None] * u2
    half = lam / 4
    centres = c2 + np.array([-(ap / 2 - half), 0.0, ap / 2 - half])[:, None] * u2
    axes = np.tile(u2, (3, 1))
    normals = np.tile(n2, (3, 1))
    pair_ants = np.concatenate([centres - half * u2, centres + half * u2])
    x0, y0 = room.min
    x1, y1 = room.max
    e = 0.05
    diverse = np.array([[x0 + e, y0 + e], [x1 - e, y0 + e], [x0 + e, y1 - e], [x1 - e, y1 - e],
                        [x0 + e, (y0 + y1) / 2], [x1 - e, (y0 + y1) / 2]])
    # AoA-D: pairs at the middles of the left, right and far walls, facing into the room
    d_centres = np.array([[x0 + e, (y0 + y1) / 2], [x1 - e, (y0 + y1) / 2], [(x0 + x1) / 2, y1 - e]])
    d_normals = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, -1.0]])
    d_axes = np.array([[0.0, 1.0], [0.0, 1.0], [1.0, 0.0]])
    return {
        "twr_diverse": System("twr_diverse", "TWR, six anchors at the walls", twr=diverse, twr_sigma_m=s_twr),
        "twr_linear": System("twr_linear", "TWR, six antennas over the module", twr=ula, twr_sigma_m=s_twr),
        "tdoa_linear": System("tdoa_linear", "TDoA, six antennas over the module", tdoa=ula, tdoa_sigma_m=s_toa),
        "aoa_linear": System("aoa_linear", "AoA-L: three half-wavelength pairs over the module",
                             aoa=centres, aoa_axis=axes, aoa_normal=normals, aoa_sigma_rad=s_aoa),
        "aoa_diverse": System("aoa_diverse", "AoA-D: three pairs at three walls",
                              aoa=d_centres, aoa_axis=d_axes, aoa_normal=d_normals, aoa_sigma_rad=s_aoa),
        "fusion": System("fusion", "TWR + TDoA + AoA fusion of the three pairs", twr=pair_ants, twr_sigma_m=s_twr,
                         tdoa=centres - half * u2, tdoa_sigma_m=s_toa,
                         aoa=centres, aoa_axis=axes, aoa_normal=normals, aoa_sigma_rad=s_aoa),
    }


ACCURACY_BASELINES = ("aoa_linear", "aoa_diverse", "fusion")
"""Baselines run on the accuracy section's draws (the paper's section 7 comparison and the fusion)."""
SECTION2_SYSTEMS = ("twr_diverse", "twr_linear", "tdoa_linear", "aoa_linear", "fusion")


# -- cases of the filter ----------------------------------------------------------------------------

@dataclass(frozen=True)
class Case:
    """One filter setting run over many seeds.

    ``kind``: a testbed trajectory, or ``walk`` / ``figure_eight`` (the project's generator);
    ``args`` its settings as (name, value) or (name, (lo, hi)) pairs drawn per run; ``layout`` as
    :func:`layout_setup`; ``channels`` ``both``, ``tdoa`` or ``pdoa``; ``bias`` ``none``,
    ``without`` (biased receivers, filter uncalibrated) or ``with`` (after a three-point
    calibration); ``range_m`` a static point at this distance in the range room; ``board`` the
    NLOS board; ``draw`` the group whose runs share trajectories and noise (default: the kind).
    The name is a label: cases that differ only in it are the same case (computed once)."""

    name: str = field(compare=False)
    kind: str = ""
    args: tuple = ()
    duration_s: float = 20.0
    rate_hz: float = 100.0
    layout: tuple = ("base",)
    channels: str = "both"
    bias: str = "none"
    range_m: float | None = None
    board: bool = False
    draw: str = ""
    baselines: bool = False

    @property
    def draw_group(self) -> str:
        return self.draw or self.kind


OU_ARGS = (("tau_s", 1.0), ("sigma_m_s", 1.0))


def _family_case(name: str) -> Case:
    from .accuracy import BY_NAME

    sc = BY_NAME[name]
    return Case(name, sc.kind, sc.args, sc.duration_s, sc.rate_hz, draw=name, baselines=True)


@dataclass(frozen=True, eq=False)
class CaseRun:
    """One run of a case: the counted errors (M,) m, the tracker bound's error means (M, 2) and
    covariances (M, 2, 2) and the single-blink CRLB covariances (M', 2, 2) at those blinks, the
    error at blink 5 (cold start), re-seeds, whether a calibration was refused, and per baseline
    system ``(errors (K,), crlb (K, 2, 2), tracker mean (M, 2), tracker cov (M, 2, 2))``."""

    errors: np.ndarray
    bound_mean: np.ndarray
    bound_cov: np.ndarray
    crlb_cov: np.ndarray
    error_at_5: float
    reseeds: int
    refused: bool = False
    baselines: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = field(default_factory=dict)


def _draw_args(args: tuple, rng: np.random.Generator) -> dict[str, float]:
    return {k: float(rng.uniform(*v)) if isinstance(v, tuple) else v for k, v in args}


def _range_point(setup: Setup, r: float, rng: np.random.Generator) -> np.ndarray:
    line = array_line(setup)
    a = math.radians(rng.uniform(-RANGE_HALF_ANGLE_DEG, RANGE_HALF_ANGLE_DEG))
    u2 = line.direction[:2]
    return line.centre[:2] + r * (math.cos(a) * line.normal + math.sin(a) * u2)


def _board(setup: Setup, meas: list[Measurement], pos: np.ndarray) -> list[Measurement]:
    """The board's exact excess path at each receiver's incidence angle (a slab of thickness t and
    permittivity e adds t (sqrt(e - sin^2 a) - cos a) of electrical length)."""
    ants = setup.array.antennas[:, :2]
    line = array_line(setup)
    rel = pos[:, None, :] - ants[None]
    d = np.sqrt((rel ** 2).sum(-1))
    cos_a = np.abs(rel @ line.normal) / np.maximum(d, 1e-9)
    sin2 = 1.0 - cos_a ** 2
    excess = BOARD_THICKNESS_M * (np.sqrt(BOARD_PERMITTIVITY - sin2) - cos_a)        # (M, N) m
    kw = 2 * math.pi / setup.array.wavelength_m
    return [Measurement(m.tag, m.seq, m.t, m.toa + excess[k] / C_M_S, m.phase + kw * excess[k])
            for k, m in enumerate(meas)]


def _mask(m: Measurement, channels: str) -> Measurement:
    if channels == "tdoa":
        return Measurement(m.tag, m.seq, m.t, m.toa, np.full_like(m.phase, np.nan))
    if channels == "pdoa":
        return Measurement(m.tag, m.seq, m.t, np.full_like(m.toa, np.nan), m.phase)
    return m


_UNUSED_SIGMA = 1e6
"""A channel left out of the bound gets this sigma (s or rad): its information vanishes."""


def _bound_noise(setup: Setup, scale: float, channels: str) -> NoiseModel:
    n = setup.noise
    st = n.sigma_tdoa_s * scale if channels != "pdoa" else _UNUSED_SIGMA
    sp = n.sigma_pdoa_rad * scale if channels != "tdoa" else _UNUSED_SIGMA
    return NoiseModel(st, sp)


def _tracker(kind: str, drawn: dict, setup: Setup, times, pos, vel, still, **kw):
    """The ideal tracker with :mod:`xrloc_core.accuracy`'s motion rule: the true model for OU, a
    known still regime for still tags, the best white-acceleration tracker otherwise."""
    if kind == "ou":
        return track_bound(setup, times, pos, vel, OrnsteinUhlenbeck(drawn["tau_s"], drawn["sigma_m_s"]),
                           still=still, **kw)
    if kind == "static":
        return track_bound(setup, times, pos, vel, WhiteAcceleration(1.0), still=still, **kw)
    return tuned_track_bound(setup, times, pos, vel, still=still, **kw)


def _calibrate(setup: Setup, bias: HardwareBias, rng: np.random.Generator, rate_hz: float) -> HardwareBias:
    """A three-point calibration from testbed blinks of a still tag at :data:`CAL_POINTS`."""
    r = setup.room
    w, d = r.max[0] - r.min[0], r.max[1] - r.min[1]
    samples = []
    for k, (fx, fy) in enumerate(CAL_POINTS):
        p = np.array([r.min[0] + fx * w, r.min[1] + fy * d])
        track = testbed.static(setup, rng, CAL_BLINKS / rate_hz, point=p)
        bl = testbed.blinks(setup, track, rng, rate_hz, bias=bias)
        toa = np.array([m.toa for m in bl.meas])
        ph = np.array([m.phase for m in bl.meas])
        samples.append(PointSamples(f"p{k + 1}", np.array([p[0], p[1], r.tag_z]), toa, ph))
    return solve_calibration(setup, samples).bias


def _draws(case: Case, setup: Setup, seed: int, dur: float, bias: HardwareBias | None):
    """Truth (positions, velocities, still) at the blinks, the blinks and receivers heard."""
    rng_t = np.random.default_rng([seed, _crc(case.draw_group)])
    rng_b = np.random.default_rng([seed, _crc(case.draw_group), 1])
    drawn = _draw_args(case.args, rng_t)
    if case.kind in ("walk", "figure_eight"):
        room = setup.room
        if case.kind == "walk":
            path = walk(room, rng_t, dur)
        else:
            w, d = room.max[0] - room.min[0], room.max[1] - room.min[1]
            centre = (room.min[0] + w / 2 + rng_t.uniform(-0.1, 0.1) * w, room.min[1] + 0.55 * d)
            path = figure_eight(centre, (0.6 * w, 0.4 * d), rng_t.uniform(4.0, 6.0), dur)
        meas, pos = simulate_track(setup, path, rng_b, rate_hz=case.rate_hz, duration_s=dur, bias=bias)
        t = np.array([m.t for m in meas])
        vel = path.velocity(t)
        still = np.all(vel == 0.0, axis=1)
        avail = np.isfinite(np.array([m.toa for m in meas]))
        return drawn, meas, pos, vel, still, avail
    if case.range_m is not None:
        track = testbed.static(setup, rng_t, dur, point=_range_point(setup, case.range_m, rng_t))
    else:
        track = testbed.make_track(case.kind, setup, rng_t, dur, **drawn)
    scale = 10 ** (BOARD_LOSS_DB / 20) if case.board else 1.0
    nlos = BOARD_LOST_FIRST_PATH if case.board else 0.01
    bl = testbed.blinks(setup, track, rng_b, case.rate_hz, noise_scale=scale, nlos_prob=nlos, bias=bias)
    meas = _board(setup, bl.meas, bl.pos) if case.board else bl.meas
    return drawn, meas, bl.pos, bl.vel, bl.still, ~(bl.missed | bl.nlos)


def run_case(case: Case, seed: int, base: Setup | None = None, duration_share: float = 1.0,
             baseline_blinks: int = 0) -> CaseRun:
    """Run ``case`` once with run seed ``seed`` (see the module docstring)."""
    dur = case.duration_s * duration_share
    setup0 = base_setup(base, seed)
    if case.range_m is not None:
        setup0 = range_setup(setup0)
    setup = layout_setup(setup0, case.layout)
    n = setup.array.n
    true_bias = random_bias(n, np.random.default_rng([seed, _crc("bias")])) if case.bias != "none" else None
    drawn, meas, pos, vel, still, avail = _draws(case, setup, seed, dur, true_bias)
    filter_bias = None
    refused = False
    if case.bias == "with":
        try:
            filter_bias = _calibrate(setup, true_bias, np.random.default_rng([seed, _crc("calibration")]),
                                     case.rate_hz)
        except CalibrationError:
            refused = True
    params = SINGLE_CHANNEL_PARAMS if case.channels != "both" else None
    f = TagFilter(setup, filter_bias, params, seed=seed)
    m_all = len(meas)
    err = np.full(m_all, np.nan)
    tracking = np.zeros(m_all, dtype=bool)
    for k, m in enumerate(meas):
        fix = f.update(_mask(m, case.channels))
        if fix is not None:
            err[k] = math.hypot(fix.x - pos[k, 0], fix.y - pos[k, 1])
            tracking[k] = fix.state == "tracking"
    times = np.array([m.t for m in meas])
    settle = int(np.searchsorted(times, times[0] + SETTLE_S))
    first = int(np.argmax(tracking)) if tracking.any() else m_all
    start = min(first, settle)
    sel = np.isfinite(err) & (np.arange(m_all) >= start)
    scale = 10 ** (BOARD_LOSS_DB / 20) if case.board else 1.0
    noise = _bound_noise(setup, scale, case.channels)
    kw = dict(noise=noise, available=avail, bias=true_bias)
    b = _tracker(case.kind, drawn, setup, times, pos, vel, still, **kw)
    j = fisher_information(setup, pos[sel], noise=noise, bias=true_bias, available=avail[sel])
    crlb = _inverse(j)
    e5 = float(err[4]) if m_all > 4 and np.isfinite(err[4]) else math.inf
    runs = CaseRun(err[sel], b.mean_m[sel], b.cov_m2[sel], crlb, e5, f.reseeds, refused)
    if case.baselines and baseline_blinks > 0 and case.channels == "both" and case.bias == "none":
        _baselines(runs, case, setup, seed, meas, pos, vel, still, times, drawn, sel, baseline_blinks)
    return runs


def _inverse(j: np.ndarray) -> np.ndarray:
    """Covariances (K, 2, 2) of the invertible informations among j (M, 2, 2)."""
    det = j[:, 0, 0] * j[:, 1, 1] - j[:, 0, 1] * j[:, 1, 0]
    ok = det > 1e-30 * np.maximum(j[:, 0, 0] * j[:, 1, 1], 1e-300)
    return np.linalg.inv(j[ok]) if ok.any() else np.zeros((0, 2, 2))


def _baselines(out: CaseRun, case: Case, setup: Setup, seed: int, meas, pos, vel, still, times, drawn,
               sel: np.ndarray, k: int) -> None:
    """The oracle on XRLoc's own blinks and the baselines' own blinks at the same positions."""
    counted = np.flatnonzero(sel)
    if not len(counted):
        return
    idx = np.unique(np.linspace(counted[0], counted[-1], min(k, len(counted))).astype(np.int64))
    oracle = []
    for i in idx:
        g = grid_search(setup, meas[i].toa, meas[i].phase)
        oracle.append(math.hypot(g.x - pos[i, 0], g.y - pos[i, 1]))
    j = fisher_information(setup, pos[idx], available=np.array([np.isfinite(meas[i].toa) for i in idx]))
    out.baselines["oracle"] = (np.array(oracle), _inverse(j), np.zeros((0, 2)), np.zeros((0, 2, 2)))
    rng = np.random.default_rng([seed, _crc(case.draw_group), 2])
    for name in ACCURACY_BASELINES:
        sys_ = baseline_systems(setup)[name]
        est = sys_.locate(sys_.simulate(pos[idx], rng), setup.room)
        e = np.hypot(est[:, 0] - pos[idx, 0], est[:, 1] - pos[idx, 1])
        info = sys_.information(pos)
        tb = _tracker(case.kind, drawn, setup, times, pos, vel, still, information=info)
        out.baselines[name] = (e, _inverse(info[idx]), tb.mean_m[sel], tb.cov_m2[sel])


# -- cold starts ------------------------------------------------------------------------------------

COLD_BLINKS = (5, 20, 100)
"""Cold starts are scored at these blinks (the paper: converged within five)."""
COLD_ROOMS = ((3.0, 3.0), (4.0, 3.0), (5.0, 5.0))
"""The paper's room, the accuracy runs' other room and a large one (where PDoA alone struggles)."""


def cold_rooms(base: Setup | None) -> tuple[tuple[float, float], ...]:
    """Rooms of the cold starts: :data:`COLD_ROOMS`, or the size of ``base``'s own room."""
    if base is None:
        return COLD_ROOMS
    r = base.room
    return ((r.max[0] - r.min[0], r.max[1] - r.min[1]),)


def range_possible(base: Setup | None) -> bool:
    """Whether the range cases can be laid out for ``base`` (an array along the x axis)."""
    if base is None:
        return True
    try:
        range_setup(base)
    except ValueError:
        return False
    return True


def cold_starts(room: tuple[float, float], channels: str, seeds: Sequence[int], base: Setup | None = None
                ) -> np.ndarray:
    """Errors (S, len(COLD_BLINKS)) m of fresh filters on a still tag anywhere in the paper's
    module's ``room`` (or in ``base``'s own room; 0.3 m from the walls; testbed blinks at 100 Hz)
    at the blinks of :data:`COLD_BLINKS`."""
    out = np.full((len(seeds), len(COLD_BLINKS)), math.inf)
    setup = paper_setup(room) if base is None else base
    for s, seed in enumerate(seeds):
        rng = np.random.default_rng([seed, _crc("cold")])
        track = testbed.static(setup, rng, (max(COLD_BLINKS) + 5) / 100.0)
        bl = testbed.blinks(setup, track, rng, 100.0)
        f = TagFilter(setup, params=SINGLE_CHANNEL_PARAMS if channels != "both" else None, seed=seed)
        for k, (m, p) in enumerate(zip(bl.meas[:max(COLD_BLINKS)], bl.pos)):
            fix = f.update(_mask(m, channels))
            if fix is not None and k + 1 in COLD_BLINKS:
                out[s, COLD_BLINKS.index(k + 1)] = math.hypot(fix.x - p[0], fix.y - p[1])
    return out


# -- the heat map (figure 2) ------------------------------------------------------------------------

def heat_cells(room: Room, cell_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Cell centres along x (X,) and y (Y,) of a ``cell_m`` grid over the room."""
    nx = max(int(round((room.max[0] - room.min[0]) / cell_m)), 1)
    ny = max(int(round((room.max[1] - room.min[1]) / cell_m)), 1)
    xs = room.min[0] + (np.arange(nx) + 0.5) * (room.max[0] - room.min[0]) / nx
    ys = room.min[1] + (np.arange(ny) + 0.5) * (room.max[1] - room.min[1]) / ny
    return xs, ys


def heat_row(row: int, cell_m: float, trials: int, oracle_trials: int, filter_trials: int,
             base: Setup | None = None) -> dict[str, np.ndarray]:
    """One row of the heat map: per cell of row ``row`` the errors (X, trials) m of each baseline
    of :data:`SECTION2_SYSTEMS` (single blinks, Gaussian noise of section 2), of XRLoc's single-
    blink oracle (X, oracle_trials) and of its filter at blink :data:`HEAT_FILTER_BLINKS` (X,
    filter_trials) on testbed blinks without misses or NLOS, the CRLB median of XRLoc (X,) and the
    CRLB covariances of each system (X, 2, 2)."""
    setup = base if base is not None else paper_setup((3.0, 3.0))
    xs, ys = heat_cells(setup.room, cell_m)
    y = ys[row]
    pts = np.column_stack([xs, np.full(len(xs), y)])
    rng = np.random.default_rng([run_seed("report", row), _crc("heat")])
    out: dict[str, np.ndarray] = {"x": xs, "y": np.array([y])}
    systems = baseline_systems(setup)
    rep = np.repeat(pts, trials, axis=0)
    for name in SECTION2_SYSTEMS:
        s = systems[name]
        est = s.locate(s.simulate(rep, rng), setup.room)
        out[name] = np.hypot(*(est - rep).T).reshape(len(xs), trials)
        out[name + "_crlb"] = _inv_all(s.information(pts))
    oracle = np.full((len(xs), oracle_trials), np.nan)
    filt = np.full((len(xs), filter_trials), np.nan)
    for i, p in enumerate(pts):
        blinks_needed = max(oracle_trials, HEAT_FILTER_BLINKS * filter_trials)
        track = testbed.static(setup, rng, blinks_needed / 100.0 + 0.05, point=p)
        bl = testbed.blinks(setup, track, rng, 100.0, miss_prob=0.0, nlos_prob=0.0)
        for t in range(oracle_trials):
            g = grid_search(setup, bl.meas[t].toa, bl.meas[t].phase)
            oracle[i, t] = math.hypot(g.x - p[0], g.y - p[1])
        for t in range(filter_trials):
            f = TagFilter(setup, seed=int(rng.integers(2 ** 31)))
            fix = None
            for m in bl.meas[t * HEAT_FILTER_BLINKS:(t + 1) * HEAT_FILTER_BLINKS]:
                fix = f.update(m)
            filt[i, t] = math.hypot(fix.x - p[0], fix.y - p[1]) if fix is not None else np.nan
    out["xrloc_oracle"] = oracle
    out["xrloc_filter"] = filt
    out["xrloc_crlb"] = _inv_all(fisher_information(setup, pts))
    return out


def _inv_all(j: np.ndarray) -> np.ndarray:
    """Covariances (M, 2, 2); a singular information gives an infinite covariance."""
    det = j[:, 0, 0] * j[:, 1, 1] - j[:, 0, 1] * j[:, 1, 0]
    out = np.full(j.shape, np.inf)
    ok = det > 0
    out[ok] = np.linalg.inv(j[ok])
    return out


# -- the MAC ----------------------------------------------------------------------------------------

def mac_run(tags: int, rate_hz: float, duration_s: float, mac: bool, seed: int = 1, bins: int = 120) -> dict:
    """One run of :func:`xrloc_core.sim.controller.mac_study`: its summary, the success per tag,
    over time (all tags, ``bins`` bins) and per tag over time (up to 20 tags)."""
    from .sim.controller import mac_study

    bin_s = duration_s / bins
    s = mac_study(tags, rate_hz, duration_s, mac=mac, seed=seed, bin_s=bin_s)
    out = {"summary": s.summary(), "per_tag": {k: 100 * v for k, v in s.per_tag.items()},
           "over_time": [(t, 100 * f if f == f else None) for t, f, _ in s.over_time], "bin_s": bin_s,
           "joined": s.joined, "join_s_max": s.join_s_max, "steady_from_s": s.steady_from_s}
    if tags <= 20:
        out["per_tag_over_time"] = {k: [100 * v if v == v else None for v in vals]
                                    for k, vals in s.per_tag_over_time.items()}
    return out


# -- the plan ---------------------------------------------------------------------------------------

SECTIONS = ("accuracy", "channels", "geometry", "calibration", "range", "section2", "mac", "latency")
"""The sections of a run, in report order (``--sections``)."""

MODES: dict[str, dict[str, Any]] = {
    "quick": {"runs": 4, "duration_share": 0.5, "oracle_blinks": ORACLE_BLINKS["quick"], "cold_starts": 40,
              "heat_cell_m": 0.25, "heat_trials": 8, "heat_oracle": 1, "heat_filter": 2,
              "mac_minutes": 3.0, "mac1000_minutes": 2.0},
    "full": {"runs": 16, "duration_share": 1.0, "oracle_blinks": ORACLE_BLINKS["full"], "cold_starts": 200,
             "heat_cell_m": 0.1, "heat_trials": 20, "heat_oracle": 2, "heat_filter": 4,
             "mac_minutes": 30.0, "mac1000_minutes": 5.0},
}
"""Sizes of the two modes: runs per case, share of each case's duration, oracle blinks per run,
cold starts per room and channel, the heat map's cell and trials per cell (baselines, oracle,
filter), and the MAC's simulated minutes (10 tags x 100 Hz; 1000 tags x 1 Hz)."""


def mode_config(mode: str, scale: float = 1.0) -> dict[str, Any]:
    """The sizes of ``mode`` with counts and durations multiplied by ``scale`` (0 < scale <= 1;
    at least two runs per case and one trial per cell are kept)."""
    if mode not in MODES:
        raise ValueError(f"mode must be one of {sorted(MODES)}, got {mode!r}")
    if not 0 < scale <= 1:
        raise ValueError(f"scale must be in (0, 1], got {scale}")
    c = dict(MODES[mode])
    c["mode"] = mode
    c["scale"] = scale
    if scale < 1:
        c["runs"] = max(2, int(round(c["runs"] * scale)))
        c["duration_share"] *= scale
        c["oracle_blinks"] = max(2, int(round(c["oracle_blinks"] * scale)))
        c["cold_starts"] = max(8, int(round(c["cold_starts"] * scale)))
        c["heat_cell_m"] = c["heat_cell_m"] / math.sqrt(scale)
        c["heat_trials"] = max(2, int(round(c["heat_trials"] * scale)))
        c["mac_minutes"] *= scale
        c["mac1000_minutes"] *= scale
    return c


def accuracy_cases() -> list[Case]:
    """Static and moving accuracy: still tags, the project's walk and figure eight, the family."""
    cases = [_family_case("static")]
    cases += [Case("walk", "walk", duration_s=10.0, baselines=True),
              Case("figure_eight", "figure_eight", duration_s=10.0, baselines=True)]
    cases += [_family_case(name) for name in MOVING_KINDS]
    return cases


def _micro(name: str, **kw) -> Case:
    return Case(name, "ou", OU_ARGS, 20.0, draw="micro", **kw)


FUSED = _micro("fused")


def channel_cases() -> list[Case]:
    return [FUSED, _micro("tdoa_only", channels="tdoa"), _micro("pdoa_only", channels="pdoa")]


APERTURES = ("1.0", "0.8", "0.6", "0.4")
ANTENNAS = ("6", "5", "4")
LAYOUTS = {"uniform, 6": ("uniform", 6, 1.0), "co-prime (3, 4), 6": ("coprime", 6, 1.0),
           "uniform, 4": ("uniform", 4, 1.0), "co-prime (2, 3), 4": ("coprime", 4, 1.0)}
"""Layouts over 1 m: uniform and co-prime with 6 and with 4 antennas."""


def geometry_cases(base: Setup | None = None) -> dict[str, Case]:
    """Aperture (6 antennas), antenna count (the base array's aperture) and layouts, keyed by their
    group key; equal layouts are one case (and the base array's is the fused case)."""
    base_aperture = array_line(base).aperture if base is not None else 1.0
    out: dict[str, Case] = {}
    for a in APERTURES:
        out[f"aperture/{a}"] = _micro(f"aperture {a} m", layout=_canonical(("uniform", 6, float(a)), base))
    for n in ANTENNAS:
        out[f"antennas/{n}"] = _micro(f"{n} antennas", layout=_canonical(("uniform", int(n), base_aperture), base))
    for label, lay in LAYOUTS.items():
        out[f"layout/{label}"] = _micro(label, layout=_canonical(lay, base))
    return out


def _canonical(layout: tuple, base: Setup | None) -> tuple:
    """``("base",)`` for a layout that puts the antennas where the base array has them."""
    b = base if base is not None else paper_setup((3.0, 3.0))
    a = layout_setup(b, layout).array.antennas
    same = a.shape == b.array.antennas.shape and np.allclose(a, b.array.antennas, atol=1e-9)
    return ("base",) if same else layout


def calibration_cases() -> dict[str, Case]:
    return {"calibration/unbiased": FUSED, "calibration/without": _micro("uncalibrated", bias="without"),
            "calibration/with": _micro("calibrated", bias="with")}


def range_cases() -> dict[str, Case]:
    out = {}
    for r in RANGES_M:
        out[f"range/{r:g}"] = Case(f"{r:g} m LOS", "static", duration_s=10.0, range_m=r, draw="range")
        out[f"nlos/{r:g}"] = Case(f"{r:g} m NLOS", "static", duration_s=10.0, range_m=r, board=True, draw="range")
    return out


MAC1000_MIN_S = 120.0
"""1000 tags take about 86 s of join rounds: a shorter 1000-tag run (a scaled-down smoke run)
would measure onboarding only, and is left out."""


@dataclass(frozen=True)
class Task:
    """One unit of work: ``key`` names its result, ``fn`` a function of :data:`TASKS`, ``kwargs``
    its arguments, ``cost`` a rough CPU-seconds estimate (longest first)."""

    key: tuple
    fn: str
    kwargs: dict
    cost: float


def plan(cfg: dict[str, Any], sections: Iterable[str] = SECTIONS, base: Setup | None = None) -> list[Task]:
    """The tasks of a run of size ``cfg`` (:func:`mode_config`) over ``sections``."""
    sections = set(sections)
    unknown = sections - set(SECTIONS)
    if unknown:
        raise ValueError(f"unknown sections {sorted(unknown)} (of {', '.join(SECTIONS)})")
    tasks: list[Task] = []
    seen: set[Case] = set()
    share = cfg["duration_share"]
    rate = 100.0

    def add_case(case: Case, cost_per_s: float = 0.03) -> None:
        if case in seen:
            return
        seen.add(case)
        for k in range(cfg["runs"]):
            c = case.duration_s * share * cost_per_s * (case.rate_hz / rate) + 1.0
            c += cfg["oracle_blinks"] * 0.03 if case.baselines else 0.0
            tasks.append(Task(("case", case, k), "run_case",
                              {"case": case, "seed": run_seed("report", k), "base": base,
                               "duration_share": share,
                               "baseline_blinks": cfg["oracle_blinks"] if case.baselines else 0}, c))

    if "accuracy" in sections:
        for c in accuracy_cases():
            add_case(c)
    if "channels" in sections:
        for c in channel_cases():
            add_case(c, 0.1 if c.channels == "tdoa" else 0.03)
        n = cfg["cold_starts"]
        per = 20
        for room in cold_rooms(base):
            for ch in ("both", "tdoa", "pdoa"):
                for s0 in range(0, n, per):
                    seeds = [run_seed("report", k) for k in range(s0, min(n, s0 + per))]
                    tasks.append(Task(("cold", room, ch, s0), "cold_starts",
                                      {"room": room, "channels": ch, "seeds": seeds, "base": base},
                                      0.03 * len(seeds) * room[0] * room[1]))
    if "geometry" in sections:
        for c in geometry_cases(base).values():
            add_case(c)
    if "calibration" in sections:
        for c in calibration_cases().values():
            add_case(c)
    if "range" in sections and range_possible(base):
        for c in range_cases().values():
            add_case(c)
    if "section2" in sections:
        setup = base if base is not None else paper_setup((3.0, 3.0))
        xs, ys = heat_cells(setup.room, cfg["heat_cell_m"])
        for row in range(len(ys)):
            tasks.append(Task(("heat", row), "heat_row",
                              {"row": row, "cell_m": cfg["heat_cell_m"], "trials": cfg["heat_trials"],
                               "oracle_trials": cfg["heat_oracle"], "filter_trials": cfg["heat_filter"],
                               "base": base},
                              len(xs) * (0.025 * cfg["heat_oracle"] + 0.006 * cfg["heat_filter"]
                                         + 0.002 * cfg["heat_trials"])))
    if "mac" in sections:
        for mac in (True, False):
            d10 = cfg["mac_minutes"] * 60.0
            tasks.append(Task(("mac", 10, mac), "mac_run",
                              {"tags": 10, "rate_hz": 100.0, "duration_s": d10, "mac": mac,
                               "bins": 180 if cfg["mode"] == "full" else 60}, d10 * 0.1))
            d1000 = cfg["mac1000_minutes"] * 60.0
            if d1000 >= MAC1000_MIN_S:
                tasks.append(Task(("mac", 1000, mac), "mac_run",
                                  {"tags": 1000, "rate_hz": 1.0, "duration_s": d1000, "mac": mac, "bins": 60},
                                  d1000 * 0.08 + 5.0))
    tasks.sort(key=lambda t: -t.cost)
    return tasks


TASKS: dict[str, Callable[..., Any]] = {"run_case": run_case, "cold_starts": cold_starts, "heat_row": heat_row,
                                        "mac_run": mac_run}


def run_task(task: Task) -> tuple[tuple, Any, float]:
    """Compute one task (in a worker process): ``(key, result, CPU seconds)``."""
    t0 = time.process_time()
    value = TASKS[task.fn](**task.kwargs)
    return task.key, value, time.process_time() - t0


def section_of(key: tuple) -> str:
    """The report section a task key belongs to (for the CPU time per section)."""
    if key[0] == "case":
        c = key[1]
        if c.range_m is not None:
            return "range"
        if c.bias != "none":
            return "calibration"
        if c.channels != "both" or c == FUSED:
            return "channels"
        if c.draw == "micro":
            return "geometry"
        return "accuracy"
    return {"cold": "channels", "heat": "section2", "mac": "mac"}.get(key[0], key[0])


# -- pooling ----------------------------------------------------------------------------------------

def _median(v: np.ndarray) -> float:
    f = v[np.isfinite(v)]
    return float(np.median(f)) if len(f) else math.nan


def _cm(v: float) -> float | None:
    return None if not math.isfinite(v) else round(100.0 * v, 3)


def _quantiles(e: np.ndarray) -> list[float]:
    return [float(v) for v in np.quantile(e, CDF_QUANTILES)] if len(e) else []


def figures(errors: np.ndarray, bound_mean: np.ndarray | None, bound_cov: np.ndarray | None,
            crlb_cov: np.ndarray | None, *, single_blink: bool = False, paper: str | None = None,
            runs: int = 0, extra: dict | None = None) -> dict[str, Any]:
    """One table row as a JSON-able leaf: ``median_cm``, ``p90_cm``, ``gross_pct`` (> 20 cm) of the
    errors; ``tracker_bound_median_cm`` / ``_p90_cm`` of the ideal tracker and ``crlb_median_cm`` /
    ``_p90_cm`` of the single-blink bound; ``bound_median_cm`` is the bound of the estimator's own
    class (the CRLB for single-blink estimators, the tracker for filters); the paper's figures
    (``paper_median_cm``, ``paper_p90_cm``) when it has them; ``cdf_m`` the error quantiles at
    :data:`CDF_QUANTILES` and ``bound_cdf_m`` the bound's."""
    e = errors[np.isfinite(errors)]
    out: dict[str, Any] = {"median_cm": _cm(float(np.median(e))) if len(e) else None,
                           "p90_cm": _cm(float(np.percentile(e, 90))) if len(e) else None,
                           "gross_pct": round(100 * float(np.mean(e > GROSS_ERROR_M)), 3) if len(e) else None,
                           "n": int(len(e)), "runs": runs}
    tb = None
    if bound_mean is not None and len(bound_mean):
        tb = pooled_error_samples(bound_mean, bound_cov)
        out["tracker_bound_median_cm"] = _cm(float(np.median(tb)))
        out["tracker_bound_p90_cm"] = _cm(float(np.percentile(tb, 90)))
    cb = None
    if crlb_cov is not None:
        c = crlb_cov[np.all(np.isfinite(crlb_cov.reshape(len(crlb_cov), -1)), axis=1)]
        if len(c):
            cb = pooled_error_samples(np.zeros((len(c), 2)), c)
            out["crlb_median_cm"] = _cm(float(np.median(cb)))
            out["crlb_p90_cm"] = _cm(float(np.percentile(cb, 90)))
    own = cb if single_blink else tb
    if own is not None:
        out["bound_median_cm"] = _cm(float(np.median(own)))
        out["bound_p90_cm"] = _cm(float(np.percentile(own, 90)))
        out["bound_cdf_m"] = _quantiles(own)
    if paper is not None and paper in PAPER:
        pm, pp, where = PAPER[paper]
        out["paper_median_cm"] = pm
        out["paper_p90_cm"] = pp
        out["paper_where"] = where
    out["cdf_m"] = _quantiles(e)
    if extra:
        out.update(extra)
    return out


def _runs_of(results: dict, case: Case) -> list[CaseRun]:
    return [v for k, v in sorted(((k, v) for k, v in results.items() if k[0] == "case" and k[1] == case),
                                 key=lambda kv: kv[0][2])]


def _pool_case(results: dict, case: Case, paper: str | None = None) -> dict[str, Any]:
    runs = _runs_of(results, case)
    if not runs:
        return {}
    ok = [r for r in runs if not r.refused]
    e5 = np.array([r.error_at_5 for r in runs])
    extra = {"reseeds": int(sum(r.reseeds for r in runs)),
             "within_5cm_by_blink_5_pct": round(100 * float(np.mean(e5 < 0.05)), 1)}
    if case.bias == "with":
        extra["refused"] = int(len(runs) - len(ok))
    return figures(np.concatenate([r.errors for r in ok]) if ok else np.zeros(0),
                   np.concatenate([r.bound_mean for r in ok]) if ok else None,
                   np.concatenate([r.bound_cov for r in ok]) if ok else None,
                   np.concatenate([r.crlb_cov for r in ok]) if ok else None,
                   paper=paper, runs=len(runs), extra=extra)


def _pool_runs(runs: list[CaseRun], paper: str | None = None) -> dict[str, Any]:
    return figures(np.concatenate([r.errors for r in runs]), np.concatenate([r.bound_mean for r in runs]),
                   np.concatenate([r.bound_cov for r in runs]), np.concatenate([r.crlb_cov for r in runs]),
                   paper=paper, runs=len(runs))


def _pool_baseline(runs: list[CaseRun], name: str, paper: str | None) -> dict[str, Any]:
    got = [r.baselines[name] for r in runs if name in r.baselines]
    if not got:
        return {}
    e = np.concatenate([g[0] for g in got])
    crlb = np.concatenate([g[1] for g in got])
    tm = [g[2] for g in got if len(g[2])]
    tc = [g[3] for g in got if len(g[3])]
    return figures(e, np.concatenate(tm) if tm else None, np.concatenate(tc) if tc else None, crlb,
                   single_blink=True, paper=paper, runs=len(got))


def assemble(tasks: Sequence[Task], results: dict[tuple, Any], cfg: dict[str, Any], base: Setup | None = None
             ) -> dict[str, Any]:
    """Pool the results of :func:`plan`'s tasks into the figures of every section (JSON-able)."""
    out: dict[str, Any] = {}
    cases_run = {k[1] for k in results if k[0] == "case"}

    def runs_of(case: Case) -> list[CaseRun]:
        return _runs_of(results, case)

    acc = accuracy_cases()
    if any(c in cases_run for c in acc):
        static = acc[0]
        out["static"] = _pool_case(results, static, "static")
        moving = [c for c in acc if c.name in MOVING_KINDS]
        mv = [r for c in moving for r in runs_of(c)]
        out["dynamic"] = _pool_runs(mv, "dynamic")
        out["trajectories"] = {c.name: _pool_case(results, c) for c in acc}
        proj = [r for c in acc if c.kind in ("walk", "figure_eight") for r in runs_of(c)]
        out["walk"] = _pool_runs(proj)
        st = runs_of(static)
        out["oracle"] = _pool_baseline(mv, "oracle", None)
        out["oracle"]["static"] = _pool_baseline(st, "oracle", None)
        for name, key in (("aoa_linear", "aoa_linear"), ("aoa_diverse", "aoa_diverse"), ("fusion", None)):
            out[name] = _pool_baseline(mv, name, key)
            out[name]["static"] = _pool_baseline(st, name, f"{key}/static" if key else None)
    if FUSED in cases_run:
        out["fused"] = _pool_case(results, FUSED, "aperture/1.0")
    for c in channel_cases()[1:]:
        if c in cases_run:
            out[c.name] = _pool_case(results, c, c.name)
    cold = [(k, v) for k, v in results.items() if k[0] == "cold"]
    if cold:
        cs: dict[str, Any] = {}
        for room in sorted({k[1] for k, _ in cold}):
            for ch in ("both", "tdoa", "pdoa"):
                arr = [v for k, v in cold if k[1] == room and k[2] == ch]
                if not arr:
                    continue
                a = np.concatenate(arr)
                cs.setdefault(f"{room[0]:g}x{room[1]:g}", {})[ch] = {
                    f"within_5cm_at_{b}_pct": round(100 * float(np.mean(a[:, i] < 0.05)), 1)
                    for i, b in enumerate(COLD_BLINKS)} | {
                    f"median_at_{b}_cm": _cm(float(np.median(a[:, i]))) for i, b in enumerate(COLD_BLINKS)} | {
                    "starts": int(len(a))}
        out["cold_starts"] = cs
    geo = geometry_cases(base)
    for group in ("aperture", "antennas", "layout"):
        got = {k.split("/", 1)[1]: _pool_case(results, c, k if k in PAPER else None)
               for k, c in geo.items() if k.startswith(group + "/") and c in cases_run}
        if got:
            out[group] = got
    cal = calibration_cases()
    if cal["calibration/with"] in cases_run:
        out["calibration"] = {k.split("/")[1]: _pool_case(results, c, k if k in PAPER else None)
                              for k, c in cal.items()}
    rc = range_cases()
    if any(c in cases_run for c in rc.values()):
        out["range"] = {f"{r:g}": {"los": _pool_case(results, rc[f"range/{r:g}"], f"range/{r:g}"),
                                   "nlos": _pool_case(results, rc[f"nlos/{r:g}"], f"nlos/{r:g}")}
                        for r in RANGES_M}
    heat = sorted(((k[1], v) for k, v in results.items() if k[0] == "heat"), key=lambda kv: kv[0])
    if heat:
        out["section2"] = _assemble_heat([v for _, v in heat])
    mac = {k: v for k, v in results.items() if k[0] == "mac"}
    if mac:
        out["mac"] = _assemble_mac(mac)
    return out


def _assemble_heat(rows: list[dict]) -> dict[str, Any]:
    xs = rows[0]["x"]
    ys = np.array([r["y"][0] for r in rows])
    systems = list(SECTION2_SYSTEMS) + ["xrloc_oracle", "xrloc_filter"]
    out: dict[str, Any] = {"x_m": [float(v) for v in xs], "y_m": [float(v) for v in ys], "systems": {}}
    for name in systems:
        per_cell = np.array([r[name] for r in rows])              # (Y, X, trials)
        crlb_key = name + "_crlb" if name in SECTION2_SYSTEMS else "xrloc_crlb"
        crlb = np.concatenate([r[crlb_key] for r in rows])
        paper = {"xrloc_oracle": "section2/xrloc"}.get(name, f"section2/{name}")
        if name == "xrloc_filter":
            # a still tag known to be still: the ideal tracker's information after k blinks is k times one blink's
            ok = np.all(np.isfinite(crlb.reshape(len(crlb), -1)), axis=1)
            c = crlb[ok] / HEAT_FILTER_BLINKS
            leaf = figures(per_cell.ravel(), np.zeros((len(c), 2)), c, crlb, paper=None)
        else:
            leaf = figures(per_cell.ravel(), None, None, crlb, single_blink=True, paper=paper)
        leaf.pop("cdf_m")
        leaf.pop("bound_cdf_m", None)
        leaf["map_median_cm"] = [[_cm(_median(cell)) for cell in row] for row in per_cell]
        out["systems"][name] = leaf
    crlb = np.array([r["xrloc_crlb"] for r in rows])               # (Y, X, 2, 2)
    med = np.array([[float(np.median(pooled_error_samples(np.zeros((1, 2)), c[None])))
                     if np.all(np.isfinite(c)) else math.inf for c in row] for row in crlb])
    out["xrloc_crlb_map_cm"] = [[_cm(v) for v in row] for row in med]
    return out


def _assemble_mac(mac: dict) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for (_, tags, on), r in mac.items():
        key = "with" if on else "without"
        s = dict(r["summary"])
        s["per_tag_pct"] = {k: round(v, 3) for k, v in r["per_tag"].items()}
        s["over_time_pct"] = [(round(t, 3), None if f is None else round(f, 3)) for t, f in r["over_time"]]
        s["bin_s"] = r["bin_s"]
        s["duration_s"] = r["over_time"][-1][0] + r["bin_s"] if r["over_time"] else 0.0
        if "per_tag_over_time" in r:
            s["per_tag_over_time_pct"] = r["per_tag_over_time"]
        if tags == 10:
            pm, _, where = PAPER[f"mac/{key}"]
            s["paper_success_pct"] = pm
            s["paper_where"] = where
            out[key] = s
        else:
            out.setdefault("tags_1000", {})[key] = s
    return out
