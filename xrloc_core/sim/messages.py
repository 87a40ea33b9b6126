"""The MAC as the simulated tags understand it: the meaning of the LoRa air messages, not their bytes.

The byte encoding lives in :mod:`xrloc_core.wire.mac`; the emulator translates between the two. The
superframe is 1000 slots of 1 ms in the gateway's clock, superframe k starting at gateway time k s.
A tag assigned ``(offset_slots, period_slots)`` blinks in slots ``offset + n * period`` (n = 0, 1, ...,
counted from gateway time 0), centred in the slot.
"""

from __future__ import annotations

from dataclasses import dataclass

SLOT_S = 1e-3
"""Slot width (paper, section 5): a 0.17 ms blink plus guard for +-0.4 ms of residual clock error."""

SLOTS_PER_SUPERFRAME = 1000
"""1000 slots: 1000 location updates per second in total (10 tags at 100 Hz, 1000 at 1 Hz)."""

SUPERFRAME_S = SLOT_S * SLOTS_PER_SUPERFRAME


@dataclass(frozen=True)
class JoinRequest:
    """Uplink: a tag announces itself (its EUI-64) and the blink rate it wants (Hz)."""

    eui: int
    rate_hz: float


@dataclass(frozen=True)
class SlotAssign:
    """Downlink: the tag ``eui`` blinks in slots ``offset_slots + n * period_slots``. Also used to re-slot."""

    eui: int
    offset_slots: int
    period_slots: int

    def __post_init__(self) -> None:
        if not 1 <= self.period_slots <= SLOTS_PER_SUPERFRAME:
            raise ValueError(f"period_slots must be in 1..{SLOTS_PER_SUPERFRAME}, got {self.period_slots}")
        if not 0 <= self.offset_slots < self.period_slots:
            raise ValueError(f"offset_slots must be in 0..period_slots-1, got {self.offset_slots}")


@dataclass(frozen=True)
class TimeSync:
    """Downlink broadcast: the gateway's clock (s) at the start of this packet's transmission.

    ``None`` asks the gateway to stamp it when the packet goes on air (what real gateways do: the
    host cannot know the exact transmit instant).
    """

    gateway_time_s: float | None = None


@dataclass(frozen=True)
class Release:
    """Downlink: the tag ``eui`` loses its slot and blinks unscheduled until assigned again."""

    eui: int


Message = JoinRequest | SlotAssign | TimeSync | Release

DEFAULT_SIZE_BYTES = {JoinRequest: 12, SlotAssign: 14, TimeSync: 10, Release: 10}
"""Payload sizes for LoRa air time when no encoder is given: type byte, EUI-64 and fields, CRC-free."""


def default_size(message: Message) -> int:
    """Payload length (bytes) of ``message`` on the LoRa air."""
    return DEFAULT_SIZE_BYTES[type(message)]
