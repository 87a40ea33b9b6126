"""LoRa MAC air messages between the gateway and the tags (the LoRa packet payloads).

Every message is ``version u8 | type u8 | body | CRC-16 (big endian)``. The CRC is CRC-16/CCITT-FALSE
(poly 0x1021, init 0xFFFF; ``binascii.crc_hqx``) over version, type and body. The LoRa PHY CRC already
catches air bit errors, but it is optional in the modem settings, does not cover the gateway's serial
hop, and any LoRa node on the channel passes it; 16 bits are enough on top of it (all bursts up to 16
bits, 1 - 2^-16 of the rest) and cost two bytes where every byte is air time (about one LoRa symbol
per half byte at SF7). Multi-byte fields are big endian (network order; EUI-64s are written that way).

Short ids are 16 bits (version 2): the short id *is* the tag address the UWB reports carry, 16 bits
in the extended compact report (14 B), its low byte in the 13-byte one. 1..65534 are assignable,
0 means "not assigned" and 65535 addresses all tags. Receivers that send only 13-byte reports can
tell apart ids 1..254 (:data:`SHORT_ID_MAX_COMPACT`), so a MAC serving them hands out no others.
A superframe is :data:`SLOTS_PER_SUPERFRAME` slots of :data:`SLOT_US`; superframes are numbered from
the gateway's start.

Onboarding many tags quickly (docs/mac.md) uses two variable-length messages: JOIN_SLOTS opens a
round of join slots right after itself (tags the receivers already hear, by their factory address,
get a slot each; others contend for the open ones) and JOIN_ACCEPT answers up to 15 joins in one
packet, carrying the time as a sync does. Byte layouts: docs/protocols.md.
"""

from __future__ import annotations

import binascii
import struct
from abc import ABC, abstractmethod
from dataclasses import dataclass
from enum import IntEnum
from typing import ClassVar, Union

from ..errors import FrameError

MAC_VERSION = 2
"""Version 2: 16-bit short ids, JOIN_ACCEPT and JOIN_SLOTS (version 1 had 8-bit ids)."""
SLOT_US = 1000
"""TDMA slot: 1 ms, the paper's MAC (a 0.17 ms blink plus guard time for clock drift)."""
SLOTS_PER_SUPERFRAME = 1000
"""1000 slots: a 1 s superframe, 1000 location updates per second in total."""
SHORT_ID_UNASSIGNED = 0
SHORT_ID_BROADCAST = 0xFFFF
SHORT_ID_MIN, SHORT_ID_MAX = 1, 0xFFFE
SHORT_ID_MAX_COMPACT = 254
"""Largest short id a 13-byte compact report (8-bit tag address, 255 unused) can carry."""
ACCEPT_MAX = 15
"""JOIN_ACCEPT entries at most: 25 + 14 x 15 = 235 B, within the gateway's 245-byte TX_AT packet."""
POLL_MAX = 100
"""JOIN_SLOTS polled addresses at most: 19 + 2 x 100 = 219 B, within the 245-byte TX_AT packet."""
JOIN_SLOTS_FLAG_8BIT = 0x01
"""JOIN_SLOTS flag: polled addresses are 8-bit (a tag matches on its address's low byte), for
receivers that report only 13-byte compact reports."""
RATE_STEPS_PER_HZ = 10
"""JOIN_REQUEST rate resolution: 0.1 Hz, up to 6553.5 Hz in a u16."""

_HEAD = struct.Struct(">BB")


class LeaveReason(IntEnum):
    """Why a tag leaves; other values (4..255) decode as plain integers."""

    TAG_REQUEST = 0
    EVICTED = 1
    TIMEOUT = 2
    """Gateway stopped hearing the tag."""
    REJOIN = 3
    """Gateway restarted or lost state: join again."""


class _Mac(ABC):
    TYPE: ClassVar[int]
    _FMT: ClassVar[struct.Struct]

    @abstractmethod
    def _fields(self) -> tuple[int, ...]:
        """Body values in ``_FMT`` order."""

    def encode(self) -> bytes:
        """The LoRa packet payload; raises ``ValueError`` when a field is out of range."""
        self._check()
        body = _HEAD.pack(MAC_VERSION, self.TYPE) + self._FMT.pack(*self._fields())
        return body + binascii.crc_hqx(body, 0xFFFF).to_bytes(2, "big")

    @abstractmethod
    def _check(self) -> None:
        """Raise ``ValueError`` naming the first field out of range."""


