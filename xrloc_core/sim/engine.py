"""The room simulation: an event-driven engine stepping in simulated time.

:class:`RoomSimulation` owns the tags, the UWB channel and six receivers on one shared clock, and a
half-duplex LoRa gateway. Events (blinks, LoRa packets, collision checks) sit in a heap ordered by
true time; :meth:`RoomSimulation.run_until` processes them up to a given time and returns what the
hardware would have emitted by then, in time order:

* :class:`ReceiverOutput`: one receiver's raw report of one blink (after its USB latency),
* :class:`UplinkOutput`: a LoRa packet the gateway received (a join request),
* :class:`TxDoneOutput`: the gateway finished transmitting a downlink,
* :class:`BlinkTruth`: the ground truth of every blink, received or not.

The emulator calls ``run_until(loop time)`` in real time; tests call it with minutes at once.
Whoever controls the gateway calls :meth:`RoomSimulation.gateway_transmit`.

Collisions at the receivers: two blinks collide when their air times overlap. The rule is "both
lost" unless ``capture_db`` is set, in which case a receiver keeps the blink whose level exceeds every
other overlapping blink's by at least ``capture_db`` (a DW1000 keeps its preamble lock on a much
stronger frame). The gateway hears nothing while it transmits; overlapping uplinks are both lost; every
LoRa packet is also lost with probability ``lora_loss_prob`` on each link.
"""

from __future__ import annotations

import dataclasses
import heapq
import itertools
import math
from dataclasses import dataclass, field
from typing import Callable, NamedTuple

import numpy as np

from ..geometry import Setup
from ..model import HardwareBias
from ..wire.airtime import BLINK_FRAME_B, lora_airtime_s, uwb_frame_s
from .channel import ChannelModel
from .clock import TAG_DRIFT_PPM_PER_SQRT_S, TAG_PPM_MAX, Crystal, tag_crystal
from .messages import JoinAccept, JoinRequest, JoinSlots, Message, TimeSync, default_size
from .physics import BlinkObservation, BlinkPhysics, PathCursor, ReferencePhysics
from .receiver import RawReport
from .tag import JOIN_BACKOFF_MAX_S, JOIN_INTERVAL_S, SYNC_TIMEOUT_S, SimTag, TagSpec

BLINK_AIRTIME_S = uwb_frame_s(BLINK_FRAME_B, data_rate_bps=6_800_000, preamble=128, prf_mhz=64)
"""The paper's radio settings: a 12-byte blink at 6.8 Mb/s, 128-symbol preamble, 64 MHz PRF (0.17 ms)."""

RX_PROCESSING_S = 340e-6
"""Paper, section 4.1: register read-out after the frame ends, before the report leaves on USB."""

USB_LATENCY_S = (0.1e-3, 0.5e-3)
"""USB CDC full-speed latency range (1 ms frames, host polling): uniform jitter per report."""

LORA_TURNAROUND_S = 1e-3
"""SX1272 TX-to-TX gap the gateway firmware leaves between queued downlinks."""

GATEWAY_RSSI_1M_DBM = -25.0
"""LoRa RSSI at 1 m: 14 dBm transmit power, ~39 dB free-space loss at 868 MHz plus antenna losses."""

LORA_NOISE_FLOOR_DBM = -117.0
"""-174 dBm/Hz + 10 log10(125 kHz) + 6 dB noise figure."""

SNR_MAX_DB = 10.0
"""The SX1272's packet SNR estimate saturates around +10 dB for strong signals."""


