"""The UWB channel from one tag to the six receivers: flight time, carrier phase, power, NLOS, multipath.

The geometric part is the localization core's own measurement model (:func:`xrloc_core.model.expected_toa`
and :func:`~xrloc_core.model.expected_phase`, hardware bias included), the noise is the paper's
(:class:`xrloc_core.geometry.NoiseModel`, per receiver sigma / sqrt 2), and the NLOS and miss options are
:class:`xrloc_core.sim.blinks.Impairments`, so that simulated and localized physics cannot drift apart.

Multipath (paper, section 4.3): reflections whose extra path exceeds the ~30 cm pulse width are
resolved by the first-path detector and change nothing. A reflector closer than that (a table top,
a ceiling just above the module) merges with the first path. The model is an image source at
``multipath_plane_m`` below the antenna plane: extra path ``e = sqrt(d^2 + (2 h)^2) - d``; with
``e < PULSE_WIDTH_M`` the first-path sample becomes ``1 + w exp(-j 2 pi e / lambda)`` with
``w = reflectivity * (1 - e / PULSE_WIDTH_M)``, which shifts the phase by its argument and the TOA by
``e / c * w / (1 + w)``. Both follow the geometry, so a static tag sees a constant bias, as on hardware.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..constants import C_M_S
from ..geometry import Setup
from ..model import TWO_PI, HardwareBias, expected_phase, expected_toa, ranges
from .blinks import Impairments

PULSE_WIDTH_M = 0.30
"""A 1 ns UWB pulse spans 30 cm: closer reflections merge with the first path (paper, section 4.3)."""

RX_LEVEL_1M_DBM = -75.0
"""Received level at 1 m: DW1000 at -41.3 dBm/MHz over 500 MHz, 0 dBi antennas, channel 1 path loss."""

LOS_FP_GAP_DB = (0.5, 3.0)
"""Range of RX level minus first-path level in line of sight (FACTS: < 6 dB)."""

NLOS_ATTENUATION_DB = 12.0
"""First-path loss through an obstacle; RX - FP then exceeds 10 dB, the NLOS heuristic (FACTS)."""


@dataclass(frozen=True)
class ChannelModel:
    """Options of the channel. ``noise_scale`` multiplies the setup's noise sigmas; ``impair`` adds misses
    and NLOS receivers; ``multipath_plane_m`` (metres below the antennas, ``None``: off) and
    ``multipath_reflectivity`` (0..1) configure the merged reflection; ``shadowing_db`` is the
    per-blink spread of received power."""

    noise_scale: float = 1.0
    impair: Impairments = field(default_factory=Impairments)
    multipath_plane_m: float | None = None
    multipath_reflectivity: float = 0.5
    shadowing_db: float = 1.0

    def __post_init__(self) -> None:
        if not (self.noise_scale >= 0 and math.isfinite(self.noise_scale)):
            raise ValueError("noise_scale must be a non-negative number")
        if self.multipath_plane_m is not None and not self.multipath_plane_m > 0:
            raise ValueError("multipath_plane_m must be positive (metres below the antennas)")
        if not 0 <= self.multipath_reflectivity <= 1:
            raise ValueError("multipath_reflectivity must be in [0, 1]")
        for name in ("miss_prob", "nlos_prob"):
            p = getattr(self.impair, name)
            if not 0 <= p <= 1:
                raise ValueError(f"{name} must be a probability, got {p}")


@dataclass(frozen=True, eq=False)
class Observation:
    """What the N receivers physically get from one blink, before quantisation. Arrays have shape (N,).

    ``flight_s``: flight time plus the receiver's TOA offset, noise, NLOS and multipath delay (s);
    ``phase_rad``: carrier phase relative to the transmitter's (unwrapped, noise and bias included);
    ``rx_level_dbm`` and ``fp_level_dbm``: total and first-path received power; ``nlos``: blocked
    first path; ``missed``: the receiver did not detect the blink at all.
    """

    flight_s: np.ndarray
    phase_rad: np.ndarray
    rx_level_dbm: np.ndarray
    fp_level_dbm: np.ndarray
    nlos: np.ndarray
    missed: np.ndarray


def _multipath(d: np.ndarray, model: ChannelModel, wavelength_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Phase shift (rad) and delay (s) (N,) of the merged floor/table reflection."""
    if model.multipath_plane_m is None or model.multipath_reflectivity == 0:
        return np.zeros_like(d), np.zeros_like(d)
    excess = np.sqrt(d ** 2 + (2.0 * model.multipath_plane_m) ** 2) - d
    w = np.where(excess < PULSE_WIDTH_M, model.multipath_reflectivity * (1.0 - excess / PULSE_WIDTH_M), 0.0)
    sample = 1.0 + w * np.exp(-1j * TWO_PI * excess / wavelength_m)
    return np.angle(sample), excess / C_M_S * w / (1.0 + w)


def observe(setup: Setup, position: np.ndarray, rng: np.random.Generator, model: ChannelModel,
            bias: HardwareBias | None = None) -> Observation:
    """One blink from a tag at ``position`` (3,) metres, seen by the setup's N receivers."""
    p = np.asarray(position, dtype=np.float64).reshape(1, 3)
    ants = setup.array.antennas
    n = setup.array.n
    lam = setup.array.wavelength_m
    d = ranges(p, ants)[0]
    flight = expected_toa(p, ants, bias)[0]
    phase = expected_phase(p, ants, lam, bias)[0]
    mp_phase, mp_delay = _multipath(d, model, lam)
    flight = flight + mp_delay + rng.normal(0.0, setup.noise.sigma_toa_s * model.noise_scale, n)
    phase = phase + mp_phase + rng.normal(0.0, setup.noise.sigma_phase_rad * model.noise_scale, n)
    rx = RX_LEVEL_1M_DBM - 20.0 * np.log10(np.maximum(d, 0.05)) + rng.normal(0.0, model.shadowing_db, n)
    fp = rx - rng.uniform(*LOS_FP_GAP_DB, n)
    nlos = rng.random(n) < model.impair.nlos_prob
    if np.any(nlos):
        # The blocked direct path arrives late through the obstacle, its phase no longer follows the geometry.
        excess = rng.exponential(model.impair.nlos_excess_mean_m, n)
        flight = np.where(nlos, flight + excess / C_M_S, flight)
        phase = np.where(nlos, rng.uniform(0.0, TWO_PI, n), phase)
        fp = np.where(nlos, fp - NLOS_ATTENUATION_DB, fp)
    missed = rng.random(n) < model.impair.miss_prob
    return Observation(flight, phase, rx, fp, nlos, missed)
