"""The receive path of a port, liberal as the reference host: what each MIN frame is, and what was ignored.

Receiver firmware is not ours, and nothing published says which MIN application id or which MIN
layer (plain or transport) a build uses. The XRLoc authors' own host reads the receivers with the
reference transport class and dispatches on the payload's first byte, whatever the id. So does
this module: a frame of **any application id 0..63, plain or transport**, is classified from its
payload alone::

    type byte 0, 13 B   compact report            (8-bit tag address)
    type byte 0, 14 B   extended compact report   (16-bit tag address)
    type byte 0, 183 B  full diagnostic report
    anything else       ignored, with a reason

Nothing is dropped silently. :class:`IgnoredFrames` counts every ignored frame by reason and by MIN
id (bounded: a handful of reasons times 256 ids) and words one WARNING per reason the first time it
happens on the port, e.g. ``rx2: frame with MIN id 5 ignored: not a receiver report (payload type
0x07, 9 B)``; :meth:`IgnoredFrames.lines` gives the running totals in the same words
(``rx2: 120 frames with MIN id 5 ignored: not a receiver report``).

:class:`ReceiverChannel` strings the layers of one receiver port together - MIN decoder, T-MIN
transport (ACKs, NACKs, reordering), classification, report decoding - so that the daemon's serial
protocol object only buffers bytes, calls :meth:`ReceiverChannel.feed` and writes what it returns.
:class:`GatewayChannel` does the same for the gateway port (its messages, by MIN id).
"""

from __future__ import annotations

from enum import Enum
from typing import Any

from ..errors import FrameError
from . import dw1000
from .dw1000 import COMPACT_REPORT_B, EXTENDED_REPORT_B, FULL_REPORT_B, REPORT_TYPE, CompactReport, FullReport
from .gateway import decode_message
from .min import MAX_PAYLOAD_B, TRANSPORT_BIT, MinDecoder, MinFrame
from .transport import ACK_DELAY_S, ACK_EVERY, NACK_REPEAT_S, Transport


def host_transport() -> Transport:
    """The host end of a port's T-MIN link: the reference's rules, with repeated NACKs and delayed
    ACKs (:mod:`~xrloc_core.wire.transport`), which the reference MCU accepts as they are."""
    return Transport(nack_repeat_s=NACK_REPEAT_S, ack_every=ACK_EVERY, ack_delay_s=ACK_DELAY_S)


class ReportKind(str, Enum):
    """What a receiver payload is."""

    COMPACT = "compact"
    EXTENDED = "extended"
    FULL = "full"


class Ignored(str, Enum):
    """Why a frame was not used. The value is the counter key in /v1/status and /metrics."""

    NOT_REPORT = "not_report"
    """Payload type byte other than 0: a command reply, a log line, another protocol."""
    EMPTY = "empty"
    """No payload at all."""
    BAD_LENGTH = "bad_length"
    """Type 0 but neither 13, 14 nor 183 bytes."""
    DUPLICATE = "duplicate"
    """Transport frame already delivered (a retransmission whose ACK was lost)."""
    OUT_OF_WINDOW = "out_of_window"
    """Transport sequence neither next, nor early within the window, nor a recent duplicate."""
    UNEXPECTED_ID = "unexpected_id"
    """Gateway port: a MIN id that is no gateway-to-host message."""
    BAD_MESSAGE = "bad_message"
    """Gateway port: a known message id whose payload does not decode."""
    BAD_REPORT = "bad_report"
    """A report of the right type and length whose fields do not decode (not expected to occur)."""


_WORDS = {
    Ignored.NOT_REPORT: "not a receiver report",
    Ignored.EMPTY: "empty payload",
    Ignored.BAD_LENGTH: "receiver report of a length no firmware sends",
    Ignored.DUPLICATE: "duplicate transport frame (already delivered)",
    Ignored.OUT_OF_WINDOW: "transport sequence outside the receive window",
    Ignored.UNEXPECTED_ID: "not a gateway message",
    Ignored.BAD_MESSAGE: "malformed gateway message",
    Ignored.BAD_REPORT: "malformed receiver report",
}

_KIND_BY_LENGTH = {COMPACT_REPORT_B: ReportKind.COMPACT, EXTENDED_REPORT_B: ReportKind.EXTENDED,
                   FULL_REPORT_B: ReportKind.FULL}