@dataclass(frozen=True)
class RoomConfig:
    """Everything that defines a simulated room (times in s, clocks in ppm).

    ``bias`` is the receivers' hardware bias (``None``: ideal); ``mac`` makes tags join and follow slots;
    ``rx_clock_start_s`` is the receivers' clock reading at true time 0 (start it just before
    ``DW_STAMP_WRAP_S`` to test the 40-bit wrap) and ``rx_ppm`` their common OCXO error.
    ``lora_airtime`` maps a payload length (bytes) to LoRa time on air (default SF7, 125 kHz, 4/5); ``sizer`` gives a message's
    payload length. ``reports`` off keeps only the ground truth (fast MAC statistics); ``full_reports``
    adds the CIR excerpt that the full diagnostic report carries.
    """

    setup: Setup
    tags: tuple[TagSpec, ...]
    bias: HardwareBias | None = None
    channel: ChannelModel = field(default_factory=ChannelModel)
    mac: bool = False
    blink_airtime_s: float = BLINK_AIRTIME_S
    capture_db: float | None = None
    tag_ppm_max: float = TAG_PPM_MAX
    tag_drift_ppm_per_sqrt_s: float = TAG_DRIFT_PPM_PER_SQRT_S
    gateway_ppm_max: float = TAG_PPM_MAX
    rx_clock_start_s: float = 0.0
    rx_ppm: float = 0.01
    lora_airtime: Callable[[int], float] = lora_airtime_s
    lora_loss_prob: float = 0.0
    sizer: Callable[[Message], int] = default_size
    sync_timeout_s: float = SYNC_TIMEOUT_S
    join_interval_s: float = JOIN_INTERVAL_S
    join_backoff_max_s: float = JOIN_BACKOFF_MAX_S
    address_bits: int = 8
    usb_latency_s: tuple[float, float] = USB_LATENCY_S
    reports: bool = True
    full_reports: bool = False

    def __post_init__(self) -> None:
        if not self.tags:
            raise ValueError("a room needs at least one tag")
        if self.address_bits not in (8, 16):
            raise ValueError("address_bits must be 8 (13-byte reports) or 16 (extended reports)")
        mask = (1 << self.address_bits) - 1
        if len({t.eui & mask for t in self.tags}) != len(self.tags):
            what = "low byte" if self.address_bits == 8 else "low 16 bits"
            raise ValueError(f"tag EUIs must differ in their {what} (the receivers report only that)")
        if self.bias is not None and self.bias.n != self.setup.array.n:
            raise ValueError(f"bias has {self.bias.n} receivers, the array {self.setup.array.n}")
        if not 0 < self.blink_airtime_s < 1e-2:
            raise ValueError("blink_airtime_s must be a positive number of seconds below 10 ms")
        if not 0 <= self.lora_loss_prob <= 1:
            raise ValueError("lora_loss_prob must be a probability")


class ReceiverOutput(NamedTuple):
    """Receiver ``report.receiver`` emits ``report`` at true time ``t``."""

    t: float
    report: RawReport


@dataclass(frozen=True)
class UplinkOutput:
    """The gateway received ``message`` (``size_bytes`` long) at true time ``t``, its clock reading
    ``gateway_time_s``, with ``rssi_dbm`` and ``snr_db``."""

    t: float
    message: Message
    size_bytes: int
    rssi_dbm: float
    snr_db: float
    gateway_time_s: float


@dataclass(frozen=True)
class TxDoneOutput:
    """The gateway finished sending ``message`` at true time ``t`` (its clock: ``gateway_time_s``);
    ``started_gateway_s`` is its clock when the packet went on air."""

    t: float
    message: Message
    gateway_time_s: float
    started_gateway_s: float


@dataclass(frozen=True, eq=False)
class BlinkTruth:
    """Ground truth of one blink. ``t`` is the true transmit time (s), ``position`` (3,) metres,
    ``received`` (N,) bool per receiver, ``collided`` whether another blink overlapped it, ``slot`` the
    MAC slot it was sent in (``None``: unscheduled), ``rx_time_s`` the arrival at receiver 0 on the
    receivers' clock (s, before the 40-bit wrap), ``address`` the address byte the blink carried."""

    t: float
    tag: str
    eui: int
    seq: int
    position: np.ndarray
    received: np.ndarray
    collided: bool
    slot: int | None
    rx_time_s: float
    address: int = 0

    def to_json(self) -> dict:
        return {"t": self.t, "tag": self.tag, "eui": f"{self.eui:016x}", "address": self.address, "seq": self.seq,
                "x": float(self.position[0]), "y": float(self.position[1]), "z": float(self.position[2]),
                "received": [bool(r) for r in self.received], "collided": self.collided,
                "slot": self.slot, "rx_time_s": self.rx_time_s}


Output = ReceiverOutput | UplinkOutput | TxDoneOutput | BlinkTruth


@dataclass(eq=False)
class _Blink:
    tag: int
    seq: int
    start: float
    end: float
    position: np.ndarray
    obs: BlinkObservation | None
    levels: list
    slot: int | None


@dataclass(eq=False)
class _Uplink:
    tag: int
    message: Message
    size: int
    start: float
    end: float


# Event kinds; events at equal times run in the order they were scheduled.
_BLINK, _JOIN, _GW_TX, _DOWNLINK_END, _UPLINK_END, _BLINK_END, _JOIN_SLOT = range(7)


