"""One tag seen by several modules: estimates in a shared site frame, fused by covariance, and
handed over from module to module without a jump.

Each module localizes a tag in its own array frame. A :class:`Pose` places that frame in the site
(a turn ``yaw_deg`` about the vertical, counter-clockwise from above, then a shift to ``(x, y)``
and up by ``z``); :func:`to_site` carries a module's estimate over: position ``R p + t``, velocity
``R v``, covariance ``R C R^T`` (:class:`~xrloc_core.frames.FrameMap` does the arithmetic).

:class:`TagTrack` keeps the newest estimate of one tag from every module and, whenever one arrives,
makes the site estimate:

1. the other modules' estimates are carried to the new one's time along their velocities, their
   covariance grown by ``(1 - p_static) (vel_sigma * dt)^2`` per axis (a tag the filter finds
   standing still does not wander meanwhile); estimates older than ``timeout_s`` are dropped;
2. the *reference* is the estimate with the smallest covariance (trace of the horizontal block);
   the previous reference stays while it is within ``switch_ratio`` of the best, and a better one
   takes over only once it has stayed better for ``hold_s`` (at once when the reference times out
   or loses the tag), so two modules whose covariances wobble around each other do not swap on
   every blink;
3. estimates consistent with the reference (Mahalanobis distance squared of their difference under
   the sum of both covariances within the chi-square ``gate``, 2 degrees of freedom) are fused as
   independent Gaussian measurements of the same point (information form: ``P = (sum Pi^-1)^-1``,
   ``x = P sum Pi^-1 xi``); an inconsistent one (a module in multipath, or still converging to a
   wrong branch) is left out, so the better estimate is used alone;
4. when the set of contributing modules changes (a tag walks into the second module's room, or out
   of the first's), the output glides: the difference between the previous output (carried to now)
   and the new fused estimate is kept as an offset that decays with time constant ``glide_s``. The
   handover itself therefore moves the output by nothing, and the glide's total is the two
   estimates' disagreement; the remaining offset is added to the covariance (``P + o o^T``), so the
   reported uncertainty stays honest meanwhile.

Plain Python floats (2 x 2 matrices by hand): a hub fuses thousands of estimates a second and a
numpy call costs more than this arithmetic.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

from .frames import FRAMES, FrameMap, Placement

GATE_CHI2 = 13.82
"""Chi-square, 2 degrees of freedom, 99.9 %: two honest estimates of the same point disagree more
than this once in a thousand fixes."""
TIMEOUT_S = 0.5
"""An estimate older than this (measurement time) no longer counts: 50 blinks of a 100 Hz tag, 5 of
a 10 Hz one; a tag that walked out of a module's room is dropped from the fusion this fast."""
VEL_SIGMA_M_S = 0.3
"""Uncertainty of a carried-forward estimate's velocity (m/s, 1 sigma per axis): a walking hand
changes speed by about this much between blinks of a slow tag."""
GLIDE_S = 0.3
"""Time constant of the handover glide: a third of a second hides the step from a user's eye and is
over (5 %) within a second."""
SWITCH_RATIO = 0.7
"""The reference changes to another module only when that one's covariance is below this fraction
of the current reference's..."""
HOLD_S = 0.5
"""... and has stayed below it this long: two modules that disagree and take turns at being
slightly better swap at most twice a second, and each swap glides (``GLIDE_S``)."""
STATE_RANK = {"tracking": 2, "converging": 1, "lost": 0}


@dataclass(frozen=True)
class Pose:
    """Where a module's array frame sits in the site frame: metres and degrees (z: height offset)."""

    x: float = 0.0
    y: float = 0.0
    yaw_deg: float = 0.0
    z: float = 0.0

    def __post_init__(self) -> None:
        if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in (self.x, self.y, self.yaw_deg, self.z)):
            raise ValueError(f"a pose is four finite numbers (x, y, yaw_deg, z), got {self!r}")

    def frame_map(self) -> FrameMap:
        """The map from the module's array frame to the site frame."""
        return FrameMap(FRAMES["array"], Placement((float(self.x), float(self.y), float(self.z)), float(self.yaw_deg)))

    def as_dict(self) -> dict:
        return {"x": self.x, "y": self.y, "yaw_deg": self.yaw_deg, "z": self.z}