def _short(name: str, v: int, *, broadcast: bool = False) -> None:
    ok = SHORT_ID_MIN <= v <= SHORT_ID_MAX or (broadcast and v == SHORT_ID_BROADCAST)
    if not isinstance(v, int) or not ok:
        raise ValueError(f"{name} must be a short id {SHORT_ID_MIN}..{SHORT_ID_MAX}, got {v!r}")


def _range(name: str, v: int, lo: int, hi: int) -> None:
    if not isinstance(v, int) or not lo <= v <= hi:
        raise ValueError(f"{name} must be {lo}..{hi}, got {v!r}")


def _slots(offset: int, period: int) -> None:
    _range("period_slots", period, 1, 0xFFFF)
    _range("slot_offset", offset, 0, period - 1)


@dataclass(frozen=True, slots=True)
class JoinRequest(_Mac):
    """Tag -> gateway: ``eui`` EUI-64, wanted blink rate (Hz, 0.1 Hz steps), battery (mV)."""

    TYPE: ClassVar[int] = 0x01
    _FMT: ClassVar[struct.Struct] = struct.Struct(">QHH")
    eui: int
    rate_hz: float
    battery_mv: int

    def _check(self) -> None:
        _range("eui", self.eui, 0, (1 << 64) - 1)
        _range("rate (0.1 Hz)", round(self.rate_hz * RATE_STEPS_PER_HZ), 1, 0xFFFF)
        _range("battery_mv", self.battery_mv, 0, 0xFFFF)

    def _fields(self) -> tuple[int, ...]:
        return self.eui, round(self.rate_hz * RATE_STEPS_PER_HZ), self.battery_mv


@dataclass(frozen=True, slots=True)
class SlotAssignment(_Mac):
    """Gateway -> tag ``eui``: its short id and slots ``offset + k * period`` from superframe ``epoch``."""

    TYPE: ClassVar[int] = 0x02
    _FMT: ClassVar[struct.Struct] = struct.Struct(">QHHHI")
    eui: int
    short_id: int
    slot_offset: int
    period_slots: int
    epoch: int

    def _check(self) -> None:
        _range("eui", self.eui, 0, (1 << 64) - 1)
        _short("short_id", self.short_id)
        _slots(self.slot_offset, self.period_slots)
        _range("epoch", self.epoch, 0, 0xFFFFFFFF)

    def _fields(self) -> tuple[int, ...]:
        return self.eui, self.short_id, self.slot_offset, self.period_slots, self.epoch


@dataclass(frozen=True, slots=True)
class TimeSync(_Mac):
    """Gateway -> all: gateway time (us) at the start of this packet's transmission, and the
    number of the superframe that time falls in; with the slot layout so tags need no config."""

    TYPE: ClassVar[int] = 0x03
    _FMT: ClassVar[struct.Struct] = struct.Struct(">QIHH")
    gateway_time_us: int
    superframe: int
    slot_us: int = SLOT_US
    slots_per_superframe: int = SLOTS_PER_SUPERFRAME

    def _check(self) -> None:
        _range("gateway_time_us", self.gateway_time_us, 0, (1 << 64) - 1)
        _range("superframe", self.superframe, 0, 0xFFFFFFFF)
        _range("slot_us", self.slot_us, 1, 0xFFFF)
        _range("slots_per_superframe", self.slots_per_superframe, 1, 0xFFFF)

    def _fields(self) -> tuple[int, ...]:
        return self.gateway_time_us, self.superframe, self.slot_us, self.slots_per_superframe


@dataclass(frozen=True, slots=True)
class Reslot(_Mac):
    """Gateway -> tag ``short_id``: move to ``offset + k * period`` from superframe ``effective``."""

    TYPE: ClassVar[int] = 0x04
    _FMT: ClassVar[struct.Struct] = struct.Struct(">HHHI")
    short_id: int
    slot_offset: int
    period_slots: int
    effective: int

    def _check(self) -> None:
        _short("short_id", self.short_id)
        _slots(self.slot_offset, self.period_slots)
        _range("effective", self.effective, 0, 0xFFFFFFFF)

    def _fields(self) -> tuple[int, ...]:
        return self.short_id, self.slot_offset, self.period_slots, self.effective


