"""A tag an operator can carry: the calibration walkthrough's hands inside the emulated room.

:class:`HeldPath` is a trajectory (it duck-types :class:`~xrloc_core.sim.trajectory.Path`) that can
be redirected while the room runs: carry the tag to a point and hold it there, then let it walk back
onto its own path. :func:`realistic_room` is the room of ``xrloc demo --realistic``: biased receivers
and the first tag on a :class:`HeldPath`. Both live with the emulator, which hosts them in its own
process under ``xrloc demo`` (:mod:`server.emulator.process`).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from xrloc_core.sim.engine import RoomConfig
from xrloc_core.sim.scenario import Scenario, room_config
from xrloc_core.sim.trajectory import Path, scripted

CARRY_SPEED_M_S = 0.8
"""Walking pace of the operator carrying the tag to a point."""


class HeldPath:
    """A tag trajectory an operator can take over: carry the tag to a point and hold it, then let
    it go back to its own path. Duck-types :class:`~xrloc_core.sim.trajectory.Path` (times in s of
    simulation time, positions (M, 2) in metres)."""

    def __init__(self, base: Path, speed_m_s: float = CARRY_SPEED_M_S) -> None:
        self.base = base
        self.speed_m_s = speed_m_s
        self._seg: Path | None = None          # the override: a carry leg, held at its end
        self._resume_s: float | None = None    # the base path takes over again from here

    @property
    def duration_s(self) -> float:
        return self.base.duration_s

    def _mask(self, t: np.ndarray) -> np.ndarray:
        seg = self._seg
        if seg is None:
            return np.zeros(t.shape, dtype=bool)
        m = t >= seg.times[0]
        if self._resume_s is not None:
            m &= t < self._resume_s
        return m

    def position(self, t: np.ndarray | float) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        out = self.base.position(t)
        m = self._mask(t)
        if m.any():
            out[m] = self._seg.position(t[m])
        return out

    def velocity(self, t: np.ndarray | float) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        out = self.base.velocity(t)
        m = self._mask(t)
        if m.any():
            out[m] = self._seg.velocity(t[m])
        return out

    def _leg(self, now_s: float, target: np.ndarray) -> float:
        here = self.position(now_s)[0]
        arrive = now_s + max(float(np.linalg.norm(target - here)) / self.speed_m_s, 0.05)
        self._seg = scripted([now_s, arrive], np.vstack([here, target]))
        return arrive

    def hold(self, point: tuple[float, float], now_s: float) -> float:
        """Carry the tag from where it is at ``now_s`` to ``point`` and keep it there; returns the
        simulation time of arrival."""
        self._resume_s = None
        return self._leg(now_s, np.asarray(point, dtype=np.float64))

    def release(self, now_s: float) -> float:
        """Walk the tag back onto its own path (where that path will be on arrival); returns that time."""
        here = self.position(now_s)[0]
        eta = now_s + 1.0
        for _ in range(3):  # the meeting point moves on while the tag walks to it
            target = self.base.position(eta)[0]
            eta = now_s + max(float(np.linalg.norm(target - here)) / self.speed_m_s, 0.05)
        self._seg = scripted([now_s, eta], np.vstack([here, self.base.position(eta)[0]]))
        self._resume_s = eta
        return eta

    @property
    def holding(self) -> bool:
        """Whether the tag is carried or held rather than on its own path."""
        return self._seg is not None and self._resume_s is None


def realistic_room(scenario: Scenario, *, carry_speed_m_s: float = CARRY_SPEED_M_S
                   ) -> tuple[RoomConfig, HeldPath]:
    """The scenario's room with hardware biases on and its first tag under the walkthrough's control."""
    cfg = room_config(replace(scenario, bias=True))
    first = cfg.tags[0]
    held = HeldPath(first.path, carry_speed_m_s)
    return replace(cfg, tags=(replace(first, path=held),) + tuple(cfg.tags[1:])), held
