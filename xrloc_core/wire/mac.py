"""LoRa MAC air messages between the gateway and the tags (the LoRa packet payloads).

Every message is ``version u8 | type u8 | body | CRC-16 (big endian)``. The CRC is CRC-16/CCITT-FALSE
(poly 0x1021, init 0xFFFF; ``binascii.crc_hqx``) over version, type and body. The LoRa PHY CRC already
catches air bit errors, but it is optional in the modem settings, does not cover the gateway's serial
hop, and any LoRa node on the channel passes it; 16 bits are enough on top of it (all bursts up to 16
bits, 1 - 2^-16 of the rest) and cost two bytes where every byte is air time (about one LoRa symbol
per half byte at SF7). Multi-byte fields are big endian (network order; EUI-64s are written that way).

Short ids are 8 bits (1..254) because the UWB compact report carries an 8-bit tag address: the short
id *is* that address. 0 means "not assigned" and 255 addresses all tags. A superframe is
:data:`SLOTS_PER_SUPERFRAME` slots of :data:`SLOT_US`; superframes are numbered from the gateway's
start. Byte layouts: docs/protocols.md.
"""

from __future__ import annotations

import binascii
import struct
from abc import ABC, abstractmethod
from dataclasses import dataclass
from enum import IntEnum
from typing import ClassVar, Union

from ..errors import FrameError

MAC_VERSION = 1
SLOT_US = 1000
"""TDMA slot: 1 ms, the paper's MAC (a 0.17 ms blink plus guard time for clock drift)."""
SLOTS_PER_SUPERFRAME = 1000
"""1000 slots: a 1 s superframe, 1000 location updates per second in total."""
SHORT_ID_UNASSIGNED = 0
SHORT_ID_BROADCAST = 0xFF
SHORT_ID_MIN, SHORT_ID_MAX = 1, 254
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
    _FMT: ClassVar[struct.Struct] = struct.Struct(">QBHHI")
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
    _FMT: ClassVar[struct.Struct] = struct.Struct(">BHHI")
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
    """Either way: ``short_id`` leaves (tag request) or is removed (gateway); 255 = all tags."""

    TYPE: ClassVar[int] = 0x05
    _FMT: ClassVar[struct.Struct] = struct.Struct(">BB")
    short_id: int
    reason: int = LeaveReason.TAG_REQUEST

    def _check(self) -> None:
        _short("short_id", self.short_id, broadcast=True)
        _range("reason", self.reason, 0, 255)

    def _fields(self) -> tuple[int, ...]:
        return self.short_id, self.reason


MacMessage = Union[JoinRequest, SlotAssignment, TimeSync, Reslot, Leave]
_TYPES = {c.TYPE: c for c in (JoinRequest, SlotAssignment, TimeSync, Reslot, Leave)}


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
    if len(body) != cls._FMT.size:
        raise FrameError(f"MAC {cls.__name__} body is {len(body)} B, expected {cls._FMT.size}", packet)
    v = cls._FMT.unpack(body)
    msg = cls(v[0], v[1] / RATE_STEPS_PER_HZ, v[2]) if cls is JoinRequest else cls(*v)
    try:
        msg._check()
    except ValueError as exc:
        raise FrameError(f"MAC {cls.__name__}: {exc}", packet) from None
    return msg