@dataclass(frozen=True, slots=True)
class Leave(_Mac):
    """Either way: ``short_id`` leaves (tag request) or is removed (gateway); 65535 = all tags."""

    TYPE: ClassVar[int] = 0x05
    _FMT: ClassVar[struct.Struct] = struct.Struct(">HB")
    short_id: int
    reason: int = LeaveReason.TAG_REQUEST

    def _check(self) -> None:
        _short("short_id", self.short_id, broadcast=True)
        _range("reason", self.reason, 0, 255)

    def _fields(self) -> tuple[int, ...]:
        return self.short_id, self.reason


@dataclass(frozen=True, slots=True)
class AcceptEntry:
    """One tag's assignment inside a :class:`JoinAccept`."""

    eui: int
    short_id: int
    slot_offset: int
    period_slots: int


_ENTRY = struct.Struct(">QHHH")
_ACCEPT_HEAD = struct.Struct(">QIHHI")
_SLOTS_HEAD = struct.Struct(">QIBBB")


@dataclass(frozen=True, slots=True)
class JoinAccept(_Mac):
    """Gateway -> tags: up to :data:`ACCEPT_MAX` assignments from superframe ``epoch``, and the time.

    The time fields are those of :class:`TimeSync` (gateway time at the start of this packet's
    transmission, its superframe, the slot layout): a tag can blink in its slot as soon as it has
    heard its entry, without waiting for a separate sync.
    """

    TYPE: ClassVar[int] = 0x06
    gateway_time_us: int
    superframe: int
    epoch: int
    entries: tuple[AcceptEntry, ...]
    slot_us: int = SLOT_US
    slots_per_superframe: int = SLOTS_PER_SUPERFRAME

    def _check(self) -> None:
        _range("gateway_time_us", self.gateway_time_us, 0, (1 << 64) - 1)
        _range("superframe", self.superframe, 0, 0xFFFFFFFF)
        _range("epoch", self.epoch, 0, 0xFFFFFFFF)
        _range("slot_us", self.slot_us, 1, 0xFFFF)
        _range("slots_per_superframe", self.slots_per_superframe, 1, 0xFFFF)
        if not 1 <= len(self.entries) <= ACCEPT_MAX:
            raise ValueError(f"JOIN_ACCEPT carries 1..{ACCEPT_MAX} entries, got {len(self.entries)}")
        for e in self.entries:
            _range("eui", e.eui, 0, (1 << 64) - 1)
            _short("short_id", e.short_id)
            _slots(e.slot_offset, e.period_slots)

    def _fields(self) -> tuple[int, ...]:  # pragma: no cover - encode is overridden
        raise NotImplementedError

    def encode(self) -> bytes:
        self._check()
        body = _HEAD.pack(MAC_VERSION, self.TYPE) + _ACCEPT_HEAD.pack(
            self.gateway_time_us, self.superframe, self.slot_us, self.slots_per_superframe, self.epoch)
        body += b"".join(_ENTRY.pack(e.eui, e.short_id, e.slot_offset, e.period_slots) for e in self.entries)
        return body + binascii.crc_hqx(body, 0xFFFF).to_bytes(2, "big")

    @classmethod
    def _decode(cls, body: bytes) -> "JoinAccept":
        n, rest = divmod(len(body) - _ACCEPT_HEAD.size, _ENTRY.size)
        if len(body) < _ACCEPT_HEAD.size + _ENTRY.size or rest:
            raise ValueError(f"body is {len(body)} B, expected {_ACCEPT_HEAD.size} + 14 per entry")
        t, sf, slot_us, slots, epoch = _ACCEPT_HEAD.unpack_from(body)
        entries = tuple(AcceptEntry(*_ENTRY.unpack_from(body, _ACCEPT_HEAD.size + i * _ENTRY.size))
                        for i in range(n))
        return cls(t, sf, epoch, entries, slot_us, slots)

    def entry_for(self, eui: int) -> AcceptEntry | None:
        return next((e for e in self.entries if e.eui == eui), None)


