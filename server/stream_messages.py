"""Messages of the ``xrloc/1`` stream and their two encodings (docs/stream.md).

A fan-out message (``location``, ``truth``, ``tag``, ``status``, ``calibration``) is built once and
offered to every client that wants it. Each client wants it in one coordinate frame and one
encoding; the message encodes itself at most once per (frame, encoding) and keeps the bytes, so a
fix sent to 16 clients in the same frame and encoding is encoded once. Only two fields differ per
send, ``latency_us`` (location) and ``sent_us`` (every fan-out message): the cached bytes are the
message without them, and :func:`render` appends them at send time by concatenation.

Encodings: JSON text (orjson) by default; MessagePack binary frames (msgpack, floats as float32)
for a client that asked for the ``xrloc.msgpack`` subprotocol. Both carry the same fields. A frame
holds one message or, when several are ready at once, a list (a JSON array, a MessagePack array).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import msgpack
import orjson

from xrloc_core.frames import FrameMap

PROTOCOL = "xrloc/1"
SUBPROTOCOL_MSGPACK = "xrloc.msgpack"
SUBPROTOCOL_JSON = "xrloc.json"
ENCODINGS = ("json", "msgpack")

# msgpack.Packer is not thread-safe; every encoding happens on the event loop
_PACKER = msgpack.Packer(use_single_float=True, use_bin_type=True)
_REPLY_PACKER = msgpack.Packer(use_bin_type=True)
"""Replies keep float64: a pong echoes the client's clock, microseconds since 1970 as a float."""
_K_LATENCY = _PACKER.pack("latency_us")
_K_SENT = _PACKER.pack("sent_us")


@dataclass(frozen=True, slots=True)
class Encoded:
    """A message in one encoding without its per-send fields.

    JSON: ``body`` is the object's text without the closing brace. MessagePack: ``body`` is the
    map's entries without the map header, ``entries`` how many there are.
    """

    body: bytes
    entries: int


def _msgpack_body(doc: dict[str, Any]) -> Encoded:
    raw = _PACKER.pack(doc)
    n = len(doc)
    head = 1 if n < 16 else 3 if n < 65536 else 5
    return Encoded(raw[head:], n)


def _map_header(n: int) -> bytes:
    if n < 16:
        return bytes((0x80 | n,))
    return b"\xde" + n.to_bytes(2, "big")


def encode(doc: dict[str, Any], encoding: str) -> Encoded:
    if encoding == "json":
        return Encoded(orjson.dumps(doc)[:-1], len(doc))
    return _msgpack_body(doc)


def reply(doc: dict[str, Any], encoding: str) -> str | bytes:
    """A direct reply (hello, pong, subscribed, error) ready for the wire: no per-send fields."""
    if encoding == "json":
        return orjson.dumps(doc).decode()
    return _REPLY_PACKER.pack(doc)