def classify_payload(payload: bytes) -> ReportKind | Ignored:
    """What a receiver frame's payload is: a :class:`ReportKind`, or the :class:`Ignored` reason."""
    if not payload:
        return Ignored.EMPTY
    if payload[0] != REPORT_TYPE:
        return Ignored.NOT_REPORT
    return _KIND_BY_LENGTH.get(len(payload), Ignored.BAD_LENGTH)


def _detail(reason: Ignored, payload: bytes, note: str | None) -> str:
    if note:
        return note
    if reason is Ignored.NOT_REPORT:
        return f"payload type 0x{payload[0]:02X}, {len(payload)} B"
    if reason is Ignored.BAD_LENGTH:
        return f"{len(payload)} B; reports are {COMPACT_REPORT_B}, {EXTENDED_REPORT_B} or {FULL_REPORT_B} B"
    return ""


class IgnoredFrames:
    """Counts of ignored frames on one port, by reason and by MIN id, and their one-time warnings.

    ``add(reason, frame)`` counts; the first frame of each reason queues a WARNING text that
    :meth:`take_warnings` hands out once (the daemon logs it; repeats are only counted). Memory is
    bounded by the reasons times the 256 ID/control values.
    """

    def __init__(self, port: str) -> None:
        self.port = port
        self.total = 0
        self.by_reason: dict[str, int] = {}
        self.by_id: dict[tuple[str, int], int] = {}
        self._warned: set[str] = set()
        self._warnings: list[str] = []

    def add(self, reason: Ignored, frame: MinFrame | None = None, note: str | None = None) -> None:
        """Count one ignored frame (``frame`` may be ``None`` when only the reason is known)."""
        self.total += 1
        key = reason.value
        self.by_reason[key] = self.by_reason.get(key, 0) + 1
        mid = -1 if frame is None else frame.app_id
        self.by_id[(key, mid)] = self.by_id.get((key, mid), 0) + 1
        if key not in self._warned:
            self._warned.add(key)
            detail = _detail(reason, frame.payload if frame is not None else b"", note)
            self._warnings.append(f"{self._what(reason, 1, mid)}{f' ({detail})' if detail else ''}; "
                                  f"further ones are counted by reason in /v1/status and /metrics")

    def _what(self, reason: Ignored, n: int, mid: int) -> str:
        frames = "frame" if n == 1 else "frames"
        where = f" with MIN id {mid}" if mid >= 0 else ""
        return f"{self.port}: {n} {frames}{where} ignored: {_WORDS[reason]}"

    def take_warnings(self) -> list[str]:
        """The WARNING texts not yet handed out (each reason's first frame), oldest first."""
        out, self._warnings = self._warnings, []
        return out

    def lines(self) -> list[str]:
        """Running totals, one line per (reason, MIN id): ``rx2: 120 frames with MIN id 5 ignored: ...``."""
        return [self._what(Ignored(r), n, mid) for (r, mid), n in sorted(self.by_id.items())]

    def as_dict(self) -> dict[str, Any]:
        """``{"total": n, "by_reason": {reason: n}, "by_id": {"reason:id": n}}`` (id -1: unknown)."""
        return {"total": self.total, "by_reason": dict(self.by_reason),
                "by_id": {f"{r}:{mid}": n for (r, mid), n in sorted(self.by_id.items())}}


