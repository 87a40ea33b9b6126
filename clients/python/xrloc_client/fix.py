"""Typed fixes and the decoding of stream frames."""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

Vec3 = tuple[float, float, float]

PREDICT_MAX_S = 0.1
"""Prediction extrapolates at most 100 ms from a fix: beyond that a walking hand has turned."""


@dataclass(frozen=True, slots=True)
class Fix:
    """One ``location`` message: a tag's position in the subscribed frame.

    ``pos`` and ``vel`` in the frame's unit (m or cm) and per second, ``cov`` the 3 x 3 covariance
    (unit squared). ``t_us`` is the blink's measurement time and ``sent_us`` the send time on the
    server clock; ``received_us`` when this client read it, on the client's clock. ``frame`` is the
    stream's global fix counter, ``seq`` the tag's own blink counter.
    """

    tag: str
    seq: int
    frame: int
    t_us: int
    pos: Vec3
    vel: Vec3
    cov: tuple[Vec3, Vec3, Vec3]
    state: str
    p_static: float | None
    receivers: int | None
    nlos: bool | None
    latency_us: int | None
    sent_us: int | None
    received_us: float

    @classmethod
    def from_message(cls, m: dict[str, Any], received_us: float) -> "Fix":
        q = m.get("quality") or {}
        return cls(
            tag=m["tag"], seq=int(m["seq"]), frame=int(m.get("frame", 0)), t_us=int(m["t_us"]),
            pos=_vec(m["pos"]), vel=_vec(m.get("vel") or (0.0, 0.0, 0.0)),
            cov=tuple(_vec(r) for r in m["cov"]) if len(m.get("cov", ())) == 3 else _cov2(m.get("cov")),  # type: ignore[arg-type]
            state=m.get("state", ""), p_static=m.get("p_static"), receivers=q.get("receivers"), nlos=q.get("nlos"),
            latency_us=m.get("latency_us"), sent_us=m.get("sent_us"), received_us=received_us)

    def predict(self, t_us: float) -> Vec3:
        """Where the tag is at server time ``t_us``: this fix moved on by its velocity, at most
        :data:`PREDICT_MAX_S` either way."""
        dt = max(-PREDICT_MAX_S, min(PREDICT_MAX_S, (t_us - self.t_us) * 1e-6))
        return (self.pos[0] + self.vel[0] * dt, self.pos[1] + self.vel[1] * dt, self.pos[2] + self.vel[2] * dt)


def _vec(v: Any) -> Vec3:
    return (float(v[0]), float(v[1]), float(v[2]) if len(v) > 2 else 0.0)


def _cov2(c: Any) -> tuple[Vec3, Vec3, Vec3]:
    # a 2 x 2 (x, y) covariance from an older server
    if not c:
        return ((0.0,) * 3,) * 3  # type: ignore[return-value]
    return ((float(c[0][0]), float(c[0][1]), 0.0), (float(c[1][0]), float(c[1][1]), 0.0), (0.0, 0.0, 0.0))


def decode_frame(frame: str | bytes) -> list[dict[str, Any]]:
    """The messages in one WebSocket frame: JSON text or MessagePack binary, one message or a list.
    Items that are not objects with a ``type`` are dropped (a newer server may add other things)."""
    if isinstance(frame, (bytes, bytearray, memoryview)):
        import msgpack  # only a client that asked for MessagePack needs it

        doc = msgpack.unpackb(bytes(frame), raw=False)
    else:
        doc = json.loads(frame)
    items = doc if isinstance(doc, list) else [doc]
    return [m for m in items if isinstance(m, dict) and isinstance(m.get("type"), str)]
