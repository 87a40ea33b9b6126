"""Brute-force maximum-likelihood search over a grid: the single-blink oracle.

The paper's baseline searches a 1 mm grid over the whole space (61 s per location in their code);
``exhaustive=True`` does exactly that (numba: well under a second for 3 x 3 m). The default is
coarse to fine: the room at ``coarse_step_m`` with the phase noise inflated so the main lobes are
wider than a cell, the best ``candidates`` separated cells kept (phase ambiguities stay in the
race), each refined at 1 mm with the true noise, then the winner at 0.1 mm. Same likelihood as the
filter (:mod:`xrloc_core.likelihood`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from numba import njit

from .geometry import Setup
from .kernels.likelihood import _pair_sum, _residuals
from .likelihood import LikelihoodParams, model_arrays, pack_lp, pack_measurement
from .model import HardwareBias

COARSE_PDOA_INFLATION = 4.0
"""Phase noise inflation on the coarse grid: a 1 cm cell then costs at most ~1 in log-likelihood."""
REFINE_HALF_WIDTH_CELLS = 1.5
"""Each refinement searches +-1.5 cells of the previous level around its candidate."""


@dataclass(frozen=True)
class GridResult:
    """Best position (x, y) in metres, its log-likelihood and the number of evaluated points."""

    x: float
    y: float
    log_likelihood: float
    evaluations: int


@njit(cache=True, nogil=True)
def _grid_eval(x0, dx, nx, y0, dy, ny, tag_z, ants, kwave, alpha, beta, gamma, delta_m, rho, phase,
               vt, vp, lp, out):
    """out (ny, nx) = log-likelihood at (x0 + i dx, y0 + j dy), row by row."""
    nr = ants.shape[0]
    px = np.empty(nx)
    py = np.empty(nx)
    work = np.empty((3, nr, nx))
    for i in range(nx):
        px[i] = x0 + i * dx
    for j in range(ny):
        yj = y0 + j * dy
        for i in range(nx):
            py[i] = yj
        _residuals(px, py, nx, tag_z, ants, kwave, alpha, beta, gamma, delta_m, rho, phase, work)
        _pair_sum(nx, vt, vp, lp, work, out[j])


def likelihood_map(setup: Setup, toa: np.ndarray, phase: np.ndarray, x0: float, y0: float,
                   step_m: float, nx: int, ny: int, bias: HardwareBias | None = None,
                   params: LikelihoodParams | None = None) -> np.ndarray:
    """Log-likelihood (ny, nx) on the grid x0 + i step, y0 + j step (metres)."""
    if not (step_m > 0 and nx >= 1 and ny >= 1):
        raise ValueError("step_m must be > 0 and the grid at least 1 x 1")
    ma = model_arrays(setup, bias)
    rho, ph, vt, vp, _, _ = pack_measurement(toa, phase, ma.n)
    lp = pack_lp(setup, params or LikelihoodParams())
    out = np.empty((int(ny), int(nx)))
    _grid_eval(float(x0), float(step_m), int(nx), float(y0), float(step_m), int(ny), ma.tag_z, ma.ants,
               ma.kwave, ma.alpha, ma.beta, ma.gamma, ma.delta_m, rho, ph, vt, vp, lp, out)
    return out


def _box(setup: Setup, region: tuple[float, float, float, float] | None):
    if region is None:
        r = setup.room
        return r.min[0], r.min[1], r.max[0], r.max[1]
    x0, y0, x1, y1 = map(float, region)
    if not (x1 > x0 and y1 > y0):
        raise ValueError(f"region must be (x0, y0, x1, y1) with x1 > x0 and y1 > y0, got {region}")
    return x0, y0, x1, y1


def _cells(length_m: float, step_m: float) -> int:
    """Grid points over [0, length_m] at step_m, both ends included (robust to 0.3 / 0.001 = 299.99..)."""
    return int(math.floor(length_m / step_m + 1e-9)) + 1


def _best_cells(ll: np.ndarray, k: int, min_sep_cells: int) -> list[tuple[int, int]]:
    """Up to k (row, col) cells of highest ll, pairwise at least min_sep_cells apart (Chebyshev)."""
    order = np.argsort(ll, axis=None)[::-1]
    picked: list[tuple[int, int]] = []
    for flat in order[: max(200 * k, 1000)]:
        j, i = divmod(int(flat), ll.shape[1])
        if all(max(abs(j - a), abs(i - b)) >= min_sep_cells for a, b in picked):
            picked.append((j, i))
            if len(picked) == k:
                break
    return picked


def grid_search(setup: Setup, toa: np.ndarray, phase: np.ndarray, bias: HardwareBias | None = None,
                params: LikelihoodParams | None = None, *, step_m: float = 0.001,
                exhaustive: bool = False, region: tuple[float, float, float, float] | None = None,
                coarse_step_m: float = 0.01, candidates: int = 16) -> GridResult:
    """Maximum-likelihood position of one blink (toa (N,) s, phase (N,) rad, NaN = missed).

    ``region`` (x0, y0, x1, y1) defaults to the room. ``exhaustive`` evaluates every ``step_m``
    cell of the region (the paper's brute force); otherwise coarse to fine, ending at 0.1 mm.
    """
    params = params or LikelihoodParams()
    x0, y0, x1, y1 = _box(setup, region)
    if exhaustive:
        nx = _cells(x1 - x0, step_m)
        ny = _cells(y1 - y0, step_m)
        ll = likelihood_map(setup, toa, phase, x0, y0, step_m, nx, ny, bias, params)
        j, i = np.unravel_index(int(np.argmax(ll)), ll.shape)
        return GridResult(x0 + i * step_m, y0 + j * step_m, float(ll[j, i]), nx * ny)
    if candidates < 1 or coarse_step_m <= step_m:
        raise ValueError("candidates must be >= 1 and coarse_step_m larger than step_m")
    coarse = replace(params, pdoa_inflation=params.pdoa_inflation * COARSE_PDOA_INFLATION)
    nx = _cells(x1 - x0, coarse_step_m)
    ny = _cells(y1 - y0, coarse_step_m)
    ll = likelihood_map(setup, toa, phase, x0, y0, coarse_step_m, nx, ny, bias, coarse)
    evals = nx * ny
    best = (-math.inf, x0, y0)
    sep = max(int(round(0.03 / coarse_step_m)), 1)  # 3 cm: neighbouring phase lobes stay separate
    for j, i in _best_cells(ll, candidates, sep):
        cx, cy = x0 + i * coarse_step_m, y0 + j * coarse_step_m
        steps = [step_m, step_m / 10]
        half = REFINE_HALF_WIDTH_CELLS * coarse_step_m
        for s in steps:
            n = int(round(2 * half / s)) + 1
            sub = likelihood_map(setup, toa, phase, cx - half, cy - half, s, n, n, bias, params)
            evals += n * n
            jj, ii = np.unravel_index(int(np.argmax(sub)), sub.shape)
            cx, cy = cx - half + ii * s, cy - half + jj * s
            val = float(sub[jj, ii])
            half = REFINE_HALF_WIDTH_CELLS * s
        if val > best[0]:
            best = (val, cx, cy)
    return GridResult(best[1], best[2], best[0], evals)