@dataclass
class Counters:
    """Totals since the start. Success is per blink: received by at least one receiver."""

    blinks: int = 0
    collided: int = 0
    received: int = 0
    uplinks_sent: int = 0
    uplinks_received: int = 0
    downlinks_sent: int = 0
    downlinks_lost: int = 0


PHYSICS = ("scalar", "reference")


class RoomSimulation:
    """The event engine. ``seed`` makes every run reproducible; times are true seconds from 0.

    ``physics`` chooses the implementation of a blink's physics (:mod:`.physics`): ``"scalar"``
    (the default, on Python floats) or ``"reference"`` (the numpy functions of :mod:`.channel` and
    :mod:`.receiver`); both give the same outputs for the same seed.
    """

    def __init__(self, config: RoomConfig, seed: int | None = None, *, physics: str = "scalar") -> None:
        if physics not in PHYSICS:
            raise ValueError(f"physics must be one of {PHYSICS}, got {physics!r}")
        self.config = config
        self._physics = (BlinkPhysics if physics == "scalar" else ReferencePhysics)(config)
        self._rx_rate = 1.0 + config.rx_ppm * 1e-6
        self.now = 0.0
        ss = np.random.SeedSequence(seed)
        r_chan, r_rx, r_lora, r_gw = (np.random.default_rng(s) for s in ss.spawn(4))
        self._rng_chan, self._rng_rx, self._rng_lora = r_chan, r_rx, r_lora
        self.rx_clock = Crystal(config.rx_ppm, offset_s=config.rx_clock_start_s)
        self.gateway_clock = tag_crystal(r_gw, ppm_max=config.gateway_ppm_max,
                                         drift_ppm_per_sqrt_s=config.tag_drift_ppm_per_sqrt_s)
        self.tags: list[SimTag] = []
        for spec, s in zip(config.tags, ss.spawn(len(config.tags))):
            rng = np.random.default_rng(s)
            clock = tag_crystal(rng, ppm_max=config.tag_ppm_max,
                                drift_ppm_per_sqrt_s=config.tag_drift_ppm_per_sqrt_s)
            if spec.ppm is not None:
                clock = Crystal(spec.ppm, drift_ppm_per_sqrt_s=config.tag_drift_ppm_per_sqrt_s,
                                offset_s=clock.offset_s, rng=np.random.default_rng(rng.integers(1 << 63)))
            self.tags.append(SimTag(spec, clock, rng, mac=config.mac, blink_airtime_s=config.blink_airtime_s,
                                    sync_timeout_s=config.sync_timeout_s, join_interval_s=config.join_interval_s,
                                    join_backoff_max_s=config.join_backoff_max_s,
                                    address_bits=config.address_bits))
        self._cursors = [PathCursor(t.spec.path) for t in self.tags]
        self.lora_airtime = config.lora_airtime   # replaced when the host changes the LoRa settings
        self.counters = Counters()
        self._events: list[tuple[float, int, int, object]] = []
        self._order = itertools.count()
        self._outputs: list[tuple[float, int, Output]] = []
        self._recent: list[_Blink] = []
        self._uplinks: list[_Uplink] = []
        self._gw_tx: list[tuple[float, float]] = []  # (start, end) of recent gateway transmissions
        self._gw_booked: list[tuple[float, float]] = []  # (start, end) of queued and ongoing downlinks
        for i, tag in enumerate(self.tags):
            t, slot = tag.next_blink(0.0)
            self._push(t, _BLINK, (i, tag.generation, slot))
            j = tag.next_join(0.0)
            if j is not None:
                self._push(j, _JOIN, i)

    # -- public API -----------------------------------------------------------------------------------

    def run_until(self, t: float) -> list[Output]:
        """Advance to true time ``t`` (s) and return the outputs due by then, in time order."""
        while self._events and self._events[0][0] <= t:
            when, _, kind, arg = heapq.heappop(self._events)
            self.now = when
            self._dispatch(kind, arg)
        self.now = max(self.now, t)
        out = []
        while self._outputs and self._outputs[0][0] <= t:
            out.append(heapq.heappop(self._outputs)[2])
        return out

    def gateway_transmit(self, message: Message, size_bytes: int | None = None,
                         at_gateway_s: float | None = None) -> tuple[str, float]:
        """Queue a downlink from the gateway: as soon as the radio is free, or when the gateway clock
        reads ``at_gateway_s``. Returns ``("sent", true start time)``, or ``("too_late", nan)`` for a time
        already past, or ``("busy", nan)`` if it would overlap a queued transmission.

        A ``TimeSync`` without a time is stamped with the gateway's clock when it goes on air. A tuple of
        messages is one packet that means several things (a broadcast); anything else (raw bytes) takes
        air time and is ignored by the tags.
        """
        size = self.config.sizer(message) if size_bytes is None else int(size_bytes)
        air = self.lora_airtime(size)
        gap = LORA_TURNAROUND_S
        self._gw_booked = [b for b in self._gw_booked if b[1] > self.now]
        if at_gateway_s is None:
            start = self.now
            for s0, e0 in sorted(self._gw_booked):  # the first free stretch long enough
                if start + air + gap <= s0:
                    break
                start = max(start, e0 + gap)
        else:
            start = self.gateway_clock.true(max(at_gateway_s, self.gateway_clock.offset_s))
            if start < self.now - LORA_TURNAROUND_S:
                return "too_late", math.nan
            start = max(start, self.now)
            if any(start < e0 + gap and s0 < start + air + gap for s0, e0 in self._gw_booked):
                return "busy", math.nan
        self._gw_booked.append((start, start + air))
        self._push(start, _GW_TX, (message, size))
        return "sent", start

    def gateway_busy_until(self) -> float:
        """True time at which the gateway's queued and ongoing downlinks end (``now`` or earlier: idle)."""
        return max((e for _, e in self._gw_booked), default=-math.inf)

    @property
    def pending_outputs(self) -> int:
        return len(self._outputs)

    def gateway_time(self, t: float | None = None) -> float:
        """The gateway's clock (s) at true time ``t`` (default: now)."""
        return self.gateway_clock.local(self.now if t is None else t)

    # -- internals ------------------------------------------------------------------------------------

    def _push(self, t: float, kind: int, arg: object) -> None:
        heapq.heappush(self._events, (t, next(self._order), kind, arg))

    def _emit(self, t: float, out: Output) -> None:
        heapq.heappush(self._outputs, (t, next(self._order), out))

    def _dispatch(self, kind: int, arg) -> None:
        if kind == _BLINK:
            self._blink(*arg)
        elif kind == _BLINK_END:
            self._blink_end(arg)
        elif kind == _JOIN:
            self._join(arg)
        elif kind == _GW_TX:
            self._gw_tx_start(*arg)
        elif kind == _DOWNLINK_END:
            self._downlink_end(*arg)
        elif kind == _UPLINK_END:
            self._uplink_end(arg)
        elif kind == _JOIN_SLOT:
            self._join_slot(arg)

    def _blink(self, i: int, generation: int, slot: int | None) -> None:
        tag = self.tags[i]
        if generation != tag.generation:
            return  # superseded by a new schedule
        t = self.now
        x, y = self._cursors[i].position(t)
        ph = self._physics
        if self.config.reports:
            obs = ph.observe(x, y, self._rng_chan)
            levels = obs.rx_level_dbm
        else:
            obs = None  # truth only: the collision rule needs nothing but the received levels
            levels = ph.levels(x, y)
        b = _Blink(i, tag.blinked(), t, t + self.config.blink_airtime_s, ph.position(x, y), obs, levels, slot)
        self._recent.append(b)
        self._push(b.end, _BLINK_END, b)
        self._schedule_blink(i, t)

    def _schedule_blink(self, i: int, t: float) -> None:
        tag = self.tags[i]
        t_next, slot = tag.next_blink(t)
        self._push(t_next, _BLINK, (i, tag.generation, slot))

    def _blink_end(self, b: _Blink) -> None:
        cfg = self.config
        horizon = self.now - 2 * cfg.blink_airtime_s
        self._recent = [r for r in self._recent if r.end > horizon]
        others = [r for r in self._recent if r is not b and r.start < b.end and r.end > b.start]
        n = cfg.setup.array.n
        received = [True] * n if b.obs is None else [not m for m in b.obs.missed]
        if others:
            if cfg.capture_db is None:
                received = [False] * n
            else:
                cap = cfg.capture_db
                received = [ok and b.levels[r] >= max(o.levels[r] for o in others) + cap
                            for r, ok in enumerate(received)]
        tag = self.tags[b.tag]
        c = self.counters
        c.blinks += 1
        c.collided += bool(others)
        heard = any(received)
        c.received += heard
        if b.obs is None:
            rx0 = self.rx_clock.local(b.start)
            self._emit(b.end, BlinkTruth(b.start, tag.spec.name, tag.spec.eui, b.seq, b.position,
                                         np.array(received), bool(others), b.slot, rx0, tag.address))
            return
        # One shared OCXO: its rate is constant over a blink, so one reading serves all six receivers.
        offset_ppm = tag.clock.ppm_at(b.start) - cfg.rx_ppm
        got = [r for r, ok in enumerate(received) if ok]
        outs, rx0 = self._physics.receive(b.obs, b.start, got, self.rx_clock.local(b.start), self._rx_rate,
                                          offset_ppm, tag.address, b.seq, self._rng_rx, cfg.usb_latency_s,
                                          RX_PROCESSING_S)
        for t, rep in outs:
            self._emit(t, ReceiverOutput(t, rep))
        self._emit(b.end, BlinkTruth(b.start, tag.spec.name, tag.spec.eui, b.seq, b.position, np.array(received),
                                     bool(others), b.slot, rx0, tag.address))

    def _join(self, i: int) -> None:
        tag = self.tags[i]
        nxt = tag.next_join(self.now)
        if nxt is None:
            return
        self._push(nxt, _JOIN, i)
        if not tag.asks_unsolicited(self.now):
            return
        tag.unanswered += 1
        self._send_join(i)

    def _join_slot(self, i: int) -> None:
        """A join request in the slot a join round gave the tag."""
        if self.tags[i].wants_join(self.now):
            self._send_join(i)

    def _send_join(self, i: int) -> None:
        tag = self.tags[i]
        msg = JoinRequest(tag.spec.eui, tag.spec.rate_hz)
        size = self.config.sizer(msg)
        air = self.lora_airtime(size)
        u = _Uplink(i, msg, size, self.now, self.now + air)
        tag.lora_busy_until = u.end
        self._uplinks.append(u)
        self.counters.uplinks_sent += 1
        self._push(u.end, _UPLINK_END, u)

    def _uplink_end(self, u: _Uplink) -> None:
        horizon = self.now - 10.0
        self._uplinks = [x for x in self._uplinks if x.end > horizon]
        self._gw_tx = [x for x in self._gw_tx if x[1] > horizon]
        clash = any(x is not u and x.start < u.end and x.end > u.start for x in self._uplinks)
        deaf = any(s < u.end and e > u.start for s, e in self._gw_tx)
        lost = self._rng_lora.random() < self.config.lora_loss_prob
        if clash or deaf or lost:
            return
        tag = self.tags[u.tag]
        pos = tag.position(self.now)
        d = float(np.hypot(pos[0] - self.config.setup.array.antennas[:, 0].mean(),
                           pos[1] - self.config.setup.array.antennas[:, 1].mean()))
        rssi = GATEWAY_RSSI_1M_DBM - 20 * math.log10(max(d, 0.1)) + float(self._rng_lora.normal(0, 2.0))
        snr = min(rssi - LORA_NOISE_FLOOR_DBM, SNR_MAX_DB) + float(self._rng_lora.normal(0, 0.5))
        self.counters.uplinks_received += 1
        self._emit(self.now, UplinkOutput(self.now, u.message, u.size, round(rssi, 1), round(snr, 2),
                                          self.gateway_time()))

    def _gw_tx_start(self, message: Message, size: int) -> None:
        air = self.lora_airtime(size)
        started = self.gateway_time()
        if isinstance(message, (TimeSync, JoinAccept, JoinSlots)) and message.gateway_time_s is None:
            message = dataclasses.replace(message, gateway_time_s=started)
        self._gw_tx.append((self.now, self.now + air))
        self.counters.downlinks_sent += 1
        self._push(self.now + air, _DOWNLINK_END, (message, air, started))

    def _downlink_end(self, message: Message, air: float, started: float) -> None:
        start = self.now - air
        parts = message if isinstance(message, tuple) else (message,)
        for i, tag in enumerate(self.tags):
            if tag.lora_busy_until > start or self._rng_lora.random() < self.config.lora_loss_prob:
                self.counters.downlinks_lost += 1
                continue
            changed = [tag.message_received(m, self.now, air) for m in parts]
            if any(changed):
                self._schedule_blink(i, self.now)
            if tag.solicited is not None:
                self._push(max(tag.solicited, self.now), _JOIN_SLOT, i)
                tag.solicited = None
        self._emit(self.now, TxDoneOutput(self.now, message, self.gateway_time(), started))