@dataclass(frozen=True, slots=True)
class JoinSlots(_Mac):
    """Gateway -> all: a round of join slots of ``slot_ms`` each begins 1 ms after this packet ends.

    Slot ``i < len(polled)`` belongs to the unjoined tag whose factory address is ``polled[i]`` (its
    low byte, with :data:`JOIN_SLOTS_FLAG_8BIT`): the receivers already hear it blinking. The
    ``open_slots`` slots after them are for any other unjoined tag, one picked at random. The time
    fields are those of :class:`TimeSync`.
    """

    TYPE: ClassVar[int] = 0x07
    gateway_time_us: int
    superframe: int
    slot_ms: int
    open_slots: int
    polled: tuple[int, ...] = ()
    flags: int = 0

    def _check(self) -> None:
        _range("gateway_time_us", self.gateway_time_us, 0, (1 << 64) - 1)
        _range("superframe", self.superframe, 0, 0xFFFFFFFF)
        _range("slot_ms", self.slot_ms, 1, 255)
        _range("open_slots", self.open_slots, 0, 255)
        _range("flags", self.flags, 0, 255)
        if len(self.polled) > POLL_MAX:
            raise ValueError(f"JOIN_SLOTS polls at most {POLL_MAX} addresses, got {len(self.polled)}")
        if not self.polled and not self.open_slots:
            raise ValueError("JOIN_SLOTS needs polled addresses or open slots")
        for a in self.polled:
            _range("polled address", a, 0, 0xFFFF)

    def _fields(self) -> tuple[int, ...]:  # pragma: no cover - encode is overridden
        raise NotImplementedError

    def encode(self) -> bytes:
        self._check()
        body = _HEAD.pack(MAC_VERSION, self.TYPE) + _SLOTS_HEAD.pack(
            self.gateway_time_us, self.superframe, self.slot_ms, self.open_slots, self.flags)
        body += b"".join(a.to_bytes(2, "big") for a in self.polled)
        return body + binascii.crc_hqx(body, 0xFFFF).to_bytes(2, "big")

    @classmethod
    def _decode(cls, body: bytes) -> "JoinSlots":
        if len(body) < _SLOTS_HEAD.size or (len(body) - _SLOTS_HEAD.size) % 2:
            raise ValueError(f"body is {len(body)} B, expected {_SLOTS_HEAD.size} + 2 per polled address")
        t, sf, slot_ms, open_slots, flags = _SLOTS_HEAD.unpack_from(body)
        polled = tuple(int.from_bytes(body[i:i + 2], "big") for i in range(_SLOTS_HEAD.size, len(body), 2))
        return cls(t, sf, slot_ms, open_slots, polled, flags)

    @property
    def slots(self) -> int:
        return len(self.polled) + self.open_slots

    def slot_for(self, address: int) -> int | None:
        """The polled slot of a tag with this factory address, or ``None``."""
        a = address & 0xFF if self.flags & JOIN_SLOTS_FLAG_8BIT else address & 0xFFFF
        try:
            return self.polled.index(a)
        except ValueError:
            return None


MacMessage = Union[JoinRequest, SlotAssignment, TimeSync, Reslot, Leave, JoinAccept, JoinSlots]
_TYPES = {c.TYPE: c for c in (JoinRequest, SlotAssignment, TimeSync, Reslot, Leave, JoinAccept, JoinSlots)}


def decode_mac(packet: bytes) -> MacMessage:
    """Decode one LoRa payload; raises :class:`FrameError` for a bad CRC, version, type or length."""
    packet = bytes(packet)
    if len(packet) < 4:
        raise FrameError(f"MAC packet of {len(packet)} B is shorter than its 4-byte frame", packet)
    if binascii.crc_hqx(packet[:-2], 0xFFFF) != int.from_bytes(packet[-2:], "big"):
        raise FrameError("MAC packet CRC-16 mismatch", packet)
    version, kind = _HEAD.unpack_from(packet)
    if version != MAC_VERSION:
        raise FrameError(f"MAC version {version} not supported (this is version {MAC_VERSION})", packet)
    cls = _TYPES.get(kind)
    if cls is None:
        raise FrameError(f"unknown MAC message type 0x{kind:02X}", packet)
    body = packet[2:-2]
    try:
        if cls in (JoinAccept, JoinSlots):
            msg = cls._decode(body)
        else:
            if len(body) != cls._FMT.size:
                raise ValueError(f"body is {len(body)} B, expected {cls._FMT.size}")
            v = cls._FMT.unpack(body)
            msg = cls(v[0], v[1] / RATE_STEPS_PER_HZ, v[2]) if cls is JoinRequest else cls(*v)
        msg._check()
    except ValueError as exc:
        raise FrameError(f"MAC {cls.__name__}: {exc}", packet) from None
    return msg
