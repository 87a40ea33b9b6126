"""Coordinate frames of XR engines, and the placement of the array in the user's room.

The filter works in the *array frame*: metres, right-handed, x along the array wall, y into the
room, z up (docs/formats.md). An engine wants its own axes::

    frame    handedness  up   unit  (x', y', z') from the array frame (x, y, z)
    array    right       +z   m     (x, y, z)
    unity    left        +y   m     (x, z, y)           z' into the room
    godot    right       +y   m     (x, z, -y)          -z' forward (into the room)
    webxr    right       +y   m     (x, z, -y)          same as godot
    unreal   left        +z   cm    (100 y, 100 x, 100 z)

(Unity, Godot, WebXR and Unreal conventions from their manuals; see docs/stream.md.) Before the
axes change, a :class:`Placement` puts the array into the user's room frame: a rotation by
``yaw_deg`` about the vertical axis (counter-clockwise seen from above) and then a shift by
``origin`` (metres, room axes). So a point p of the array frame becomes
``A p + b`` with ``A = scale * M * R_z(yaw)`` and ``b = scale * M * origin``; velocities become
``A v`` and covariances ``A C A^T``.

Plain Python floats, no numpy: one fix is 3 + 3 + 9 numbers and a numpy call per fix would cost
more than the arithmetic.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

Vec3 = tuple[float, float, float]
Mat3 = tuple[Vec3, Vec3, Vec3]

IDENTITY: Mat3 = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))


@dataclass(frozen=True)
class EngineFrame:
    """One engine's axes: ``axes`` maps array-frame metres to the engine's axes (before ``scale``)."""

    name: str
    axes: Mat3
    scale: float
    unit: str
    handedness: str
    up: str
    forward: str
    """The engine axis pointing from the array into the room (array +y)."""
    engines: str

    def describe(self) -> dict:
        return {"name": self.name, "unit": self.unit, "scale": self.scale, "handedness": self.handedness,
                "up": self.up, "into_room": self.forward, "engines": self.engines,
                "axes": [list(r) for r in self.axes]}


FRAMES: dict[str, EngineFrame] = {f.name: f for f in (
    EngineFrame("array", IDENTITY, 1.0, "m", "right", "+z", "+y", "the filter's own frame"),
    EngineFrame("unity", ((1.0, 0.0, 0.0), (0.0, 0.0, 1.0), (0.0, 1.0, 0.0)), 1.0, "m", "left", "+y", "+z",
                "Unity"),
    EngineFrame("godot", ((1.0, 0.0, 0.0), (0.0, 0.0, 1.0), (0.0, -1.0, 0.0)), 1.0, "m", "right", "+y", "-z",
                "Godot"),
    EngineFrame("webxr", ((1.0, 0.0, 0.0), (0.0, 0.0, 1.0), (0.0, -1.0, 0.0)), 1.0, "m", "right", "+y", "-z",
                "WebXR, three.js, OpenXR"),
    EngineFrame("unreal", ((0.0, 1.0, 0.0), (1.0, 0.0, 0.0), (0.0, 0.0, 1.0)), 100.0, "cm", "left", "+z", "+x",
                "Unreal Engine"),
)}
DEFAULT_FRAME = "array"


@dataclass(frozen=True)
class Placement:
    """Where the array sits in the user's room frame (right-handed, z up, metres): the array frame
    turned by ``yaw_deg`` about the vertical (counter-clockwise from above), its origin at ``origin``
    (room axes). A room point is ``R_z(yaw) p + origin`` for an array-frame point p."""

    origin: Vec3 = (0.0, 0.0, 0.0)
    yaw_deg: float = 0.0

    def __post_init__(self) -> None:
        if len(self.origin) != 3 or not all(math.isfinite(v) for v in self.origin):
            raise ValueError(f"placement origin must be three finite numbers (metres), got {self.origin!r}")
        if not math.isfinite(self.yaw_deg):
            raise ValueError(f"placement yaw must be a finite number of degrees, got {self.yaw_deg!r}")


def _matmul(a: Mat3, b: Mat3) -> Mat3:
    return tuple(tuple(sum(a[i][k] * b[k][j] for k in range(3)) for j in range(3)) for i in range(3))  # type: ignore[return-value]


def _snap(v: float) -> float:
    # cos(90 deg) is 6e-17, not 0: keep exact zeros and ones so that mapped axes stay clean
    r = round(v)
    return float(r) if abs(v - r) < 1e-12 else v


@dataclass(frozen=True)
class FrameMap:
    """The affine map from the array frame to ``frame`` with ``placement``: ``p' = A p + b``."""

    frame: EngineFrame
    placement: Placement = field(default_factory=Placement)
    A: Mat3 = field(init=False)
    b: Vec3 = field(init=False)

    def __post_init__(self) -> None:
        c, s = math.cos(math.radians(self.placement.yaw_deg)), math.sin(math.radians(self.placement.yaw_deg))
        rz: Mat3 = ((c, -s, 0.0), (s, c, 0.0), (0.0, 0.0, 1.0))
        k = self.frame.scale
        m = _matmul(self.frame.axes, rz)
        a = tuple(tuple(_snap(k * v) for v in row) for row in m)
        o = self.placement.origin
        b = tuple(_snap(k * sum(self.frame.axes[i][j] * o[j] for j in range(3))) for i in range(3))
        object.__setattr__(self, "A", a)
        object.__setattr__(self, "b", b)

    @property
    def name(self) -> str:
        return self.frame.name

    def point(self, x: float, y: float, z: float) -> Vec3:
        (a0, a1, a2), (a3, a4, a5), (a6, a7, a8) = self.A
        b = self.b
        return (a0 * x + a1 * y + a2 * z + b[0], a3 * x + a4 * y + a5 * z + b[1], a6 * x + a7 * y + a8 * z + b[2])

    def vector(self, x: float, y: float, z: float) -> Vec3:
        (a0, a1, a2), (a3, a4, a5), (a6, a7, a8) = self.A
        return (a0 * x + a1 * y + a2 * z, a3 * x + a4 * y + a5 * z, a6 * x + a7 * y + a8 * z)

    def covariance(self, c: Mat3) -> Mat3:
        """``A C A^T`` for a symmetric 3 x 3 ``C`` (units squared). Unrolled: this runs per fix."""
        (a0, a1, a2), (a3, a4, a5), (a6, a7, a8) = self.A
        (c00, c01, c02), (_, c11, c12), (_, _, c22) = c
        # rows of A C (C symmetric)
        r00, r01, r02 = a0 * c00 + a1 * c01 + a2 * c02, a0 * c01 + a1 * c11 + a2 * c12, a0 * c02 + a1 * c12 + a2 * c22
        r10, r11, r12 = a3 * c00 + a4 * c01 + a5 * c02, a3 * c01 + a4 * c11 + a5 * c12, a3 * c02 + a4 * c12 + a5 * c22
        r20, r21, r22 = a6 * c00 + a7 * c01 + a8 * c02, a6 * c01 + a7 * c11 + a8 * c12, a6 * c02 + a7 * c12 + a8 * c22
        o00 = r00 * a0 + r01 * a1 + r02 * a2
        o01 = r00 * a3 + r01 * a4 + r02 * a5
        o02 = r00 * a6 + r01 * a7 + r02 * a8
        o11 = r10 * a3 + r11 * a4 + r12 * a5
        o12 = r10 * a6 + r11 * a7 + r12 * a8
        o22 = r20 * a6 + r21 * a7 + r22 * a8
        return ((o00, o01, o02), (o01, o11, o12), (o02, o12, o22))

    def describe(self) -> dict:
        """The frame as the stream's hello shows it: axes, units, and the full map from the array frame."""
        return {**self.frame.describe(),
                "placement": {"origin_m": list(self.placement.origin), "yaw_deg": self.placement.yaw_deg},
                "from_array": {"matrix": [list(r) for r in self.A], "offset": list(self.b)}}


def frame_maps(placement: Placement = Placement()) -> dict[str, FrameMap]:
    """Every engine frame's map with ``placement``, by name."""
    return {name: FrameMap(f, placement) for name, f in FRAMES.items()}


def handedness(m: Mat3) -> str:
    """``"right"`` when the determinant of ``m`` is positive (no mirror), ``"left"`` otherwise."""
    det = (m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
           - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
           + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0]))
    return "right" if det > 0 else "left"
