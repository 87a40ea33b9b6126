"""Host protocol of the LoRa (SX1272) gateway, carried in MIN frames on its serial port.

The MIN application id is the message type; every payload is little endian and starts with a
16-bit request id (``req``) chosen by the host, echoed by the gateway in its reply, so a reply
matches its request whatever arrives in between. Unsolicited gateway messages (received packets,
errors not tied to a request) use :data:`REQ_NONE`. Gateway time is a free-running 64-bit
microsecond counter of the gateway (no wrap in practice).

Host -> gateway                              Gateway -> host
  0x01 TX_NOW     req, packet                  0x21 TX_RESULT   req, status, t_us (start of TX)
  0x02 TX_AT      req, t_us u64, packet        0x22 RX_PACKET   req=NONE, t_us, rssi, snr, packet
  0x03 TIME_QUERY req                          0x23 TIME_REPLY  req, t_us
  0x04 SET_RADIO  req, settings                0x24 RADIO_ACK   req, status
                                               0x25 ERROR       req or NONE, code, UTF-8 text

Byte layouts: docs/protocols.md. ``encode()`` returns the MIN payload, ``frame()`` the MIN frame;
:func:`decode_message` turns a received MIN frame back into a message or raises :class:`FrameError`.
"""

from __future__ import annotations

import struct
from abc import ABC, abstractmethod
from dataclasses import dataclass
from enum import IntEnum
from typing import ClassVar, Union

from ..errors import FrameError
from .min import MinFrame, encode_frame

REQ_NONE = 0xFFFF
"""Request id of gateway messages that answer no request."""

MAX_TX_NOW_PACKET_B = 255 - 2
"""Largest packet in TX_NOW: the 255-byte MIN payload less the request id."""
MAX_TX_AT_PACKET_B = 255 - 2 - 8
"""Largest packet in TX_AT: less the request id and the start time. MAC messages are <= 21 B."""
MAX_RX_PACKET_B = 255 - 14
"""Largest packet an RX_PACKET carries (request id, time, RSSI, SNR take 14 B); the gateway drops
longer ones, which no xrloc tag sends."""

SX1272_FREQ_HZ = (860_000_000, 1_020_000_000)
"""SX1272 synthesiser range."""
SX1272_BW_HZ = (125_000, 250_000, 500_000)
SX1272_SF = range(6, 13)
SX1272_CR = range(1, 5)
"""Coding rate index: 1..4 means 4/5..4/8 (RegModemConfig1 CodingRate)."""
SX1272_TX_POWER_DBM = (-1, 20)
"""RFO pin from -1 dBm up to PA_BOOST's 20 dBm."""


class TxStatus(IntEnum):
    SENT = 0
    TOO_LATE = 1
    """TX_AT time already past when the gateway got to it."""
    BUSY = 2
    """Radio transmitting, or another scheduled packet overlaps."""
    TOO_FAR = 3
    """TX_AT more than the gateway's scheduling horizon ahead."""
    BAD_PACKET = 4


class ErrorCode(IntEnum):
    UNKNOWN_MESSAGE = 1
    BAD_LENGTH = 2
    BAD_SETTINGS = 3
    RADIO_FAULT = 4
    QUEUE_FULL = 5
    INTERNAL = 6


def _req(req: int) -> None:
    if not isinstance(req, int) or not 0 <= req <= 0xFFFF:
        raise ValueError(f"request id must be 0..65535, got {req!r}")


def _packet(packet: bytes, limit: int) -> bytes:
    packet = bytes(packet)
    if not 1 <= len(packet) <= limit:
        raise ValueError(f"LoRa packet must be 1..{limit} bytes, got {len(packet)}")
    return packet


class _Message(ABC):
    MIN_ID: ClassVar[int]

    @abstractmethod
    def encode(self) -> bytes:
        """The MIN payload; raises ``ValueError`` when a field is out of range."""

    def frame(self) -> bytes:
        """The complete MIN frame for the serial port."""
        return encode_frame(self.MIN_ID, self.encode())


@dataclass(frozen=True, slots=True)
class TxNow(_Message):
    """Transmit ``packet`` as soon as the radio is free."""

    MIN_ID: ClassVar[int] = 0x01
    req: int
    packet: bytes

    def encode(self) -> bytes:
        _req(self.req)
        return struct.pack("<H", self.req) + _packet(self.packet, MAX_TX_NOW_PACKET_B)