def decode_client(data: str | bytes) -> Any:
    """A client message: a text frame is JSON, a binary frame MessagePack. Raises ``ValueError``."""
    if isinstance(data, str):
        try:
            return orjson.loads(data)
        except orjson.JSONDecodeError as exc:
            raise ValueError(f"not valid JSON: {exc}") from None
    try:
        return msgpack.unpackb(data, raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several unrelated types for bad input
        raise ValueError(f"not valid MessagePack: {exc}") from None


# -- fan-out messages ------------------------------------------------------------------------------

class Message:
    """A fan-out message: ``kind`` (its type) and ``tag`` ("" for messages about no tag).

    ``read_ns``: ``time.perf_counter_ns()`` of the last report byte of the blink behind it, which
    makes the ``latency_us`` field; 0 for messages without one. Subclasses build the document for
    a frame (:meth:`doc`); :attr:`per_frame` says whether the frame changes it.
    """

    __slots__ = ("kind", "tag", "read_ns", "_cache")
    per_frame = False

    def __init__(self, kind: str, tag: str, read_ns: int = 0) -> None:
        self.kind = kind
        self.tag = tag
        self.read_ns = read_ns
        self._cache: dict[tuple[str | None, str], Encoded] = {}

    def doc(self, fmap: FrameMap) -> dict[str, Any]:
        raise NotImplementedError

    def encoded(self, fmap: FrameMap, encoding: str) -> tuple[Encoded, bool]:
        """This message in ``fmap`` and ``encoding``; the flag says whether it was encoded now
        (False: from the cache, encoded for an earlier client)."""
        key = (fmap.name if self.per_frame else None, encoding)
        enc = self._cache.get(key)
        if enc is not None:
            return enc, False
        enc = self._cache[key] = encode(self.doc(fmap), encoding)
        return enc, True


class PlainMessage(Message):
    """A message whose document does not depend on the frame (``status``, ``calibration``, ``tag``)."""

    __slots__ = ("_doc",)

    def __init__(self, doc: dict[str, Any], tag: str = "") -> None:
        super().__init__(doc["type"], tag)
        self._doc = doc

    def doc(self, fmap: FrameMap) -> dict[str, Any]:
        return self._doc


def plain_message(doc: dict[str, Any], tag: str = "") -> PlainMessage:
    """A frame-independent fan-out message; ``doc`` must have a ``type``."""
    return PlainMessage(doc, tag)


def _dec(fmap: FrameMap, base: int) -> int:
    # decimals that keep 10 um (positions) or 0.1 mm/s (velocities) in the frame's unit
    return base - int(round(math.log10(fmap.frame.scale)))


_log10 = math.log10
_floor = math.floor


def _sig(v: float) -> float:
    # four significant digits: covariances need no more, and short numbers keep frames small
    return round(v, 3 - _floor(_log10(-v if v < 0 else v))) if v else 0.0


class FixMessage(Message):
    """A ``location``: one fix in the array frame, rendered per frame. ``cov2`` is the filter's 2 x 2
    (x, y) covariance; z is the room's tag height with variance ``z_var`` (m^2), uncorrelated.
    ``frame`` is the stream's global fix counter, set by the hub at publish."""

    __slots__ = ("seq", "t_us", "pos", "vel", "cov2", "z_var", "state", "p_static", "receivers", "nlos",
                 "frame")
    per_frame = True

    def __init__(self, tag: str, seq: int, t_us: int, pos: tuple[float, float, float],
                 vel: tuple[float, float, float], cov2: tuple[tuple[float, float], tuple[float, float]],
                 z_var: float, state: str, p_static: float | None, receivers: int | None,
                 nlos: bool | None, read_ns: int) -> None:
        super().__init__("location", tag, read_ns)
        self.seq = seq
        self.t_us = t_us
        self.pos = pos
        self.vel = vel
        self.cov2 = cov2
        self.z_var = z_var
        self.state = state
        self.p_static = p_static
        self.receivers = receivers
        self.nlos = nlos
        self.frame = 0

    def doc(self, fmap: FrameMap) -> dict[str, Any]:
        p = fmap.point(*self.pos)
        v = fmap.vector(*self.vel)
        (xx, xy), (_, yy) = self.cov2
        c = fmap.covariance(((xx, xy, 0.0), (xy, yy, 0.0), (0.0, 0.0, self.z_var)))
        dp, dv = _dec(fmap, 5), _dec(fmap, 4)
        c00, c01, c02, c11, c12, c22 = (_sig(c[0][0]), _sig(c[0][1]), _sig(c[0][2]), _sig(c[1][1]),
                                        _sig(c[1][2]), _sig(c[2][2]))
        doc: dict[str, Any] = {
            "type": "location", "tag": self.tag, "seq": self.seq, "frame": self.frame, "t_us": self.t_us,
            "pos": [round(p[0], dp) + 0.0, round(p[1], dp) + 0.0, round(p[2], dp) + 0.0],  # no -0.0
            "vel": [round(v[0], dv) + 0.0, round(v[1], dv) + 0.0, round(v[2], dv) + 0.0],
            "cov": [[c00, c01, c02], [c01, c11, c12], [c02, c12, c22]],
            "state": self.state,
        }
        if self.p_static is not None:
            doc["p_static"] = round(float(self.p_static), 3)
        doc["quality"] = {"receivers": self.receivers, "nlos": self.nlos}
        return doc


def location_message(fix: Any, tag: str, t_us: int, read_ns: int, *, z_var: float = 0.0,
                     receivers: int | None = None, nlos: bool | None = None) -> FixMessage:
    """A ``location`` message for ``fix`` (a :class:`~xrloc_core.measurement.Fix`: metres, m/s,
    m^2). ``p_static`` is passed through when the fix has it."""
    return FixMessage(tag, int(fix.seq), int(t_us), (float(fix.x), float(fix.y), float(fix.z)),
                      (float(fix.vx), float(fix.vy), 0.0),
                      ((float(fix.cov[0][0]), float(fix.cov[0][1])), (float(fix.cov[1][0]), float(fix.cov[1][1]))),
                      z_var, fix.state, getattr(fix, "p_static", None), receivers, nlos, read_ns)


class TruthMessage(Message):
    """The emulator's true position of a tag (demo), rendered per frame."""

    __slots__ = ("t_us", "pos")
    per_frame = True

    def __init__(self, tag: str, t_us: int, pos: tuple[float, float, float]) -> None:
        super().__init__("truth", tag)
        self.t_us = t_us
        self.pos = pos

    def doc(self, fmap: FrameMap) -> dict[str, Any]:
        p = fmap.point(*self.pos)
        d = _dec(fmap, 5)
        return {"type": "truth", "tag": self.tag, "t_us": self.t_us,
                "pos": [round(p[0], d), round(p[1], d), round(p[2], d)]}


def truth_message(tag: str, t_us: int, pos: tuple[float, float, float]) -> TruthMessage:
    return TruthMessage(tag, int(t_us), (float(pos[0]), float(pos[1]), float(pos[2])))


# -- the wire --------------------------------------------------------------------------------------

def render(parts: list[tuple[Encoded, int]], encoding: str, now_ns: int, sent_us: int) -> str | bytes:
    """One WebSocket frame of ``parts`` (encoded message, its ``read_ns``): the per-send fields are
    added here; a single message is sent as itself, several as a list."""
    if encoding == "json":
        out = []
        for enc, read_ns in parts:
            if read_ns:
                out.append(b'%b,"latency_us":%d,"sent_us":%d}' % (enc.body, (now_ns - read_ns) // 1000, sent_us))
            else:
                out.append(b'%b,"sent_us":%d}' % (enc.body, sent_us))
        data = out[0] if len(out) == 1 else b"[" + b",".join(out) + b"]"
        return data.decode()
    pack = _PACKER.pack
    sent = _K_SENT + pack(sent_us)
    out = []
    for enc, read_ns in parts:
        if read_ns:
            out.append(_map_header(enc.entries + 2) + enc.body + _K_LATENCY + pack((now_ns - read_ns) // 1000) + sent)
        else:
            out.append(_map_header(enc.entries + 1) + enc.body + sent)
    if len(out) == 1:
        return out[0]
    n = len(out)
    head = bytes((0x90 | n,)) if n < 16 else b"\xdc" + n.to_bytes(2, "big")
    return head + b"".join(out)