@dataclass(slots=True)
class Estimate:
    """One tag's state at measurement time ``t_s`` (seconds): position (m), velocity (m/s), the
    horizontal covariance ``pxx, pxy, pyy`` (m^2), the vertical variance ``pzz``, and the filter's
    ``state`` and ``p_static``."""

    t_s: float
    x: float
    y: float
    z: float
    vx: float
    vy: float
    vz: float
    pxx: float
    pxy: float
    pyy: float
    pzz: float
    state: str = "tracking"
    p_static: float | None = None

    @property
    def trace(self) -> float:
        return self.pxx + self.pyy

    def at(self, t_s: float, vel_sigma: float = VEL_SIGMA_M_S) -> "Estimate":
        """This estimate carried to ``t_s`` along its velocity (either way), covariance grown."""
        dt = t_s - self.t_s
        q = (vel_sigma * dt) ** 2
        if self.p_static is not None:  # a still tag does not wander: the mixture's variance
            q *= 1.0 - min(1.0, max(0.0, self.p_static))
        return replace(self, t_s=t_s, x=self.x + self.vx * dt, y=self.y + self.vy * dt, z=self.z + self.vz * dt,
                       pxx=self.pxx + q, pyy=self.pyy + q)


def to_site(fmap: FrameMap, t_s: float, pos, vel, cov, state: str = "tracking",
            p_static: float | None = None) -> Estimate:
    """A module's estimate (array frame: ``pos``, ``vel`` 3-vectors, ``cov`` 3 x 3) in the site
    frame of ``fmap`` (:meth:`Pose.frame_map`)."""
    p = fmap.point(float(pos[0]), float(pos[1]), float(pos[2]))
    v = fmap.vector(float(vel[0]), float(vel[1]), float(vel[2]))
    c = fmap.covariance(((float(cov[0][0]), float(cov[0][1]), float(cov[0][2])),
                         (float(cov[1][0]), float(cov[1][1]), float(cov[1][2])),
                         (float(cov[2][0]), float(cov[2][1]), float(cov[2][2]))))
    return Estimate(t_s, p[0], p[1], p[2], v[0], v[1], v[2], c[0][0], c[0][1], c[1][1], c[2][2], state, p_static)


def _inv2(a: float, b: float, d: float) -> tuple[float, float, float] | None:
    """Inverse of the symmetric [[a, b], [b, d]], or None when it is singular."""
    det = a * d - b * b
    if not det > 1e-30:
        return None
    return d / det, -b / det, a / det


def mahalanobis2(e: Estimate, f: Estimate) -> float:
    """Squared Mahalanobis distance of two horizontal estimates under the sum of their covariances."""
    inv = _inv2(e.pxx + f.pxx, e.pxy + f.pxy, e.pyy + f.pyy)
    if inv is None:
        return math.inf
    dx, dy = e.x - f.x, e.y - f.y
    ia, ib, id_ = inv
    return dx * (ia * dx + ib * dy) + dy * (ib * dx + id_ * dy)


def fuse(estimates: list[Estimate]) -> Estimate:
    """The product of independent Gaussian estimates of one point at one time (information form).
    An estimate with a singular covariance wins outright (it claims certainty)."""
    if len(estimates) == 1:
        return estimates[0]
    sa = sb = sd = 0.0
    hx = hy = hvx = hvy = 0.0
    wz = zz = vz = 0.0
    for e in estimates:
        inv = _inv2(e.pxx, e.pxy, e.pyy)
        if inv is None:
            return e
        a, b, d = inv
        sa, sb, sd = sa + a, sb + b, sd + d
        hx += a * e.x + b * e.y
        hy += b * e.x + d * e.y
        hvx += a * e.vx + b * e.vy
        hvy += b * e.vx + d * e.vy
        w = 1.0 / e.pzz if e.pzz > 0 else 1e12
        wz += w
        zz += w * e.z
        vz += w * e.vz
    P = _inv2(sa, sb, sd)
    assert P is not None  # a sum of positive definite informations is positive definite
    pa, pb, pd = P
    best = max(estimates, key=lambda e: STATE_RANK.get(e.state, 0))
    statics = [e.p_static for e in estimates if e.p_static is not None]
    return Estimate(estimates[0].t_s, pa * hx + pb * hy, pb * hx + pd * hy, zz / wz,
                    pa * hvx + pb * hvy, pb * hvx + pd * hvy, vz / wz, pa, pb, pd, 1.0 / wz, best.state,
                    min(statics) if statics else None)


@dataclass
class Fused:
    """The site estimate made when ``source`` delivered one: ``modules`` are those fused into it
    (sorted), ``glide_m`` the handover offset still in it (m)."""

    estimate: Estimate
    modules: tuple[str, ...]
    source: str
    glide_m: float = 0.0