class ReceiverChannel:
    """One receiver port session: bytes in, reports and frames to write out. Pure, no clock.

    ``feed(data, now) -> (reports, frames_to_send)``: every report of any MIN id, plain or transport,
    in order; transport frames are ACKed (NACKed on a gap) through :attr:`transport`.
    ``tick(now)`` gives repeated ACKs when :meth:`next_deadline` comes; ``open(now)`` starts a session
    and returns the RESET to write first (a plain-MIN firmware ignores it). Full reports get the tag
    address ``diag_tag`` (they carry none). Counters: :attr:`decoder` ``.stats``, :attr:`transport`
    ``.stats``, :attr:`ignored`, and :attr:`kinds` (reports by kind).
    """

    def __init__(self, name: str, *, diag_tag: int = dw1000.DIAG_TAG_DEFAULT,
                 transport: Transport | None = None) -> None:
        self.name = name
        self.diag_tag = diag_tag
        self.decoder = MinDecoder(max_payload=MAX_PAYLOAD_B)
        self.transport = transport if transport is not None else host_transport()
        self.ignored = IgnoredFrames(name)
        self.kinds = {k.value: 0 for k in ReportKind}

    def open(self, now: float) -> list[bytes]:
        """A new session (port opened or reopened): fresh decoder and transport; returns the RESET."""
        self.decoder.reset()
        return self.transport.open(now)

    def feed(self, data: bytes, now: float) -> tuple[list[CompactReport | FullReport], list[bytes]]:
        """Decode ``data`` (any chunking). Returns (reports in order, frames to write)."""
        reports: list[CompactReport | FullReport] = []
        send: list[bytes] = []
        tr = self.transport
        plain = 0
        for frame in self.decoder.feed(data):
            if not frame.min_id & TRANSPORT_BIT:
                plain += 1
                self._report(frame, reports)
                continue
            got, out = tr.received(frame, now)
            send += out
            if tr.dropped is not None:
                self.ignored.add(Ignored(tr.dropped), frame, f"seq {frame.seq}, next wanted {tr.rn}")
            for f in got:
                self._report(f, reports)
        tr.plain_received(plain, now)
        return reports, send

    def _report(self, f: MinFrame, reports: list) -> None:
        p = f.payload
        kind = _KIND_BY_LENGTH.get(len(p)) if p and p[0] == REPORT_TYPE else None
        if kind is None:
            self.ignored.add(classify_payload(p), f)
            return
        try:
            reports.append(dw1000.decode_report(p, self.diag_tag))
        except FrameError as exc:
            self.ignored.add(Ignored.BAD_REPORT, f, str(exc))
            return
        self.kinds[kind.value] += 1

    def tick(self, now: float) -> list[bytes]:
        return self.transport.tick(now)

    def next_deadline(self) -> float | None:
        return self.transport.next_deadline()

    def take_warnings(self) -> list[str]:
        return self.ignored.take_warnings()

    def status(self) -> dict[str, Any]:
        """Decoder, transport and ignored-frame counters and reports by kind, JSON-able."""
        return {"decoder": self.decoder.stats.as_dict(), "transport": self.transport.stats.as_dict(),
                "reports": dict(self.kinds),
                "ignored": self.ignored.as_dict()}


_GATEWAY_TO_HOST = frozenset((0x21, 0x22, 0x23, 0x24, 0x25))
"""MIN ids of the gateway's messages to the host (TX_RESULT .. ERROR, section 4 of docs/protocols.md)."""


class GatewayChannel:
    """The gateway port session, receive side: bytes in, gateway messages and frames to write out.

    Like :class:`ReceiverChannel`: any framing (plain or transport, ACKed through :attr:`transport`),
    and nothing dropped silently: a MIN id that is no gateway-to-host message is ``unexpected_id``
    (e.g. a command echoed back), a message that does not decode ``bad_message``.
    """

    def __init__(self, name: str = "gateway", *, transport: Transport | None = None) -> None:
        self.name = name
        self.decoder = MinDecoder(max_payload=MAX_PAYLOAD_B)
        self.transport = transport if transport is not None else host_transport()
        self.ignored = IgnoredFrames(name)
        self.messages = 0

    def open(self, now: float) -> list[bytes]:
        self.decoder.reset()
        return self.transport.open(now)

    def feed(self, data: bytes, now: float) -> tuple[list[Any], list[bytes]]:
        msgs: list[Any] = []
        send: list[bytes] = []
        tr = self.transport
        for frame in self.decoder.feed(data):
            got, out = tr.received(frame, now)
            send += out
            if tr.dropped is not None:
                self.ignored.add(Ignored(tr.dropped), frame, f"seq {frame.seq}, next wanted {tr.rn}")
            for f in got:
                if f.app_id not in _GATEWAY_TO_HOST:
                    self.ignored.add(Ignored.UNEXPECTED_ID, f, f"{len(f.payload)} B")
                    continue
                try:
                    msgs.append(decode_message(f.app_id, f.payload))
                except FrameError as exc:
                    self.ignored.add(Ignored.BAD_MESSAGE, f, str(exc))
                    continue
                self.messages += 1
        return msgs, send

    def tick(self, now: float) -> list[bytes]:
        return self.transport.tick(now)

    def next_deadline(self) -> float | None:
        return self.transport.next_deadline()

    def take_warnings(self) -> list[str]:
        return self.ignored.take_warnings()

    def status(self) -> dict[str, Any]:
        return {"decoder": self.decoder.stats.as_dict(), "transport": self.transport.stats.as_dict(),
                "messages": self.messages, "ignored": self.ignored.as_dict()}
