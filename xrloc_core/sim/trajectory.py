"""Tag trajectories in the horizontal plane, as piecewise-linear paths sampled at any time.

Every trajectory is a :class:`Path`: knot times (K,) and knot positions (K, 2). Constant velocity
between knots gives the abrupt starts and stops of hand-held and walking objects.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..geometry import Room


@dataclass(frozen=True)
class Path:
    """Knots ``times`` (K,) in seconds, increasing, and ``points`` (K, 2) in metres."""

    times: np.ndarray
    points: np.ndarray

    def position(self, t: np.ndarray | float) -> np.ndarray:
        """Positions (M, 2) at times ``t`` (M,); held at the ends outside the knot range."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        x = np.interp(t, self.times, self.points[:, 0])
        y = np.interp(t, self.times, self.points[:, 1])
        return np.column_stack([x, y])

    def velocity(self, t: np.ndarray | float) -> np.ndarray:
        """Velocities (M, 2) in m/s (of the segment containing each time)."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        k = np.clip(np.searchsorted(self.times, t, side="right") - 1, 0, len(self.times) - 2)
        dt = self.times[k + 1] - self.times[k]
        v = (self.points[k + 1] - self.points[k]) / np.maximum(dt, 1e-12)[:, None]
        outside = (t < self.times[0]) | (t >= self.times[-1])
        v[outside] = 0.0
        return v

    @property
    def duration_s(self) -> float:
        return float(self.times[-1] - self.times[0])


def static(point: tuple[float, float], duration_s: float = 3600.0) -> Path:
    p = np.asarray(point, dtype=np.float64)
    return Path(np.array([0.0, duration_s]), np.vstack([p, p]))


def scripted(times, points) -> Path:
    """A path through given waypoints at given times."""
    t = np.asarray(times, dtype=np.float64)
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    if len(t) != len(p) or len(t) < 2 or np.any(np.diff(t) <= 0):
        raise ValueError("scripted path needs >= 2 waypoints at strictly increasing times")
    return Path(t, p)


def figure_eight(centre: tuple[float, float], size: tuple[float, float], period_s: float,
                 duration_s: float, step_s: float = 0.01) -> Path:
    """A lemniscate of Gerono, ``size`` (width, depth) metres, one loop every ``period_s``."""
    t = np.arange(0.0, duration_s + step_s, step_s)
    w = 2 * math.pi * t / period_s
    x = centre[0] + size[0] / 2 * np.sin(w)
    y = centre[1] + size[1] / 2 * np.sin(w) * np.cos(w)
    return Path(t, np.column_stack([x, y]))


def walk(room: Room, rng: np.random.Generator, duration_s: float, *, speed_mean: float = 1.0,
         speed_max: float = 2.0, pause_prob: float = 0.3, pause_max_s: float = 1.0,
         margin_m: float = 0.25, min_range_m: float = 0.5) -> Path:
    """Random-waypoint walk: straight legs at random speeds (mean ``speed_mean``, at most
    ``speed_max``), sometimes pausing, starting and stopping abruptly.

    Waypoints keep ``margin_m`` from the walls and ``min_range_m`` from the array wall (y = room.min[1]).
    """
    lo = np.array([room.min[0] + margin_m, room.min[1] + max(margin_m, min_range_m)])
    hi = np.array([room.max[0] - margin_m, room.max[1] - margin_m])
    t = 0.0
    p = lo + rng.random(2) * (hi - lo)
    times, points = [t], [p]
    while t < duration_s:
        q = lo + rng.random(2) * (hi - lo)
        speed = min(speed_max, max(0.2, rng.gamma(4.0, speed_mean / 4.0)))
        t += max(np.linalg.norm(q - p) / speed, 1e-3)
        times.append(t)
        points.append(q)
        p = q
        if rng.random() < pause_prob:
            t += rng.random() * pause_max_s + 1e-3
            times.append(t)
            points.append(p)
    return Path(np.array(times), np.array(points))
