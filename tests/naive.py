"""Slow, obvious references for the numba kernels: explicit loops over positions and pairs, built
on :mod:`xrloc_core.model` (the public measurement model), not on the kernels' algebra.

The full filter step's numpy twin lives in the package (:mod:`xrloc_core.kernels.reference`)
because ``xrloc bench core`` times it; it is re-exported here for the tests.
"""

from __future__ import annotations

import itertools
import math

import numpy as np

from xrloc_core.geometry import Setup
from xrloc_core.kernels.reference import step as reference_step  # noqa: F401  (re-export)
from xrloc_core.likelihood import LikelihoodParams
from xrloc_core.model import HardwareBias, expected_phase, expected_toa, wrap_pi

BIAS_MIN_DISTANCE_M = 0.05 * 2.0 / 3.0
"""The kernel holds the distance bias constant closer than this to an antenna."""


def naive_loglik(setup: Setup, toa: np.ndarray, phase: np.ndarray, positions: np.ndarray,
                 bias: HardwareBias | None = None, params: LikelihoodParams | None = None) -> np.ndarray:
    """Robust log-likelihood (M,) by pair differences of measured minus expected TDoA and PDoA."""
    params = params or LikelihoodParams()
    n = setup.array.n
    bias = bias or HardwareBias.identity(n)
    s_t = setup.noise.sigma_tdoa_s * params.tdoa_inflation          # pair sigma, seconds
    s_p = setup.noise.sigma_pdoa_rad * params.pdoa_inflation        # pair sigma, radians
    cap_t = params.tdoa_cap_sigma ** 2
    cap_p = params.pdoa_cap_sigma ** 2
    vt = [i for i in range(n) if math.isfinite(toa[i])]
    vp = [i for i in range(n) if math.isfinite(phase[i])]
    out = np.zeros(len(positions))
    for k, (x, y) in enumerate(positions):
        p = np.array([[x, y, setup.room.tag_z]])
        e_toa = expected_toa(p, setup.array.antennas, bias)[0]
        d = np.linalg.norm(setup.array.antennas - p[0], axis=1)
        # the bias at max(d, BIAS_MIN_DISTANCE_M), like the kernel
        e_ph = expected_phase(p, setup.array.antennas, setup.array.wavelength_m)[0] \
            + bias.phase_bias(np.maximum(d, BIAS_MIN_DISTANCE_M))
        total = 0.0
        if len(vt) >= 2:
            acc = 0.0
            for i, j in itertools.combinations(vt, 2):
                resid = (toa[i] - toa[j]) - (e_toa[i] - e_toa[j])     # TDoA residual, s
                acc += min((resid / s_t) ** 2, cap_t)
            total -= acc / len(vt)
        if len(vp) >= 2:
            acc = 0.0
            for i, j in itertools.combinations(vp, 2):
                resid = float(wrap_pi((phase[i] - phase[j]) - (e_ph[i] - e_ph[j])))  # PDoA residual
                acc += min(2.0 * (1.0 - math.cos(resid)) / s_p ** 2, cap_p)
            total -= acc / len(vp)
        out[k] = total
    return out


def exact_gaussian_loglik(residuals_m: np.ndarray, sigma_receiver_m: float) -> float:
    """-sum (r_i - mean r)^2 / (2 s^2): a Gaussian with the common offset profiled out."""
    r = np.asarray(residuals_m, dtype=np.float64)
    return float(-np.sum((r - r.mean()) ** 2) / (2.0 * sigma_receiver_m ** 2))


