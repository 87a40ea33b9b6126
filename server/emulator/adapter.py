"""Translation between the simulation's records and the wire codecs of :mod:`xrloc_core.wire`.

The simulation speaks in meanings (:mod:`xrloc_core.sim.messages`, :class:`~xrloc_core.sim.receiver.RawReport`);
the wire modules own every byte layout. This module only maps fields, so the emulator never carries
a copy of a codec.
"""

from __future__ import annotations

from xrloc_core.sim import messages as sim_mac
from xrloc_core.sim.receiver import RawReport
from xrloc_core.sim.tag import SimTag
from xrloc_core.wire import mac as wire_mac
from xrloc_core.wire.airtime import BLINK_FRAME_B
from xrloc_core.wire.dw1000 import (RX_TTCKI_BY_PRF, RXPACC_SFD_CORRECTION, STAMP_MASK, CompactReport,
                                    FullReport)

BATTERY_MV = 3000
"""What simulated tags report as their battery voltage in join requests (a fresh CR2032-class cell)."""

SYS_STATUS_GOOD_FRAME = (1 << 8) | (1 << 9) | (1 << 10) | (1 << 11) | (1 << 13) | (1 << 14)
"""SYS_STATUS after a good frame: RXPRD, RXSFDD, LDEDONE, RXPHD, RXDFR and RXFCG set."""

RXBR_6M8 = 2
"""RX_FINFO.RXBR code of 6.8 Mb/s (bits 14:13)."""

ANTENNA_DELAY_TICKS = 16450
"""RX_STAMP minus RX_RAWST: the receive antenna delay programmed in a DW1000 (about 257 ns)."""

LDE_THRESH_PER_NOISE = 13
"""LDE threshold as a multiple of STD_NOISE (the DW1000's default NTM gives roughly this)."""


def compact_report(r: RawReport) -> CompactReport:
    """The compact report of one simulated reception (13 bytes, or 14 with ``encode(extended=True)``:
    the tag address then has 16 bits)."""
    return CompactReport(r.address, r.seq, r.rcphase, r.rx_stamp, r.fp_i, r.fp_q)


def full_report(r: RawReport) -> FullReport:
    """The full diagnostic (183-byte) report of one simulated reception (needs ``r.cir``, 32 taps).

    RXPACC is written so that, with RXPACC == RXPACC_NOSAT (no saturation), the SFD-corrected count is
    the one the simulated power levels were computed with.
    """
    raw_pacc = r.rxpacc + RXPACC_SFD_CORRECTION[(6_800_000, True)]
    finfo = (raw_pacc << 20) | (RXBR_6M8 << 13) | BLINK_FRAME_B
    return FullReport(
        seq=r.seq, sys_status=SYS_STATUS_GOOD_FRAME, rx_finfo=finfo, std_noise=r.std_noise,
        fp_ampl2=r.fp_ampl2, fp_ampl3=r.fp_ampl3, cir_pwr=r.cir_pwr, rx_ttcki=RX_TTCKI_BY_PRF[64],
        rxtofs=max(-(1 << 18), min((1 << 18) - 1, r.drx_car_int // 8)), rsmpdel=0x2A, rcphase=r.rcphase,
        rx_stamp=r.rx_stamp, fp_index_raw=r.fp_index, fp_ampl1=r.fp_ampl1,
        rx_rawst=(r.rx_stamp - ANTENNA_DELAY_TICKS) & STAMP_MASK, drx_car_int=r.drx_car_int,
        rxpacc_nosat=raw_pacc, lde_thresh=min(0xFFFF, LDE_THRESH_PER_NOISE * r.std_noise),
        lde_ppindx=r.fp_index // 64 + 3, lde_ppampl=min(0xFFFF, r.fp_ampl2 * 2), tc_sarl=0x8000 + 60,
        cir_i=tuple(int(v) for v in r.cir[:, 0]), cir_q=tuple(int(v) for v in r.cir[:, 1]), tag=r.address)


def uplink_packet(message: sim_mac.Message) -> bytes:
    """The LoRa payload a simulated tag transmits for ``message`` (join requests only go up)."""
    if isinstance(message, sim_mac.JoinRequest):
        return wire_mac.JoinRequest(message.eui, message.rate_hz, BATTERY_MV).encode()
    raise ValueError(f"simulated tags do not send {type(message).__name__}")


def downlink_message(packet: bytes, tags: list[SimTag]) -> object:
    """What the simulated tags make of a downlink LoRa payload.

    Returns a simulation message (a tuple of them for a broadcast leave), or the raw bytes when the payload is not a MAC message the tags
    understand (it still occupies the air). Short-id addressed messages (re-slot, leave) are resolved to
    the tag's EUI through the tags' current assignments. Raises :class:`~xrloc_core.errors.FrameError`
    for a payload that fails the MAC CRC or layout.
    """
    msg = wire_mac.decode_mac(packet)
    if isinstance(msg, wire_mac.TimeSync):
        return sim_mac.TimeSync(msg.gateway_time_us * 1e-6)
    if isinstance(msg, wire_mac.SlotAssignment):
        return sim_mac.SlotAssign(msg.eui, msg.slot_offset, msg.period_slots, msg.epoch, msg.short_id)
    if isinstance(msg, wire_mac.JoinAccept):
        return sim_mac.JoinAccept(tuple(sim_mac.SlotAssign(e.eui, e.slot_offset, e.period_slots, msg.epoch, e.short_id)
                                        for e in msg.entries), msg.gateway_time_us * 1e-6)
    if isinstance(msg, wire_mac.JoinSlots):
        bits = 8 if msg.flags & wire_mac.JOIN_SLOTS_FLAG_8BIT else 16
        return sim_mac.JoinSlots(msg.polled, msg.open_slots, msg.slot_ms * 1e-3, bits, msg.gateway_time_us * 1e-6)
    by_short = {t.address: t for t in tags if t.assignment is not None}
    if isinstance(msg, wire_mac.Reslot):
        tag = by_short.get(msg.short_id)
        if tag is None:
            return bytes(packet)
        return sim_mac.SlotAssign(tag.spec.eui, msg.slot_offset, msg.period_slots, msg.effective, msg.short_id)
    if isinstance(msg, wire_mac.Leave):
        if msg.short_id == wire_mac.SHORT_ID_BROADCAST:
            return tuple(sim_mac.Release(t.spec.eui) for t in by_short.values())
        tag = by_short.get(msg.short_id)
        return sim_mac.Release(tag.spec.eui) if tag is not None else bytes(packet)
    return bytes(packet)
