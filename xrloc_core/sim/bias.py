"""Plausible DW1000 hardware biases for simulation and for the emulator's biased mode.

The released XRLoc code fits, with d in millimetres and the bias in degrees, ``beta`` in 0.09 .. 1.0
and ``gamma`` in 0.74 .. 1.0 per receiver. Both ends of those ranges give a distance-dependent bias of
a few hundred degrees at 2 m (1.0 * 2000**0.74 = 277 deg, 0.09 * 2000 = 180 deg), so ``beta`` and
``gamma`` are not independent: we draw ``gamma`` and the bias at 2 m, and derive ``beta`` from them.
"""

from __future__ import annotations

import math

import numpy as np

from ..model import HardwareBias

BIAS_GAMMA_RANGE = (0.74, 1.0)
"""Exponent range of the released code's fits (dimensionless)."""
BIAS_BETA_RANGE_DEG_MM = (0.09, 1.0)
"""Coefficient range of the released code's fits, degrees per mm**gamma."""
BIAS_AT_2M_RANGE_DEG = (120.0, 400.0)
"""Distance-dependent bias at 2 m: 'a few hundred degrees' on the authors' receivers."""
BIAS_REFERENCE_MM = 2000.0
"""Distance at which the bias magnitude is drawn (mid-room in the paper's 3 x 3 m room)."""
DELAY_SIGMA_S = 1.0e-9
"""Spread of cable and antenna delays between receivers (about 20 cm of coaxial cable)."""


def random_bias(n: int, rng: np.random.Generator, *, delay_sigma_s: float = DELAY_SIGMA_S) -> HardwareBias:
    """A random :class:`HardwareBias` for ``n`` receivers with the authors' hardware magnitudes.

    alpha uniform on the circle, gamma uniform in :data:`BIAS_GAMMA_RANGE`, the bias at 2 m
    log-uniform in :data:`BIAS_AT_2M_RANGE_DEG` (beta clipped to :data:`BIAS_BETA_RANGE_DEG_MM`),
    TOA offsets normal with ``delay_sigma_s``. All draws come from ``rng``.
    """
    if n < 1:
        raise ValueError(f"need at least one receiver, got {n}")
    alpha_deg = rng.uniform(-180.0, 180.0, n)
    gamma = rng.uniform(*BIAS_GAMMA_RANGE, n)
    lo, hi = BIAS_AT_2M_RANGE_DEG
    at_2m_deg = np.exp(rng.uniform(math.log(lo), math.log(hi), n))
    beta = np.clip(at_2m_deg / BIAS_REFERENCE_MM ** gamma, *BIAS_BETA_RANGE_DEG_MM)
    delta_s = rng.normal(0.0, delay_sigma_s, n)
    return HardwareBias.from_deg_mm(alpha_deg, beta, gamma, delta_s)
