"""Explicit-state random numbers for the kernels: xoshiro256** (Blackman and Vigna 2018).

The state is a uint64 array (4,) owned by one filter, so filters never share a generator and a
filter replays exactly from its seed. Normals come from the Box-Muller transform.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .likelihood import _sincos

TWO_PI = 2.0 * math.pi
INV_2_53 = 1.0 / 9007199254740992.0
"""Uniforms are the top 53 bits of a draw times 2**-53."""


def seed_state(seed: int | None) -> np.ndarray:
    """A fresh generator state (4,) uint64 from ``seed`` (None: from the OS entropy pool)."""
    state = np.random.SeedSequence(seed).generate_state(4, np.uint64)
    if not state.any():  # the all-zero state is the generator's only fixed point
        state[0] = 1
    return state


@njit(cache=True, nogil=True, inline="always")
def _rotl(x, k):
    return (x << np.uint64(k)) | (x >> np.uint64(64 - k))


@njit(cache=True, nogil=True)
def _fill_uniform(s, out, n):
    """out[:n] = uniforms in [0, 1); advances the state s (4,) uint64."""
    s0, s1, s2, s3 = s[0], s[1], s[2], s[3]
    for i in range(n):
        r = _rotl(s1 * np.uint64(5), 7) * np.uint64(9)
        t = s1 << np.uint64(17)
        s2 ^= s0
        s3 ^= s1
        s1 ^= s2
        s0 ^= s3
        s2 ^= t
        s3 = _rotl(s3, 45)
        out[i] = np.float64(np.int64(r >> np.uint64(11))) * INV_2_53  # int64 -> float is one instruction
    s[0], s[1], s[2], s[3] = s0, s1, s2, s3


@njit(cache=True, nogil=True, fastmath=True)
def _fill_normal(s, out, n):
    """out[:n] = standard normals (Box-Muller on pairs of uniforms); advances the state s.

    Consumes 2 * ceil(n / 2) uniforms.
    """
    m = (n + 1) // 2
    u = np.empty(2 * m)
    _fill_normal_into(s, u, n)
    for i in range(n):
        out[i] = u[i]


@njit(cache=True, nogil=True, fastmath=True)
def _fill_normal_into(s, out, n):
    """:func:`_fill_normal` without a temporary: out (>= 2 * ceil(n / 2),) holds the uniforms
    and is transformed in place (the same numbers: the odd last normal is computed and left)."""
    m = (n + 1) // 2
    _fill_uniform(s, out, 2 * m)
    for i in range(m):
        r = math.sqrt(-2.0 * math.log(1.0 - out[2 * i]))  # 1 - u in (0, 1]: log is finite
        sn, cs = _sincos(TWO_PI * out[2 * i + 1])
        out[2 * i] = r * cs
        out[2 * i + 1] = r * sn
