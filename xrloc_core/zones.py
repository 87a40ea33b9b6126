"""Zones: named polygons on the floor, and enter / leave events with hysteresis.

A zone is a simple polygon in the horizontal plane (metres, in the frame its fixes come in: a
module's array frame or a hub's site frame). :class:`ZoneTracker` follows every tag through every
zone and says when it *enters* or *leaves* one. A fix is a noisy point (centimetres, more at the
edges of the room), so a tag standing on a zone's border would flicker in and out on every blink;
the tracker changes a tag's state only when the fixes are clearly on the other side:

* **by a margin**: a fix at least ``margin_m`` inside the border enters at once (one outside by
  ``margin_m`` leaves at once);
* **or for a time**: fixes on the other side of the border, however close to it, for ``dwell_s``
  without a fix back on the old side.

So a tag jittering across the border within the margin never changes state, a tag walking in
changes within a few blinks of crossing the margin, and one that stops just inside enters after
``dwell_s``. A tag is in no zone before its first fix; :meth:`ZoneTracker.remove` (a tag that left)
takes it out of every zone with leave events.

Plain Python floats: a room has a handful of zones of a few vertices, and a numpy call per fix
would cost more than the arithmetic.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

Point = tuple[float, float]

DEFAULT_MARGIN_M = 0.1
"""How far inside (outside) a fix must be to enter (leave) at once: several times the median fix
error of a tracked tag (1-2 cm), about its p90 in the far corners of a room."""
DEFAULT_DWELL_S = 1.0
"""How long fixes must stay on the other side of the border when they are within the margin: a
tag that stops in a doorway changes state after a second, not on every blink."""
MAX_VERTICES = 256


@dataclass(frozen=True)
class Zone:
    """A named simple polygon: ``polygon`` is a tuple of (x, y) vertices in metres (either
    orientation, not closed: the last vertex joins the first). ``margin_m`` and ``dwell_s`` override
    the tracker's hysteresis for this zone (``None``: the tracker's)."""

    name: str
    polygon: tuple[Point, ...]
    margin_m: float | None = None
    dwell_s: float | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name.strip():
            raise ValueError("a zone needs a non-empty name")
        pts = self.polygon
        if not 3 <= len(pts) <= MAX_VERTICES:
            raise ValueError(f"zone {self.name!r}: a polygon needs 3 to {MAX_VERTICES} vertices, got {len(pts)}")
        for p in pts:
            if len(p) != 2 or not all(isinstance(v, (int, float)) and math.isfinite(v) for v in p):
                raise ValueError(f"zone {self.name!r}: vertices are [x, y] pairs of finite numbers (m), got {p!r}")
        if abs(self.area) < 1e-6:
            raise ValueError(f"zone {self.name!r}: the polygon has no area")
        for k in ("margin_m", "dwell_s"):
            v = getattr(self, k)
            if v is not None and not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"zone {self.name!r}: {k} must be a finite number >= 0, got {v!r}")
        if _self_intersecting(pts):
            raise ValueError(f"zone {self.name!r}: the polygon's edges cross; list the vertices in order "
                             "around the border")

    @property
    def area(self) -> float:
        """Signed area (m^2; positive for counter-clockwise vertices): the shoelace formula."""
        pts = self.polygon
        s = 0.0
        for i, (x0, y0) in enumerate(pts):
            x1, y1 = pts[(i + 1) % len(pts)]
            s += x0 * y1 - x1 * y0
        return 0.5 * s

    def contains(self, x: float, y: float) -> bool:
        """Whether (x, y) lies inside (even-odd ray casting; a point on the border may go either way)."""
        pts = self.polygon
        inside = False
        n = len(pts)
        xj, yj = pts[-1]
        for i in range(n):
            xi, yi = pts[i]
            if (yi > y) != (yj > y) and x < (xj - xi) * (y - yi) / (yj - yi) + xi:
                inside = not inside
            xj, yj = xi, yi
        return inside

    def depth(self, x: float, y: float) -> float:
        """Signed distance to the border (m): positive inside, negative outside."""
        pts = self.polygon
        best = math.inf
        xj, yj = pts[-1]
        for xi, yi in pts:
            best = min(best, _segment_distance(x, y, xj, yj, xi, yi))
            xj, yj = xi, yi
        return best if self.contains(x, y) else -best

    def describe(self) -> dict:
        return {"name": self.name, "polygon": [list(p) for p in self.polygon]}

    def mapped(self, fn) -> "Zone":
        """This zone with every vertex mapped by ``fn(x, y) -> (x', y')`` (a change of frame)."""
        return Zone(self.name, tuple(tuple(fn(x, y)) for x, y in self.polygon), self.margin_m, self.dwell_s)


def _segment_distance(px: float, py: float, ax: float, ay: float, bx: float, by: float) -> float:
    dx, dy = bx - ax, by - ay
    L2 = dx * dx + dy * dy
    t = 0.0 if L2 == 0.0 else max(0.0, min(1.0, ((px - ax) * dx + (py - ay) * dy) / L2))
    return math.hypot(px - (ax + t * dx), py - (ay + t * dy))


def _cross(o: Point, a: Point, b: Point) -> float:
    return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])


def _self_intersecting(pts: tuple[Point, ...]) -> bool:
    """Whether two non-adjacent edges cross (proper crossings; O(n^2), n is small)."""
    n = len(pts)
    edges = [(pts[i], pts[(i + 1) % n]) for i in range(n)]
    for i in range(n):
        a, b = edges[i]
        for j in range(i + 1, n):
            if j == i + 1 or (i == 0 and j == n - 1):
                continue  # adjacent edges share a vertex
            c, d = edges[j]
            d1, d2 = _cross(a, b, c), _cross(a, b, d)
            d3, d4 = _cross(c, d, a), _cross(c, d, b)
            if ((d1 > 0) != (d2 > 0)) and ((d3 > 0) != (d4 > 0)) and d1 * d2 != 0 and d3 * d4 != 0:
                return True
    return False


@dataclass(frozen=True)
class ZoneEvent:
    """``tag`` entered (``event == "enter"``) or left (``"leave"``) ``zone`` at ``t_s``."""

    event: str
    tag: str
    zone: str
    t_s: float


class _State:
    __slots__ = ("inside", "other_since")

    def __init__(self) -> None:
        self.inside = False
        self.other_since: float | None = None
        """Since when the fixes have been on the other side of the border (None: they are not)."""


class ZoneTracker:
    """Which zones each tag is in; :meth:`update` with every fix returns the events it caused.

    ``margin_m`` and ``dwell_s``: the hysteresis of the module docstring (margin 0 and dwell 0:
    every crossing counts)."""

    def __init__(self, zones: tuple[Zone, ...] | list[Zone], *, margin_m: float = DEFAULT_MARGIN_M,
                 dwell_s: float = DEFAULT_DWELL_S) -> None:
        names = [z.name for z in zones]
        if len(set(names)) != len(names):
            raise ValueError("zone names must be unique")
        if not (math.isfinite(margin_m) and margin_m >= 0 and math.isfinite(dwell_s) and dwell_s >= 0):
            raise ValueError("margin_m and dwell_s must be finite and not negative")
        self.zones = tuple(zones)
        self.margin_m = float(margin_m)
        self.dwell_s = float(dwell_s)
        self._tags: dict[str, list[_State]] = {}

    def update(self, tag: str, x: float, y: float, t_s: float) -> list[ZoneEvent]:
        """A fix of ``tag`` at (x, y) metres, measured at ``t_s`` seconds (any monotone clock)."""
        if not self.zones:
            return []
        states = self._tags.get(tag)
        if states is None:
            states = self._tags[tag] = [_State() for _ in self.zones]
        out: list[ZoneEvent] = []
        for zone, st in zip(self.zones, states):
            m = self.margin_m if zone.margin_m is None else zone.margin_m
            dwell = self.dwell_s if zone.dwell_s is None else zone.dwell_s
            d = zone.depth(x, y)
            other = d < 0.0 if st.inside else d > 0.0
            if not other:
                st.other_since = None
                continue
            if st.other_since is None:
                st.other_since = t_s
            if abs(d) >= m or t_s - st.other_since >= dwell:
                st.inside = not st.inside
                st.other_since = None
                out.append(ZoneEvent("enter" if st.inside else "leave", tag, zone.name, t_s))
        return out

    def remove(self, tag: str, t_s: float) -> list[ZoneEvent]:
        """Forget ``tag``: a leave event for every zone it was in."""
        states = self._tags.pop(tag, None)
        if states is None:
            return []
        return [ZoneEvent("leave", tag, z.name, t_s) for z, st in zip(self.zones, states) if st.inside]

    def rename(self, old: str, new: str) -> None:
        """``old`` goes on as ``new`` (a waiting tag identified): its zone states move over, unless
        ``new`` already has its own."""
        states = self._tags.pop(old, None)
        if states is not None and new not in self._tags:
            self._tags[new] = states

    def zones_of(self, tag: str) -> list[str]:
        """The zones ``tag`` is in, in configuration order."""
        states = self._tags.get(tag)
        if states is None:
            return []
        return [z.name for z, st in zip(self.zones, states) if st.inside]

    def occupancy(self) -> dict[str, list[str]]:
        """Every zone with the tags in it."""
        out: dict[str, list[str]] = {z.name: [] for z in self.zones}
        for tag, states in self._tags.items():
            for z, st in zip(self.zones, states):
                if st.inside:
                    out[z.name].append(tag)
        return out
