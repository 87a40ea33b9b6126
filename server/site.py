"""A module's place in a site and the zones it watches: ``[site]``, ``[[zones]]`` and the zone service.

``[site]`` (daemon, optional) says where this module's array frame sits in the site frame shared
by the modules of a home or an arcade; the hub reads it from the module's retained hello unless
its own config gives the module a pose::

    [site]
    x = 4.5            # metres, site frame
    y = 1.0
    yaw_deg = 90.0     # the array frame turned counter-clockwise (from above)
    z = 0.0            # height of the array frame's origin in the site

``[[zones]]`` (daemon and hub): named polygons on the floor, metres::

    [[zones]]
    name = "sofa"
    polygon = [[0.5, 1.0], [2.0, 1.0], [2.0, 2.2], [0.5, 2.2]]
    frame = "array"    # daemon: "array" (default) or "site" (needs [site]); hub: "site" only
    margin_m = 0.1     # optional hysteresis (xrloc_core/zones.py)
    dwell_s = 1.0

:class:`ZoneService` follows every fix the stream hub publishes through the zones and publishes
``zone`` events (enter / leave) back on the hub: to stream clients that take ``zone`` messages and
to the hub's listeners (the MQTT publisher's ``events``). The tags' current zones show in
``/v1/tags``.
"""

from __future__ import annotations

import math
import time
from typing import Any, Mapping

from xrloc_core.errors import ConfigError
from xrloc_core.fusion import Pose
from xrloc_core.tables import reject_unknown
from xrloc_core.zones import DEFAULT_DWELL_S, DEFAULT_MARGIN_M, Zone, ZoneEvent, ZoneTracker

from .stream import StreamHub
from .stream_messages import Message, plain_message


def _num(v: Any, path: str | None, key: str, lo: float = -1e4, hi: float = 1e4) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not lo <= v <= hi:
        raise ConfigError(path, key, f"expected a number from {lo:g} to {hi:g}, got {v!r}")
    return float(v)


def pose_from_table(tbl: Any, path: str | None, key: str) -> Pose:
    """``x``, ``y``, ``yaw_deg``, ``z`` (all optional, default 0) -> a :class:`Pose`."""
    if not isinstance(tbl, Mapping):
        raise ConfigError(path, key, "must be a table with x, y, yaw_deg, z")
    reject_unknown(tbl, {"x", "y", "yaw_deg", "z"}, key, path)
    return Pose(_num(tbl.get("x", 0.0), path, f"{key}.x"), _num(tbl.get("y", 0.0), path, f"{key}.y"),
                _num(tbl.get("yaw_deg", 0.0), path, f"{key}.yaw_deg", -360.0, 360.0),
                _num(tbl.get("z", 0.0), path, f"{key}.z"))


def zones_from_config(items: Any, path: str | None, *, site: Pose | None, frames: tuple[str, ...]) -> tuple[Zone, ...]:
    """``[[zones]]`` validated, every polygon in the frame the fixes come in (the array frame of a
    module, whose ``site`` pose turns site-frame zones into it; the site frame of a hub)."""
    if items is None:
        return ()
    if not isinstance(items, list):
        raise ConfigError(path, "zones", "must be an array of tables: [[zones]]")
    out: list[Zone] = []
    seen: set[str] = set()
    for i, z in enumerate(items):
        key = f"zones[{i}]"
        if not isinstance(z, Mapping):
            raise ConfigError(path, key, "must be a table with name and polygon")
        reject_unknown(z, {"name", "polygon", "frame", "margin_m", "dwell_s"}, key, path)
        name = z.get("name")
        if not isinstance(name, str) or not name.strip() or "/" in name or "+" in name or "#" in name:
            raise ConfigError(path, f"{key}.name", f"expected a name (no '/', '+', '#'), got {name!r}")
        if name in seen:
            raise ConfigError(path, f"{key}.name", f"a second zone named {name!r}")
        seen.add(name)
        frame = z.get("frame", frames[0])
        if frame not in frames:
            raise ConfigError(path, f"{key}.frame", f"must be one of {', '.join(map(repr, frames))}, got {frame!r}")
        poly = z.get("polygon")
        if not isinstance(poly, list) or not all(isinstance(p, list) and len(p) == 2 for p in poly):
            raise ConfigError(path, f"{key}.polygon", "expected [[x, y], [x, y], ...] in metres")
        pts = tuple((_num(p[0], path, f"{key}.polygon[{k}][0]"), _num(p[1], path, f"{key}.polygon[{k}][1]"))
                    for k, p in enumerate(poly))
        margin = _num(z["margin_m"], path, f"{key}.margin_m", 0.0, 100.0) if "margin_m" in z else None
        dwell = _num(z["dwell_s"], path, f"{key}.dwell_s", 0.0, 3600.0) if "dwell_s" in z else None
        try:
            zone = Zone(name, pts, margin, dwell)
        except ValueError as exc:
            raise ConfigError(path, f"{key}.polygon", str(exc)) from None
        if frame == "site" and "array" in frames:
            if site is None:
                raise ConfigError(path, f"{key}.frame", "a zone in the site frame needs [site] (this module's pose)")
            zone = zone.mapped(_site_to_array(site))
        out.append(zone)
    return tuple(out)


def _site_to_array(p: Pose):
    c, s = math.cos(math.radians(p.yaw_deg)), math.sin(math.radians(p.yaw_deg))

    def fn(x: float, y: float) -> tuple[float, float]:
        dx, dy = x - p.x, y - p.y
        return (c * dx + s * dy, -s * dx + c * dy)  # R(yaw)^T (q - t)
    return fn


class ZoneService:
    """Zone events from the fixes of ``hub`` (module docstring); ``tag_name(tag)`` names tags in events."""

    def __init__(self, zones: tuple[Zone, ...], hub: StreamHub, *, margin_m: float = DEFAULT_MARGIN_M,
                 dwell_s: float = DEFAULT_DWELL_S) -> None:
        self.zones = zones
        self.hub = hub
        self.tracker = ZoneTracker(zones, margin_m=margin_m, dwell_s=dwell_s)
        self.enters = 0
        self.leaves = 0
        if zones:
            hub.listeners.append(self.listen)

    def listen(self, kind: str, tag: str, msg: Message) -> None:
        if kind == "location":
            pos = msg.pos  # type: ignore[attr-defined]
            events = self.tracker.update(tag, pos[0], pos[1], msg.t_us * 1e-6)  # type: ignore[attr-defined]
        elif kind == "tag":
            doc = msg.doc(None)  # type: ignore[arg-type]
            if doc.get("event") == "left":
                events = self.tracker.remove(tag, time.time())
            elif doc.get("event") == "identified" and doc.get("was"):
                self.tracker.rename(doc["was"], tag)  # the same tag under its EUI-64: its zones go on
                return
            else:
                return
        else:
            return
        for e in events:
            self._publish(e)

    def _publish(self, e: ZoneEvent) -> None:
        if e.event == "enter":
            self.enters += 1
        else:
            self.leaves += 1
        self.hub.event(plain_message({"type": "zone", "event": e.event, "zone": e.zone, "tag": e.tag,
                                      "name": self.hub.tag_name(e.tag), "t_us": int(round(e.t_s * 1e6))}, e.tag))

    def zones_of(self, tag: str) -> list[str]:
        return self.tracker.zones_of(tag)

    def describe(self) -> list[dict[str, Any]]:
        return [z.describe() for z in self.zones]

    def status(self) -> dict[str, Any]:
        return {"zones": len(self.zones), "enters": self.enters, "leaves": self.leaves,
                "occupancy": self.tracker.occupancy()}
