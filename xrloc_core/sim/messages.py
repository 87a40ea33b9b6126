"""The MAC as the simulated tags understand it: the meaning of the LoRa air messages, not their bytes.

The byte encoding lives in :mod:`xrloc_core.wire.mac`; the emulator translates between the two. The
superframe is 1000 slots of 1 ms in the gateway's clock, superframe k starting at gateway time k s.
A tag assigned ``(offset_slots, period_slots, epoch)`` blinks in the absolute slots
``epoch * 1000 + offset + n * period`` (n = 0, 1, ...; slot s starts at gateway time s ms), centred in
the slot. Once assigned, a tag's UWB address (the byte in receiver reports) is its ``short_id``.
"""

from __future__ import annotations

from dataclasses import dataclass

from ..wire import mac as wire_mac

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
    """Downlink: the tag ``eui`` blinks in slots ``offset_slots + n * period_slots`` from superframe
    ``epoch`` on, with UWB address ``short_id`` (``None``: keep its own). Also used to re-slot."""

    eui: int
    offset_slots: int
    period_slots: int
    epoch: int = 0
    short_id: int | None = None

    def __post_init__(self) -> None:
        if not 1 <= self.period_slots <= SLOTS_PER_SUPERFRAME:
            raise ValueError(f"period_slots must be in 1..{SLOTS_PER_SUPERFRAME}, got {self.period_slots}")
        if not 0 <= self.offset_slots < self.period_slots:
            raise ValueError(f"offset_slots must be in 0..period_slots-1, got {self.offset_slots}")
        if self.epoch < 0:
            raise ValueError(f"epoch must be >= 0, got {self.epoch}")
        if self.short_id is not None and not 0 <= self.short_id <= 0xFFFF:
            raise ValueError(f"short_id must be 16 bits, got {self.short_id}")


@dataclass(frozen=True)
class TimeSync:
    """Downlink broadcast: the gateway's clock (s) at the start of this packet's transmission.

    ``None`` asks the gateway to stamp it when the packet goes on air (what real gateways do: the
    host cannot know the exact transmit instant).
    """

    gateway_time_s: float | None = None


@dataclass(frozen=True)
class Release:
    """Downlink: the tag ``eui`` loses its slot and address and blinks unscheduled until assigned again."""

    eui: int


@dataclass(frozen=True)
class JoinAccept:
    """Downlink broadcast: assignments for several tags at once, and the time (as :class:`TimeSync`;
    ``None``: stamped by the gateway when it goes on air)."""

    assignments: tuple[SlotAssign, ...]
    gateway_time_s: float | None = None


@dataclass(frozen=True)
class JoinSlots:
    """Downlink broadcast: a join round. ``slot_s``-long join slots start 1 ms after the packet ends;
    slot ``i < len(polled)`` is for the unjoined tag whose factory address (its low ``address_bits``
    bits of EUI) is ``polled[i]``; ``open_slots`` follow for anyone else. Carries the time like a sync."""

    polled: tuple[int, ...]
    open_slots: int
    slot_s: float
    address_bits: int = 16
    gateway_time_s: float | None = None

    def slot_for(self, address: int) -> int | None:
        """The polled slot of the tag with this factory address, or ``None``."""
        a = address & ((1 << self.address_bits) - 1)
        return self.polled.index(a) if a in self.polled else None


Message = JoinRequest | SlotAssign | TimeSync | Release | JoinAccept | JoinSlots

DEFAULT_SIZE_BYTES = {
    JoinRequest: len(wire_mac.JoinRequest(1, 1.0, 0).encode()),
    SlotAssign: len(wire_mac.SlotAssignment(1, 1, 0, 1, 0).encode()),
    TimeSync: len(wire_mac.TimeSync(0, 0).encode()),
    Release: len(wire_mac.Leave(1).encode()),
}
"""LoRa payload sizes (bytes) of the air messages, as :mod:`xrloc_core.wire.mac` encodes them."""


_ACCEPT_HEAD_B = len(wire_mac.JoinAccept(0, 0, 0, (wire_mac.AcceptEntry(1, 1, 0, 1),)).encode()) - 14
_SLOTS_HEAD_B = len(wire_mac.JoinSlots(0, 0, 1, 1).encode())


def default_size(message: Message) -> int:
    """Payload length (bytes) of ``message`` on the LoRa air."""
    if isinstance(message, JoinAccept):
        return _ACCEPT_HEAD_B + 14 * len(message.assignments)
    if isinstance(message, JoinSlots):
        return _SLOTS_HEAD_B + 2 * len(message.polled)
    return DEFAULT_SIZE_BYTES[type(message)]
