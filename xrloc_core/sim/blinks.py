"""Receiver measurements of blinks from the paper's noise model (section 4.1, FACTS.md).

Per receiver the TOA noise is sigma_tdoa / sqrt(2) and the phase noise sigma_pdoa / sqrt(2), so that
a pair difference has the paper's 150 ps and 5 deg. Each blink gets an unknown common transmit time
and carrier phase; phases are reported wrapped to [-pi, pi). Options add missed receivers and NLOS
outliers (an excess path delay and a phase that no longer follows the geometry).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..constants import C_M_S
from ..geometry import Setup
from ..measurement import Measurement
from ..model import TWO_PI, HardwareBias, expected_phase, expected_toa, wrap_pi
from .trajectory import Path


@dataclass(frozen=True)
class Impairments:
    """Non-Gaussian effects. Probabilities are per receiver and blink."""

    miss_prob: float = 0.0
    nlos_prob: float = 0.0
    nlos_excess_mean_m: float = 0.3
    """Mean extra path length of an NLOS receiver; exponentially distributed."""


def simulate_blinks(setup: Setup, positions: np.ndarray, rng: np.random.Generator, *,
                    bias: HardwareBias | None = None, impair: Impairments = Impairments(),
                    noise_scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """TOA (M, N) seconds and phase (M, N) radians for tags at ``positions`` (M, 2) or (M, 3).

    With (M, 2) the tags are at the room's ``tag_z``. NaN marks a missed receiver.
    """
    pos = np.asarray(positions, dtype=np.float64)
    if pos.ndim == 1:
        pos = pos[None]
    if pos.shape[1] == 2:
        pos = np.column_stack([pos, np.full(len(pos), setup.room.tag_z)])
    m, n = len(pos), setup.array.n
    ants = setup.array.antennas
    toa = expected_toa(pos, ants, bias)
    phase = expected_phase(pos, ants, setup.array.wavelength_m, bias)
    toa += rng.normal(0.0, setup.noise.sigma_toa_s * noise_scale, (m, n))
    phase += rng.normal(0.0, setup.noise.sigma_phase_rad * noise_scale, (m, n))
    if impair.nlos_prob > 0:
        nlos = rng.random((m, n)) < impair.nlos_prob
        excess = rng.exponential(impair.nlos_excess_mean_m, (m, n))
        toa = np.where(nlos, toa + excess / C_M_S, toa)
        phase = np.where(nlos, rng.uniform(0.0, TWO_PI, (m, n)), phase)
    toa += rng.uniform(0.0, 1e-3, (m, 1))  # unknown transmit time
    phase = wrap_pi(phase + rng.uniform(0.0, TWO_PI, (m, 1)))  # unknown transmit phase
    if impair.miss_prob > 0:
        miss = rng.random((m, n)) < impair.miss_prob
        toa[miss] = np.nan
        phase[miss] = np.nan
    return toa, phase


def simulate_track(setup: Setup, path: Path, rng: np.random.Generator, *, rate_hz: float = 100.0,
                   duration_s: float | None = None, tag: str = "t1", t0: float = 0.0,
                   bias: HardwareBias | None = None, impair: Impairments = Impairments(),
                   noise_scale: float = 1.0, jitter_s: float = 0.0
                   ) -> tuple[list[Measurement], np.ndarray]:
    """Blinks of one tag along ``path`` at ``rate_hz``; returns the measurements and the truth (M, 2)."""
    dur = path.duration_s if duration_s is None else duration_s
    count = int(math.floor(dur * rate_hz)) + 1
    t = t0 + np.arange(count) / rate_hz
    if jitter_s > 0:
        t = t + rng.uniform(0, jitter_s, count)
    truth = path.position(t - t0)
    toa, phase = simulate_blinks(setup, truth, rng, bias=bias, impair=impair, noise_scale=noise_scale)
    meas = [Measurement(tag, k, float(t[k]), toa[k], phase[k]) for k in range(count)]
    return meas, truth
