"""The receivers' firmware as the host sees it: reports framed with MIN, plain or T-MIN transport.

Which MIN id and which layer a receiver firmware build uses is not published (FACTS.md), so the
emulator plays either, on any application id:

* ``plain`` (``min_send_frame``): one frame per report, fire and forget; a corrupted frame is lost.
* ``transport`` (``min_queue_frame``): the MCU end of T-MIN, :class:`~xrloc_core.wire.transport.Transport`
  with ``stash=False`` and the reference's numbers: at most 16 frames unacknowledged, the oldest sent
  again after 50 ms without an ACK and a NACKed range at once, and a report that finds the window
  full is refused (``min_queue_frame`` fails) and counted, never queued. The host's RESET restarts
  the sequence at 0 and drops what was queued.

Pure: no clock, no I/O (the emulator passes ``now`` and writes the frames).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

from xrloc_core.wire.min import ID_MASK, MinDecoder, encode_frame
from xrloc_core.wire.transport import Transport

FRAMINGS = ("plain", "transport")


@dataclass
class FirmwareCounters:
    reports: int = 0
    """Reports put on the wire (plain) or into the transport window."""
    refused: int = 0
    """Reports dropped because the transport window was full (16 frames unacknowledged)."""
    late: int = 0
    """Reports the emulator produced late (its loop had stalled), among ``reports`` and ``refused``."""
    refused_late: int = 0
    """Refused reports among the late ones: a stalled emulator catches up in a burst, which a window
    of 16 cannot take; the firmware it plays would have sent them one by one. Not the host's doing."""
    host_frames: int = 0
    """MIN frames the host wrote (its RESETs and ACKs)."""
    dropped_by_reset: int = 0
    """Reports still queued when a host RESET arrived (the reference drops them: at most 16 per RESET)."""


class ReceiverFirmware:
    """One receiver's MIN end. :meth:`report` takes a report payload; :meth:`host_bytes` what the
    host wrote; :meth:`tick` gives what is due (new frames the window admits, retransmissions)."""

    def __init__(self, min_id: int = 0, framing: str = "plain") -> None:
        if not 0 <= min_id <= ID_MASK:
            raise ValueError(f"MIN application ids are 0..{ID_MASK}, got {min_id}")
        if framing not in FRAMINGS:
            raise ValueError(f"framing must be one of {', '.join(FRAMINGS)}, got {framing!r}")
        self.min_id = min_id
        self.framing = framing
        self.transport = Transport(stash=False) if framing == "transport" else None
        self.decoder = MinDecoder()
        self.counters = FirmwareCounters()

    def report(self, payload: bytes, out: list[bytes], late: bool = False) -> bool:
        """A report. Plain: its frame is appended to ``out``. Transport: it is queued in the window
        (:meth:`tick` sends it), or refused when the window is full (counted). Returns whether it
        was taken. ``late``: the emulator produces it behind its time (counted apart)."""
        self.counters.late += late
        if self.transport is None:
            self.counters.reports += 1
            out.append(encode_frame(self.min_id, payload))
            return True
        if self.transport.send(self.min_id, payload):
            self.counters.reports += 1
            return True
        self.counters.refused += 1
        self.counters.refused_late += late
        return False

    def tick(self, now: float) -> list[bytes]:
        return self.transport.tick(now) if self.transport is not None else []

    def host_bytes(self, data: bytes, now: float) -> list[bytes]:
        """Bytes from the host; returns the frames to write back (retransmissions a NACK asked for)."""
        out: list[bytes] = []
        for frame in self.decoder.feed(data):
            self.counters.host_frames += 1
            if self.transport is not None:
                if frame.is_reset:
                    self.counters.dropped_by_reset += self.transport.queued
                out += self.transport.received(frame, now)[1]
        return out

    def restart(self) -> None:
        """The device was unplugged and comes back: a fresh MCU (sequence 0, nothing queued)."""
        self.__init__(self.min_id, self.framing)

    def status(self) -> dict[str, Any]:
        out: dict[str, Any] = {"framing": self.framing, "min_id": self.min_id, **asdict(self.counters)}
        if self.transport is not None:
            out["transport"] = self.transport.stats.as_dict()
            out["unacked"] = self.transport.unacked
        return out
