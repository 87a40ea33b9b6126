"""The robust TDoA + PDoA likelihood of tag positions for one blink (checked public wrapper).

The maths (see :mod:`xrloc_core.kernels.likelihood` and docs/filter.md): exact near-field ranges,
the hardware bias ``alpha_i + beta_i d_i**gamma_i`` and TOA offset ``delta_i`` evaluated at each
candidate position, the unknown transmit time and phase removed by pair differences (equivalent to
profiling the common offset out of a Gaussian), wrapped phase residuals, and every pair term
truncated at ``cap_sigma**2`` so that outliers (NLOS, a bad receiver) have bounded influence.
Any subset of receivers works; TOA and phase may be missing independently (NaN).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .constants import C_M_S
from .geometry import Setup
from .kernels.likelihood import _loglik, _pack
from .model import TWO_PI, HardwareBias


@dataclass(frozen=True)
class LikelihoodParams:
    """Noise inflation and outlier caps of the robust likelihood (dimensionless)."""

    tdoa_inflation: float = 1.0
    """Multiplies the setup's TDoA sigma; 1.0 = the design noise, the filter needs no more."""
    pdoa_inflation: float = 1.0
    """Multiplies the setup's PDoA sigma."""
    tdoa_cap_sigma: float = 5.0
    """A pair residual beyond 5 sigma counts as an outlier: its cost stops growing (25 / n). Lower
    caps flatten the likelihood along the weak range axis and let the filter drift."""
    pdoa_cap_sigma: float = 5.0
    """Same for phase: an NLOS phase (uniformly random) or a wrong ambiguity costs at most this."""

    def __post_init__(self) -> None:
        for name in ("tdoa_inflation", "pdoa_inflation", "tdoa_cap_sigma", "pdoa_cap_sigma"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number, got {v!r}")


@dataclass(frozen=True, eq=False)
class ModelArrays:
    """Kernel-ready, C-contiguous float64 arrays of one array geometry and bias (R receivers).

    ants (R, 3) m; kwave = 2 pi / lambda (rad/m); alpha (R,) rad; beta (R,) rad/m**gamma; gamma (R,);
    delta_m (R,) = c * delta, metres; tag_z in metres.
    """

    ants: np.ndarray
    kwave: float
    alpha: np.ndarray
    beta: np.ndarray
    gamma: np.ndarray
    delta_m: np.ndarray
    tag_z: float

    @property
    def n(self) -> int:
        return int(self.ants.shape[0])


def model_arrays(setup: Setup, bias: HardwareBias | None = None) -> ModelArrays:
    """Pack a setup and bias for the kernels; raises ValueError when the bias has another size."""
    n = setup.array.n
    b = HardwareBias.identity(n) if bias is None else bias
    if b.n != n:
        raise ValueError(f"bias has {b.n} receivers, the array has {n}")
    c = lambda a: np.array(a, dtype=np.float64, order="C")  # writeable copies: one kernel specialisation
    return ModelArrays(c(setup.array.antennas), TWO_PI / setup.array.wavelength_m, c(b.alpha),
                       c(b.beta), c(b.gamma), c(b.delta * C_M_S), float(setup.room.tag_z))


def pack_lp(setup: Setup, params: LikelihoodParams) -> np.ndarray:
    """Packed tunables (LP_SIZE,) for the kernel from the setup's pair noise and ``params``."""
    st = setup.noise.sigma_tdoa_s * C_M_S * params.tdoa_inflation
    sp = setup.noise.sigma_pdoa_rad * params.pdoa_inflation
    return np.array([1.0 / st**2, params.tdoa_cap_sigma**2, 2.0 / sp**2, params.pdoa_cap_sigma**2])


def pack_measurement(toa: np.ndarray, phase: np.ndarray, n: int
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int, int]:
    """(rho m, phase rad, vt, vp, n_toa, n_phase) for the kernel from TOA (N,) s and phase (N,) rad.

    NaN marks a missed receiver. TOA is centred on its valid mean before the conversion to metres
    (the common offset is irrelevant and centring keeps the residuals' precision); missing entries
    become 0 with vt / vp = 0.0. Raises ValueError for a wrong shape or an infinite value.
    """
    toa = np.ascontiguousarray(toa, dtype=np.float64)
    phase = np.ascontiguousarray(phase, dtype=np.float64)
    if toa.shape != (n,) or phase.shape != (n,):
        raise ValueError(f"toa and phase must have shape ({n},), got {toa.shape} and {phase.shape}")
    rho = np.empty(n)
    ph = np.empty(n)
    vt = np.empty(n)
    vp = np.empty(n)
    nt, npp = _pack(toa, phase, C_M_S, rho, ph, vt, vp)
    if nt < 0:
        raise ValueError("toa and phase must be finite or NaN (missed)")
    return rho, ph, vt, vp, int(nt), int(npp)


def log_likelihood(setup: Setup, toa: np.ndarray, phase: np.ndarray, positions: np.ndarray,
                   bias: HardwareBias | None = None, params: LikelihoodParams | None = None
                   ) -> np.ndarray:
    """Robust log-likelihood (M,) of tag positions (M, 2) in metres (at the room's tag_z).

    toa (N,) seconds and phase (N,) radians with NaN where a receiver missed the blink. With fewer
    than two valid TOAs (phases) that channel contributes nothing.
    """
    ma = model_arrays(setup, bias)
    lp = pack_lp(setup, params or LikelihoodParams())
    rho, ph, vt, vp, _, _ = pack_measurement(toa, phase, ma.n)
    pos = np.asarray(positions, dtype=np.float64)
    if pos.ndim != 2 or pos.shape[1] != 2:
        raise ValueError(f"positions must have shape (M, 2), got {pos.shape}")
    if not np.all(np.isfinite(pos)):
        raise ValueError("positions must be finite")
    px = np.ascontiguousarray(pos[:, 0])
    py = np.ascontiguousarray(pos[:, 1])
    m = len(px)
    out = np.empty(m)
    work = np.empty((3, ma.n, max(m, 1)))
    _loglik(px, py, m, ma.tag_z, ma.ants, ma.kwave, ma.alpha, ma.beta, ma.gamma, ma.delta_m,
            rho, ph, vt, vp, lp, work, out)
    return out
