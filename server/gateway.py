"""The LoRa gateway client: owns the gateway's serial port and speaks its host protocol over MIN.

Layers, as in the other ports: :class:`server.ports.PortSupervisor` keeps the device open (open ->
run until lost -> back off ``min(base * 2**n, 30 s)`` with jitter -> reset after a stable session);
the pure :class:`xrloc_core.wire.receive.GatewayChannel` turns bytes into messages (plain or T-MIN
framing: transport frames are ACKed, a RESET starts every session, and anything that is no gateway
message is counted by reason); this module matches replies to requests by their 16-bit request id, keeps a model of the
gateway clock, applies the radio settings whenever the port (re)opens and hands received LoRa packets
to ``on_packet``.

Every await on the device has a timeout (:class:`GatewayTimeout`); while the port is closed every
request fails at once with :class:`GatewayUnavailable`, nothing waits for a reconnect.

Gateway clock: each TIME_QUERY gives a (host time, gateway time) pair by Cristian's method (the reply
stamp is taken to fall in the middle of the round trip). A least-squares line through the recent pairs
with the shortest round trips gives offset and rate (ppm) of the gateway versus the host, so
:meth:`GatewayClient.gateway_time_us` can say what the gateway clock reads now or at a host instant.

Half duplex: while the SX1272 transmits it hears nothing. The client books every transmission's air
time (:func:`xrloc_core.wire.airtime.lora_airtime_s`) on a timeline in gateway time and never puts two
on top of each other: ``TX_AT`` requests are moved after the last booked transmission, ``TX_NOW``
waits until the radio is free. The total deaf time is reported in :meth:`GatewayClient.status`.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections import deque
from dataclasses import dataclass
from typing import Any, Callable

from xrloc_core.errors import XrlocError
from xrloc_core.wire.airtime import lora_airtime_s
from xrloc_core.wire.gateway import (
    REQ_NONE,
    GatewayError,
    RadioAck,
    RadioSettings,
    RxPacket,
    SetRadio,
    TimeQuery,
    TimeReply,
    TxAt,
    TxNow,
    TxResult,
    TxStatus,
)
from xrloc_core.wire.receive import GatewayChannel

from .logs import LogOnce
from .ports import PortSupervisor
from .tasks import TaskSet

log = logging.getLogger(__name__)

REQUEST_TIMEOUT_S = 1.0
"""A gateway answers a request within a few ms over USB; a second means it is hung or gone."""
TX_TIMEOUT_MARGIN_S = 1.0
"""TX_RESULT comes after the transmission started; wait the scheduled delay plus this much."""
TIME_QUERY_PERIOD_S = 10.0
"""A 20 ppm host-versus-gateway rate drifts 200 us in 10 s; the line fit removes the rest."""
CLOCK_SAMPLES = 16
"""Time pairs kept for the clock fit: a few minutes of queries, short enough to follow crystal wander."""
CLOCK_BEST_FRACTION = 0.5
"""Only the pairs with the shortest round trips enter the fit: long ones carry scheduling delay."""
AIR_GAP_S = 2e-3
"""Idle time kept between two booked transmissions: the SX1272 needs ~1 ms from TX_DONE to the next TX."""
SESSION_QUERIES = 3
"""Time queries right after the port opens, so the clock model is usable at once."""


class GatewayUnavailable(XrlocError):
    """The gateway port is not open (or not configured yet); retry when :attr:`GatewayClient.ready`."""


class GatewayTimeout(XrlocError):
    """The gateway did not answer a request in time."""


class GatewayRejected(XrlocError):
    """The gateway answered with an ERROR (``code``) or refused the radio settings."""

    def __init__(self, message: str, code: int) -> None:
        self.code = code
        super().__init__(message)


@dataclass(frozen=True)
class ReceivedPacket:
    """A LoRa packet heard by the gateway: payload, gateway time of its end (us), RSSI, SNR, host time."""

    packet: bytes
    gateway_time_us: int
    rssi_dbm: float
    snr_db: float
    host_time_s: float


@dataclass
class GatewayCounters:
    tx: int = 0
    tx_failed: int = 0
    rx: int = 0
    errors: int = 0
    timeouts: int = 0
    busy: int = 0
    too_late: int = 0
    decode_errors: int = 0
    """Frames from the gateway that were no gateway message (the channel's ignored frames)."""
    unmatched: int = 0
    time_queries: int = 0
    radio_configs: int = 0
    air_s: float = 0.0
    """Total time on air of our transmissions: the gateway was deaf for that long."""

    def as_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


class GatewayClock:
    """Gateway clock versus the host clock, from (host s, gateway us) pairs. Pure, no I/O."""

    def __init__(self, samples: int = CLOCK_SAMPLES) -> None:
        self._pairs: deque[tuple[float, float, float]] = deque(maxlen=samples)  # host s, gw s, rtt s
        self.offset_s: float | None = None
        """Gateway time minus host time (s) at :attr:`ref_host_s`."""
        self.ref_host_s = 0.0
        self.rate_ppm = 0.0
        """How much faster the gateway clock runs than the host's, in ppm."""

    def add(self, sent_s: float, received_s: float, gateway_us: int) -> None:
        """One query sent at host ``sent_s``, answered at ``received_s`` with gateway ``gateway_us``."""
        rtt = max(received_s - sent_s, 0.0)
        self._pairs.append(((sent_s + received_s) / 2.0, gateway_us * 1e-6, rtt))
        self._fit()

    def reset(self) -> None:
        """Forget the model (the gateway may have rebooted and restarted its counter)."""
        self._pairs.clear()
        self.offset_s = None
        self.rate_ppm = 0.0

    @property
    def samples(self) -> int:
        return len(self._pairs)

    def _fit(self) -> None:
        pairs = sorted(self._pairs, key=lambda p: p[2])
        keep = pairs[:max(2, int(len(pairs) * CLOCK_BEST_FRACTION))] if len(pairs) > 2 else pairs
        h0 = keep[0][0]
        xs = [p[0] - h0 for p in keep]
        ys = [p[1] - p[0] for p in keep]  # offset gateway - host at each pair
        n = len(keep)
        mx, my = sum(xs) / n, sum(ys) / n
        sxx = sum((x - mx) ** 2 for x in xs)
        slope = 0.0
        if n >= 2 and sxx > 1.0:  # a rate needs a baseline; a second of spread is the least
            slope = sum((x - mx) * (y - my) for x, y in zip(xs, ys)) / sxx
        self.ref_host_s = h0 + mx
        self.offset_s = my
        self.rate_ppm = slope * 1e6

    def gateway_s(self, host_s: float) -> float | None:
        """Gateway time (s) at host time ``host_s``; ``None`` before the first pair."""
        if self.offset_s is None:
            return None
        return host_s + self.offset_s + self.rate_ppm * 1e-6 * (host_s - self.ref_host_s)

    def host_s(self, gateway_s: float) -> float | None:
        """Host time (s) at which the gateway clock reads ``gateway_s``."""
        if self.offset_s is None:
            return None
        b = 1.0 + self.rate_ppm * 1e-6
        return (gateway_s - self.offset_s + self.rate_ppm * 1e-6 * self.ref_host_s) / b


class AirTimeline:
    """Booked LoRa transmissions in gateway time (s), so that none overlaps another. Pure."""

    def __init__(self, gap_s: float = AIR_GAP_S) -> None:
        self.gap_s = gap_s
        self.busy_until_s = float("-inf")

    def book(self, start_s: float, airtime_s: float) -> float:
        """Earliest start at or after ``start_s`` that does not overlap what is booked; books it."""
        start = max(start_s, self.busy_until_s + self.gap_s)
        self.busy_until_s = start + airtime_s
        return start

    def free_at(self, t_s: float) -> bool:
        return t_s >= self.busy_until_s + self.gap_s

    def reset(self) -> None:
        self.busy_until_s = float("-inf")


def host_now_s() -> float:
    """The host clock the gateway model is kept against (monotonic, the pipeline's read clock)."""
    return time.perf_counter()


class GatewayClient:
    """Owner of the LoRa gateway serial port.

    ``on_packet(ReceivedPacket)`` is called for every received LoRa packet (set it before
    :meth:`start`, or later through the attribute); a failing callback is counted, never raised.
    ``open_connection`` replaces the serial open for tests (see :class:`server.ports.PortSupervisor`).
    """

    def __init__(self, port: str, *, baudrate: int = 115200, radio: RadioSettings | None = None,
                 on_packet: Callable[[ReceivedPacket], None] | None = None,
                 request_timeout_s: float = REQUEST_TIMEOUT_S,
                 time_query_period_s: float = TIME_QUERY_PERIOD_S, seed: int | None = None,
                 open_connection: Callable[..., Any] | None = None) -> None:
        self.port = port
        self.baudrate = baudrate
        self.radio = radio or RadioSettings()
        self.radio.validate()
        self.on_packet = on_packet
        self.request_timeout_s = request_timeout_s
        self.time_query_period_s = time_query_period_s
        self.counters = GatewayCounters()
        self.clock = GatewayClock()
        self.air = AirTimeline()
        self.channel = GatewayChannel("gateway")
        self._supervisor = PortSupervisor("gateway", port, baudrate, self.channel, self._message_received,
                                          on_state=self._state_changed, seed=seed, open_connection=open_connection)
        self._tasks = TaskSet("gateway")
        self._pending: dict[int, asyncio.Future[Any]] = {}
        self._next_req = 0
        self._ready = asyncio.Event()
        self._warn = LogOnce(log)
        self._session = 0
        self._started = False
        self.last_error = ""

    # -- lifecycle ------------------------------------------------------------------------------

    async def start(self) -> None:
        """Start supervising the port; returns at once (see :meth:`wait_ready`). Idempotent."""
        if self._started:
            return
        self._started = True
        self._tasks.spawn("port", self._supervisor.run())
        self._tasks.spawn("clock", self._clock_loop())

    async def stop(self) -> None:
        """Close the port and fail every request in flight. Idempotent."""
        if not self._started:
            return
        self._started = False
        await self._tasks.close()
        self._fail_pending(GatewayUnavailable("gateway client stopped"))
        self._ready.clear()

    @property
    def supervisor(self) -> PortSupervisor:
        """The port's supervisor (its counters are exported like the receivers')."""
        return self._supervisor

    @property
    def ready(self) -> bool:
        """Port open, radio configured and gateway clock known."""
        return self._ready.is_set()

    async def wait_ready(self, timeout_s: float) -> bool:
        try:
            await asyncio.wait_for(self._ready.wait(), timeout_s)
        except asyncio.TimeoutError:
            return False
        return True

    # -- requests -------------------------------------------------------------------------------

    def airtime_s(self, n_bytes: int) -> float:
        """Time on air of an ``n_bytes`` LoRa packet with the configured radio settings."""
        r = self.radio
        return lora_airtime_s(n_bytes, r.sf, r.bw_hz, r.cr, preamble=r.preamble, crc=r.crc,
                              explicit_header=r.explicit_header, ldro=r.ldro_on())

    def earliest_start_us(self, at_us: int, n_bytes: int) -> int:
        """When a transmission of ``n_bytes`` asked for ``at_us`` would start, given what is booked.

        Call it right before :meth:`transmit` (no await in between) to put the start time into the
        packet itself, as a time sync must.
        """
        start = max(at_us * 1e-6, self.air.busy_until_s + self.air.gap_s)
        return int(math.ceil(start * 1e6))

    def gateway_time_us(self, host_s: float | None = None) -> int | None:
        """What the gateway clock reads (us) now or at host time ``host_s``; ``None`` if unknown."""
        g = self.clock.gateway_s(host_now_s() if host_s is None else host_s)
        return None if g is None else int(round(g * 1e6))

    async def transmit(self, packet: bytes, *, at_us: int | None = None) -> TxResult:
        """Send one LoRa packet now, or when the gateway clock reads ``at_us``.

        A timed transmission is moved later if it would overlap one already booked; the
        :class:`TxResult` says when it actually started (``t_us``) or why it did not (``status``).
        Raises :class:`GatewayUnavailable`, :class:`GatewayTimeout` or ``ValueError`` (bad packet).
        """
        if not self.ready:
            raise GatewayUnavailable(f"gateway {self.port} is not ready ({self._supervisor.stats.state})")
        air = self.airtime_s(len(packet))
        if at_us is None:
            # Wait until nothing booked is on the air or still to come: "now" must not run into a
            # timed transmission booked a little ahead (a sync).
            while (now := self.gateway_time_us()) is not None and not self.air.free_at(now * 1e-6):
                await asyncio.sleep(self.air.busy_until_s + self.air.gap_s - now * 1e-6)
            if now is not None:
                self.air.book(now * 1e-6, air)
            req = self._new_req()
            msg: TxNow | TxAt = TxNow(req, bytes(packet))
            wait = air + TX_TIMEOUT_MARGIN_S
        else:
            start_us = self.earliest_start_us(at_us, len(packet))
            start_s = self.air.book(start_us * 1e-6, air)
            req = self._new_req()
            msg = TxAt(req, start_us, bytes(packet))
            now = self.gateway_time_us() or at_us
            wait = max(start_s - now * 1e-6, 0.0) + air + TX_TIMEOUT_MARGIN_S
        res = await self._request(req, msg, wait)
        if not isinstance(res, TxResult):
            raise GatewayRejected(f"gateway answered a transmission with {type(res).__name__}", 0)
        if res.status == TxStatus.SENT:
            self.counters.tx += 1
            self.counters.air_s += air
        else:
            self.counters.tx_failed += 1
            if res.status == TxStatus.BUSY:
                self.counters.busy += 1
            elif res.status == TxStatus.TOO_LATE:
                self.counters.too_late += 1
        return res

    async def query_time(self) -> int:
        """One TIME_QUERY; feeds the clock model and returns the gateway time (us) of the reply."""
        req = self._new_req()
        sent = host_now_s()
        res = await self._request(req, TimeQuery(req), self.request_timeout_s)
        received = host_now_s()
        if not isinstance(res, TimeReply):
            raise GatewayRejected(f"gateway answered a time query with {type(res).__name__}", 0)
        self.counters.time_queries += 1
        self.clock.add(sent, received, res.t_us)
        return res.t_us

    async def configure_radio(self, settings: RadioSettings | None = None) -> None:
        """Apply modem settings (the configured ones by default); raises if the gateway refuses."""
        s = settings or self.radio
        s.validate()
        req = self._new_req()
        res = await self._request(req, SetRadio(req, s), self.request_timeout_s)
        if not isinstance(res, RadioAck) or res.status != 0:
            code = getattr(res, "status", getattr(res, "code", 0))
            raise GatewayRejected(f"gateway refused the radio settings (code {code})", code)
        self.radio = s
        self.counters.radio_configs += 1

    def status(self) -> dict[str, Any]:
        """Port state, counters, clock model and air use, for /v1/status."""
        self.counters.decode_errors = self.channel.ignored.total
        return {
            "port": self._supervisor.status(),
            "ready": self.ready,
            "counters": self.counters.as_dict(),
            "clock": {"known": self.clock.offset_s is not None, "samples": self.clock.samples,
                      "rate_ppm": round(self.clock.rate_ppm, 3)},
            "radio": {"freq_hz": self.radio.freq_hz, "sf": self.radio.sf, "bw_hz": self.radio.bw_hz,
                      "cr": self.radio.cr, "tx_power_dbm": self.radio.tx_power_dbm},
            "last_error": self.last_error,
        }

    # -- internals ------------------------------------------------------------------------------

    def _new_req(self) -> int:
        # REQ_NONE marks unsolicited messages; ids in flight are skipped so a wrap cannot alias.
        for _ in range(0x10000):
            self._next_req = (self._next_req + 1) % REQ_NONE
            if self._next_req not in self._pending:
                return self._next_req
        raise GatewayUnavailable("65535 gateway requests in flight")

    async def _request(self, req: int, msg: Any, timeout_s: float) -> Any:
        transport = self._supervisor.transport
        if transport is None:
            raise GatewayUnavailable(f"gateway {self.port} is not open")
        fut: asyncio.Future[Any] = asyncio.get_running_loop().create_future()
        self._pending[req] = fut
        try:
            transport.write(msg.frame())  # type: ignore[attr-defined]
            return await asyncio.wait_for(fut, timeout_s)
        except asyncio.TimeoutError:
            self.counters.timeouts += 1
            raise GatewayTimeout(f"gateway {self.port} did not answer {type(msg).__name__} "
                                 f"within {timeout_s:.2f} s") from None
        finally:
            self._pending.pop(req, None)

    def _state_changed(self, _name: str, state: str) -> None:
        if state == "open":
            self._session += 1
            self._tasks.spawn(f"session-{self._session}", self._session_setup(self._session))
        else:
            self._ready.clear()
            self._fail_pending(GatewayUnavailable(f"gateway {self.port} {state}"))

    def _fail_pending(self, exc: Exception) -> None:
        for fut in self._pending.values():
            if not fut.done():
                fut.set_exception(exc)
        self._pending.clear()

    async def _session_setup(self, session: int) -> None:
        """Configure the radio and learn the clock; on failure drop the port so it is reopened."""
        self.clock.reset()  # a reopened gateway may have rebooted: its counter restarted
        self.air.reset()
        try:
            await self.configure_radio()
            for _ in range(SESSION_QUERIES):
                await self.query_time()
        except XrlocError as exc:
            self.last_error = f"setup failed: {exc}"
            self._warn("setup", "gateway %s: setup failed: %s", self.port, exc)
            transport = self._supervisor.transport
            if session == self._session and transport is not None:
                transport.close()  # the supervisor backs off and reopens
            return
        if session == self._session:
            self._ready.set()
            log.info("gateway %s ready (rate %+.2f ppm vs host)", self.port, self.clock.rate_ppm)

    async def _clock_loop(self) -> None:
        while True:
            await asyncio.sleep(self.time_query_period_s)
            if not self.ready:
                continue
            try:
                await self.query_time()
            except XrlocError as exc:
                self.last_error = f"time query: {exc}"
                self._warn("time", "gateway %s: time query failed: %s", self.port, exc)

    def _message_received(self, msg: Any, read_ns: int) -> None:
        """A decoded gateway message (the channel counted and skipped everything else)."""
        if isinstance(msg, RxPacket):
            self.counters.rx += 1
            if self.on_packet is not None:
                pkt = ReceivedPacket(msg.packet, msg.t_us, msg.rssi_dbm, msg.snr_db, read_ns * 1e-9)
                try:
                    self.on_packet(pkt)
                except Exception as exc:  # the MAC's bug must not take the port down
                    self.counters.errors += 1
                    self._warn("on_packet", "gateway %s: packet handler failed: %s", self.port, exc,
                               exc_info=exc)
            return
        req = getattr(msg, "req", REQ_NONE)
        if isinstance(msg, GatewayError):
            self.counters.errors += 1
            self.last_error = f"gateway error {msg.code}: {msg.text}"
            self._warn(f"error:{msg.code}", "gateway %s: error %d: %s", self.port, msg.code, msg.text)
            fut = self._pending.get(req)
            if fut is not None and not fut.done():
                fut.set_exception(GatewayRejected(f"gateway error {msg.code}: {msg.text}", msg.code))
            return
        fut = self._pending.get(req)
        if fut is None or fut.done():
            self.counters.unmatched += 1  # a reply after its request timed out
            return
        fut.set_result(msg)