@dataclass
class TagTrack:
    """One tag's estimates from every module and its fused site estimate (module docstring)."""

    gate: float = GATE_CHI2
    timeout_s: float = TIMEOUT_S
    glide_s: float = GLIDE_S
    switch_ratio: float = SWITCH_RATIO
    hold_s: float = HOLD_S
    vel_sigma: float = VEL_SIGMA_M_S
    latest: dict[str, Estimate] = field(default_factory=dict)
    reference: str | None = None
    modules: tuple[str, ...] = ()
    last: Estimate | None = None
    """The previous output (with its glide)."""
    handovers: int = 0
    switches: int = 0
    """Reference changes (a handover changes the set of fused modules; a switch, the reference)."""
    _challenger: str | None = None
    _challenger_t: float = 0.0
    _offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    _offset_t: float = 0.0

    def update(self, module: str, est: Estimate) -> Fused | None:
        """A new estimate from ``module``; returns the site estimate at its time, or ``None`` for
        an estimate older than the previous output (a late delivery: it still counts for the next)."""
        t = est.t_s
        prev = self.latest.get(module)
        if prev is not None and prev.t_s > t:
            return None  # out of order from one module: keep the newer
        self.latest[module] = est
        for m in [m for m, e in self.latest.items() if t - e.t_s > self.timeout_s]:
            del self.latest[m]
        if self.last is not None and t < self.last.t_s:
            return None
        cands = {m: (e if e is est else e.at(t, self.vel_sigma)) for m, e in self.latest.items()
                 if abs(t - e.t_s) <= self.timeout_s}
        ranked = sorted(cands.items(), key=lambda kv: (-STATE_RANK.get(kv[1].state, 0), kv[1].trace))
        best_m, best_e = ranked[0]
        ref = self.reference
        top = STATE_RANK.get(best_e.state, 0)
        if best_m != ref and ref in cands and STATE_RANK.get(cands[ref].state, 0) == top:
            if best_e.trace >= self.switch_ratio * cands[ref].trace:
                self._challenger = None  # not clearly better: the reference stays
                best_m, best_e = ref, cands[ref]
            elif self._challenger != best_m:
                self._challenger, self._challenger_t = best_m, t  # better from now: wait hold_s
                best_m, best_e = ref, cands[ref]
            elif t - self._challenger_t < self.hold_s:
                best_m, best_e = ref, cands[ref]
        elif best_m == ref:
            self._challenger = None
        if best_m != ref:
            self._challenger = None
            if ref is not None:
                self.switches += 1
        self.reference = best_m
        used = [best_m] + [m for m, e in cands.items()
                           if m != best_m and STATE_RANK.get(e.state, 0) == top
                           and mahalanobis2(e, best_e) <= self.gate]
        raw = fuse([cands[m] for m in used])
        modules = tuple(sorted(used))
        if modules != self.modules and self.last is not None:
            # a handover: keep the output where it was, glide to the new estimate
            p = self.last.at(t, 0.0)
            ox, oy, oz = self._current_offset(t)
            self._offset = (p.x - raw.x, p.y - raw.y, p.z - raw.z)
            self._offset_t = t
            if modules and self.modules and set(modules) != set(self.modules):
                self.handovers += 1
        self.modules = modules
        ox, oy, oz = self._current_offset(t)
        out = raw
        if ox or oy or oz:
            out = replace(raw, x=raw.x + ox, y=raw.y + oy, z=raw.z + oz,
                          pxx=raw.pxx + ox * ox, pxy=raw.pxy + ox * oy, pyy=raw.pyy + oy * oy, pzz=raw.pzz + oz * oz)
        self.last = out
        return Fused(out, modules, module, math.hypot(ox, oy))

    def _current_offset(self, t: float) -> tuple[float, float, float]:
        ox, oy, oz = self._offset
        if not (ox or oy or oz):
            return 0.0, 0.0, 0.0
        k = math.exp(-max(0.0, t - self._offset_t) / self.glide_s) if self.glide_s > 0 else 0.0
        if k < 1e-4:
            self._offset = (0.0, 0.0, 0.0)
            return 0.0, 0.0, 0.0
        return ox * k, oy * k, oz * k

    def drop(self, module: str) -> None:
        """Forget ``module``'s estimate (the module went offline or the tag left it)."""
        self.latest.pop(module, None)

    @property
    def empty(self) -> bool:
        return not self.latest