@dataclass(frozen=True, slots=True)
class TxAt(_Message):
    """Start transmitting ``packet`` when the gateway clock reads ``t_us``."""

    MIN_ID: ClassVar[int] = 0x02
    req: int
    t_us: int
    packet: bytes

    def encode(self) -> bytes:
        _req(self.req)
        if not 0 <= self.t_us < 1 << 64:
            raise ValueError(f"t_us must be a u64 of gateway microseconds, got {self.t_us}")
        return struct.pack("<HQ", self.req, self.t_us) + _packet(self.packet, MAX_TX_AT_PACKET_B)


@dataclass(frozen=True, slots=True)
class TimeQuery(_Message):
    MIN_ID: ClassVar[int] = 0x03
    req: int

    def encode(self) -> bytes:
        _req(self.req)
        return struct.pack("<H", self.req)


@dataclass(frozen=True, slots=True)
class RadioSettings:
    """LoRa modem settings. ``cr`` 1..4 is 4/5..4/8; ``ldro`` None picks the SX1272 rule
    (see :func:`xrloc_core.wire.airtime.ldro_required`)."""

    freq_hz: int = 868_100_000
    sf: int = 7
    bw_hz: int = 125_000
    cr: int = 1
    tx_power_dbm: int = 14
    preamble: int = 8
    crc: bool = True
    explicit_header: bool = True
    ldro: bool | None = None

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first setting the SX1272 cannot do."""
        if not SX1272_FREQ_HZ[0] <= self.freq_hz <= SX1272_FREQ_HZ[1]:
            raise ValueError(f"frequency {self.freq_hz} Hz is outside the SX1272 range 860-1020 MHz")
        if self.sf not in SX1272_SF:
            raise ValueError(f"spreading factor must be 6..12, got {self.sf}")
        if self.bw_hz not in SX1272_BW_HZ:
            raise ValueError(f"bandwidth must be one of {SX1272_BW_HZ} Hz, got {self.bw_hz}")
        if self.cr not in SX1272_CR:
            raise ValueError(f"coding rate index must be 1..4 (4/5..4/8), got {self.cr}")
        if not SX1272_TX_POWER_DBM[0] <= self.tx_power_dbm <= SX1272_TX_POWER_DBM[1]:
            raise ValueError(f"TX power must be -1..20 dBm, got {self.tx_power_dbm}")
        if not 6 <= self.preamble <= 0xFFFF:
            raise ValueError(f"preamble must be 6..65535 symbols, got {self.preamble}")
        if self.sf == 6 and self.explicit_header:
            raise ValueError("SF6 works only with an implicit header")

    def ldro_on(self) -> bool:
        from .airtime import ldro_required
        return ldro_required(self.sf, self.bw_hz) if self.ldro is None else self.ldro


_BW_CODE = {125_000: 0, 250_000: 1, 500_000: 2}
_SETTINGS = struct.Struct("<HIBBBbHB")


@dataclass(frozen=True, slots=True)
class SetRadio(_Message):
    MIN_ID: ClassVar[int] = 0x04
    req: int
    settings: RadioSettings

    def encode(self) -> bytes:
        _req(self.req)
        s = self.settings
        s.validate()
        flags = (s.crc << 0) | ((not s.explicit_header) << 1) | ((s.ldro is not None) << 2) | (
            (bool(s.ldro)) << 3)
        return _SETTINGS.pack(self.req, s.freq_hz, s.sf, _BW_CODE[s.bw_hz], s.cr, s.tx_power_dbm,
                              s.preamble, flags)


@dataclass(frozen=True, slots=True)
class TxResult(_Message):
    """Outcome of TX_NOW / TX_AT; ``t_us`` is when the transmission started (0 if it did not)."""

    MIN_ID: ClassVar[int] = 0x21
    req: int
    status: TxStatus
    t_us: int = 0

    def encode(self) -> bytes:
        _req(self.req)
        return struct.pack("<HBQ", self.req, int(self.status), self.t_us)


@dataclass(frozen=True, slots=True)
class RxPacket(_Message):
    """A LoRa packet the gateway received: gateway time of its end (us), RSSI (dBm), SNR (dB)."""

    MIN_ID: ClassVar[int] = 0x22
    t_us: int
    rssi_dbm: float
    snr_db: float
    packet: bytes
    req: int = REQ_NONE

    def encode(self) -> bytes:
        _req(self.req)
        return struct.pack("<HQhh", self.req, self.t_us, _quarter(self.rssi_dbm, "rssi_dbm"),
                           _quarter(self.snr_db, "snr_db")) + _packet(self.packet, MAX_RX_PACKET_B)


@dataclass(frozen=True, slots=True)
class TimeReply(_Message):
    MIN_ID: ClassVar[int] = 0x23
    req: int
    t_us: int

    def encode(self) -> bytes:
        _req(self.req)
        return struct.pack("<HQ", self.req, self.t_us)


@dataclass(frozen=True, slots=True)
class RadioAck(_Message):
    """Answer to SET_RADIO; ``status`` 0 applied, otherwise an :class:`ErrorCode`."""

    MIN_ID: ClassVar[int] = 0x24
    req: int
    status: int = 0

    def encode(self) -> bytes:
        _req(self.req)
        return struct.pack("<HB", self.req, self.status)


@dataclass(frozen=True, slots=True)
class GatewayError(_Message):
    MIN_ID: ClassVar[int] = 0x25
    req: int
    code: int
    text: str = ""

    def encode(self) -> bytes:
        _req(self.req)
        text = self.text.encode("utf-8")[:252]
        return struct.pack("<HB", self.req, self.code) + text


def _quarter(v: float, name: str) -> int:
    q = round(v * 4)
    if not -32768 <= q <= 32767:
        raise ValueError(f"{name} {v} out of range")
    return q


HostMessage = Union[TxNow, TxAt, TimeQuery, SetRadio]
GatewayMessage = Union[TxResult, RxPacket, TimeReply, RadioAck, GatewayError]
Message = Union[HostMessage, GatewayMessage]


def _dec_tx_now(p: bytes) -> TxNow:
    if len(p) < 3:
        raise ValueError("TX_NOW needs req and at least one packet byte")
    return TxNow(int.from_bytes(p[:2], "little"), p[2:])


def _dec_tx_at(p: bytes) -> TxAt:
    if len(p) < 11:
        raise ValueError("TX_AT needs req, t_us and at least one packet byte")
    req, t = struct.unpack_from("<HQ", p)
    return TxAt(req, t, p[10:])


def _dec_time_query(p: bytes) -> TimeQuery:
    (req,) = struct.unpack("<H", p)
    return TimeQuery(req)


def _dec_set_radio(p: bytes) -> SetRadio:
    req, f, sf, bwc, cr, pw, pre, flags = _SETTINGS.unpack(p)
    if bwc > 2:
        raise ValueError(f"bandwidth code {bwc} unknown")
    s = RadioSettings(f, sf, SX1272_BW_HZ[bwc], cr, pw, pre, bool(flags & 1), not flags & 2,
                      bool(flags & 8) if flags & 4 else None)
    s.validate()
    return SetRadio(req, s)


def _dec_tx_result(p: bytes) -> TxResult:
    req, st, t = struct.unpack("<HBQ", p)
    return TxResult(req, TxStatus(st), t)


def _dec_rx_packet(p: bytes) -> RxPacket:
    if len(p) < 15:
        raise ValueError("RX_PACKET needs its 14-byte header and at least one packet byte")
    req, t, rssi, snr = struct.unpack_from("<HQhh", p)
    return RxPacket(t, rssi / 4.0, snr / 4.0, p[14:], req)


def _dec_time_reply(p: bytes) -> TimeReply:
    return TimeReply(*struct.unpack("<HQ", p))


def _dec_radio_ack(p: bytes) -> RadioAck:
    return RadioAck(*struct.unpack("<HB", p))


def _dec_error(p: bytes) -> GatewayError:
    if len(p) < 3:
        raise ValueError("ERROR needs req and code")
    req, code = struct.unpack_from("<HB", p)
    return GatewayError(req, code, p[3:].decode("utf-8", errors="replace"))


_DECODERS = {
    TxNow.MIN_ID: _dec_tx_now, TxAt.MIN_ID: _dec_tx_at, TimeQuery.MIN_ID: _dec_time_query,
    SetRadio.MIN_ID: _dec_set_radio, TxResult.MIN_ID: _dec_tx_result,
    RxPacket.MIN_ID: _dec_rx_packet, TimeReply.MIN_ID: _dec_time_reply,
    RadioAck.MIN_ID: _dec_radio_ack, GatewayError.MIN_ID: _dec_error,
}


def decode_message(min_id: int, payload: bytes) -> Message:
    """Decode one gateway-protocol message; raises :class:`FrameError` saying what is wrong."""
    dec = _DECODERS.get(min_id & 0x3F)
    if dec is None:
        raise FrameError(f"unknown gateway message id 0x{min_id & 0x3F:02X}", payload)
    try:
        return dec(bytes(payload))
    except (struct.error, ValueError) as exc:
        raise FrameError(f"bad gateway message 0x{min_id & 0x3F:02X}: {exc}", payload) from None


def decode_frame(frame: MinFrame) -> Message:
    """:func:`decode_message` on a decoded :class:`MinFrame`."""
    return decode_message(frame.min_id, frame.payload)
