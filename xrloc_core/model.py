"""The measurement model: what each receiver should report for a tag at a given position.

For receiver i at x_i and a tag at p, with d_i = |p - x_i|::

    toa_i   = t0   + d_i / c + delta_i                                  (seconds)
    phase_i = phi0 + 2 pi d_i / lambda + alpha_i + beta_i * d_i**gamma_i  (radians, mod 2 pi)

t0 (transmit time) and phi0 (transmit carrier phase) are unknown and common to all receivers of one
blink, so only differences between receivers carry information: TDoA_ij = toa_i - toa_j and
PDoA_ij = phase_i - phase_j (wrapped). The hardware bias follows the paper's section 4.2
(alpha constant, beta * d**gamma distance dependent); ``delta_i`` is the receiver's cable and antenna
delay. Only differences of the biases between receivers are observable; calibrations report them
relative to a reference receiver.

Internally the bias is SI (radians, metres); :meth:`HardwareBias.from_deg_mm` takes the units in
which the authors' released code fits it (degrees, millimetres).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .constants import C_M_S

TWO_PI = 2.0 * math.pi


def wrap_pi(x: np.ndarray | float) -> np.ndarray | float:
    """Wrap angles to [-pi, pi)."""
    return (np.asarray(x) + math.pi) % TWO_PI - math.pi


@dataclass(frozen=True)
class HardwareBias:
    """Per-receiver phase bias ``alpha + beta * d**gamma`` (rad, rad/m**gamma, -) and TOA offset (s).

    All arrays have shape (N,). :meth:`identity` is the unbiased model used until a calibration exists.
    """

    alpha: np.ndarray
    beta: np.ndarray
    gamma: np.ndarray
    delta: np.ndarray

    def __post_init__(self) -> None:
        arrays = []
        for name in ("alpha", "beta", "gamma", "delta"):
            a = np.ascontiguousarray(np.asarray(getattr(self, name), dtype=np.float64))
            if a.ndim != 1:
                raise ValueError(f"bias {name} must be one-dimensional, got shape {a.shape}")
            if not np.all(np.isfinite(a)):
                raise ValueError(f"bias {name} must be finite")
            a.setflags(write=False)
            object.__setattr__(self, name, a)
            arrays.append(a)
        if len({a.shape for a in arrays}) != 1:
            raise ValueError("bias arrays must all have the same length")

    @property
    def n(self) -> int:
        return int(self.alpha.shape[0])

    @classmethod
    def identity(cls, n: int) -> "HardwareBias":
        z = np.zeros(n)
        return cls(z, z, np.ones(n), z)

    @classmethod
    def from_deg_mm(cls, alpha_deg, beta_deg_per_mm_gamma, gamma, delta_s) -> "HardwareBias":
        """Bias given as ``alpha_deg + beta * d_mm**gamma`` degrees (the released code's units)."""
        gamma = np.asarray(gamma, dtype=np.float64)
        beta = np.radians(np.asarray(beta_deg_per_mm_gamma, dtype=np.float64)) * 1000.0 ** gamma
        return cls(np.radians(alpha_deg), beta, gamma, np.asarray(delta_s, dtype=np.float64))

    def to_deg_mm(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Inverse of :meth:`from_deg_mm`: (alpha_deg, beta_deg_per_mm_gamma, gamma, delta_s)."""
        return (np.degrees(self.alpha), np.degrees(self.beta) / 1000.0 ** self.gamma,
                self.gamma.copy(), self.delta.copy())

    def phase_bias(self, d: np.ndarray) -> np.ndarray:
        """Phase bias (rad) at distances ``d`` (..., N) in metres."""
        return self.alpha + self.beta * np.power(np.maximum(d, 1e-6), self.gamma)

    @property
    def is_identity(self) -> bool:
        return bool(np.all(self.alpha == 0) and np.all(self.beta == 0) and np.all(self.delta == 0))


def ranges(positions: np.ndarray, antennas: np.ndarray) -> np.ndarray:
    """Distances (M, N) in metres from positions (M, 3) to antennas (N, 3)."""
    p = np.asarray(positions, dtype=np.float64)
    return np.sqrt(np.sum((p[:, None, :] - antennas[None, :, :]) ** 2, axis=-1))


def expected_toa(positions: np.ndarray, antennas: np.ndarray, bias: HardwareBias | None = None) -> np.ndarray:
    """Expected TOA (M, N) in seconds, up to the unknown common transmit time."""
    d = ranges(positions, antennas)
    toa = d / C_M_S
    return toa if bias is None else toa + bias.delta


def expected_phase(positions: np.ndarray, antennas: np.ndarray, wavelength_m: float,
                   bias: HardwareBias | None = None) -> np.ndarray:
    """Expected carrier phase (M, N) in radians, unwrapped, up to the common transmit phase."""
    d = ranges(positions, antennas)
    ph = TWO_PI * d / wavelength_m
    return ph if bias is None else ph + bias.phase_bias(d)


def expected_tdoa(positions, antennas, i: int, j: int, bias: HardwareBias | None = None) -> np.ndarray:
    """Expected TDoA_ij = toa_i - toa_j (M,) in seconds."""
    t = expected_toa(positions, antennas, bias)
    return t[:, i] - t[:, j]


def expected_pdoa(positions, antennas, wavelength_m: float, i: int, j: int,
                  bias: HardwareBias | None = None) -> np.ndarray:
    """Expected PDoA_ij = phase_i - phase_j (M,) wrapped to [-pi, pi)."""
    ph = expected_phase(positions, antennas, wavelength_m, bias)
    return wrap_pi(ph[:, i] - ph[:, j])
