"""Serial ports under supervision: one task per device, open -> read until lost -> back off -> reopen.

Layers, as in zigpy's radio libraries: :class:`PortSupervisor` owns a device's lifecycle;
:class:`ChannelProtocol` (the asyncio protocol) only timestamps bytes, hands them to the port's pure
*channel* (:class:`xrloc_core.wire.receive.ReceiverChannel` or ``GatewayChannel``: MIN decoder,
T-MIN transport, classification) and writes back what the channel asks for (the RESET that starts
each session, ACKs and NACKs); each item the channel yields (a receiver report, a gateway message)
goes to ``on_item``. A channel or handler exception is caught, counted and logged (first at WARNING,
then at DEBUG) and never escapes ``data_received``; the channel's own warnings (the first ignored
frame of each reason) are logged at WARNING once. Losing one port never stops another.

Opening runs off the event loop: pyserial's open is a blocking system call that a hung USB device can
hold for seconds or for ever, so :func:`open_serial` opens in a thread of its own, waits at most
:data:`OPEN_TIMEOUT_S` and closes the port should the thread still get it after giving up. Ports are
opened ``exclusive=True`` (an advisory ``flock``): a second xrloc, or any program that asks for the
lock, cannot take a receiver from the running daemon, nor the daemon one from it.
"""

from __future__ import annotations

import asyncio
import errno
import logging
import os
import random
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable, Protocol

import serial
import serial_asyncio

from .logs import LogOnce

log = logging.getLogger(__name__)

BACKOFF_BASE_S = 0.25
"""First retry delay after a loss: a USB re-enumeration takes a few hundred ms."""
BACKOFF_MAX_S = 30.0
"""Retry at least this often, so a replugged receiver is back within half a minute."""
BACKOFF_JITTER = 0.25
"""Relative jitter, so six receivers on one hub do not retry in lockstep."""
OPEN_TIMEOUT_S = 5.0
"""Opening a tty never legitimately takes seconds; a hung USB stack must not hang the supervisor."""
STABLE_AFTER_S = 2.0
"""A port that stayed open this long resets the back-off (it was a real session, not a flap)."""
WRITE_BUFFER_MAX_B = 4096
"""Bytes queued for a device that does not read (a plain-MIN firmware never reads ACKs, a stuck USB
endpoint): beyond this our control frames are dropped and counted rather than held without bound.
A port writes about 3 kB/s of ACKs at full load, so a reading device never gets near it."""
TIMER_FLOOR_S = 0.0002
"""A transport deadline already due is served this soon, never in a tight loop."""


class Channel(Protocol):
    """What a port's pure channel offers (``ReceiverChannel``, ``GatewayChannel``). Times in seconds."""

    def open(self, now: float) -> list[bytes]: ...
    def feed(self, data: bytes, now: float) -> tuple[list[Any], list[bytes]]: ...
    def tick(self, now: float) -> list[bytes]: ...
    def next_deadline(self) -> float | None: ...
    def take_warnings(self) -> list[str]: ...
    def status(self) -> dict[str, Any]: ...


@dataclass
class PortStats:
    """Counters of one port, shown in /v1/status and /metrics."""

    name: str
    device: str
    state: str = "closed"
    opens: int = 0
    losses: int = 0
    bytes: int = 0
    frames: int = 0
    """Items the channel delivered (reports, gateway messages)."""
    bytes_sent: int = 0
    frames_sent: int = 0
    """Control frames written (RESETs, ACKs, NACKs)."""
    write_dropped: int = 0
    """Control frames not written because the device stopped reading (:data:`WRITE_BUFFER_MAX_B`)."""
    decode_errors: int = 0
    handler_errors: int = 0
    last_error: str = ""
    retry_in_s: float = 0.0

    def as_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def backoff_delay(attempt: int, rng: random.Random) -> float:
    """min(base * 2**attempt, max) with +-:data:`BACKOFF_JITTER` relative jitter (seconds)."""
    d = min(BACKOFF_BASE_S * (2.0 ** min(attempt, 20)), BACKOFF_MAX_S)
    return d * (1.0 + BACKOFF_JITTER * (2.0 * rng.random() - 1.0))


class OpenStillHung(OSError):
    """The previous open of this device never returned (a hung USB device): not tried again yet."""


def serial_opener(device: str, baudrate: int) -> serial.SerialBase:
    """The blocking open (pyserial, exclusive lock; the input buffer is flushed on open)."""
    return serial.serial_for_url(device, baudrate=baudrate, exclusive=True)


class SerialOpen:
    """Opens serial devices in threads of their own, one at a time per device, with a timeout.

    A thread whose open outlives its timeout is abandoned: if it ever returns a port, the port is
    closed at once (so neither its descriptor nor its exclusive lock leaks). While it hangs, that
    device is not tried again (:class:`OpenStillHung`), so a dead USB device costs one thread, not
    one per retry. The default executor is not used: hung opens must not starve ``to_thread``.
    """

    def __init__(self, opener: Callable[[str, int], Any] = serial_opener, timeout_s: float = OPEN_TIMEOUT_S) -> None:
        self.opener = opener
        self.timeout_s = timeout_s
        self._hung: threading.Thread | None = None
        self.abandoned = 0
        """Opens that outlived their timeout."""
        self.closed_late = 0
        """Ports an abandoned open returned after all, closed at once."""

    async def __call__(self, device: str, baudrate: int) -> Any:
        if self._hung is not None and self._hung.is_alive():
            raise OpenStillHung(errno.EBUSY, f"the previous open has not returned for {self.timeout_s:g} s or more")
        loop = asyncio.get_running_loop()
        fut: asyncio.Future[Any] = loop.create_future()
        gave_up = threading.Event()

        def deliver(ok: Any, exc: BaseException | None) -> None:
            if fut.done() or gave_up.is_set():
                if ok is not None:
                    self._close_late(ok)
                return
            if exc is not None:
                fut.set_exception(exc)
            else:
                fut.set_result(ok)

        def work() -> None:
            ok, err = None, None
            try:
                ok = self.opener(device, baudrate)
            except BaseException as exc:  # noqa: BLE001 - handed to the loop
                err = exc
            if gave_up.is_set():
                if ok is not None:
                    self._close_late(ok)
                return
            try:
                loop.call_soon_threadsafe(deliver, ok, err)
            except RuntimeError:  # the loop is gone: nobody will use the port
                if ok is not None:
                    self._close_late(ok)

        t = threading.Thread(target=work, name=f"xrloc-open:{os.path.basename(device)}", daemon=True)
        t.start()
        try:
            return await asyncio.wait_for(asyncio.shield(fut), self.timeout_s)
        except BaseException:
            gave_up.set()
            if fut.done() and not fut.cancelled() and fut.exception() is None:
                self._close_late(fut.result())  # it arrived just as we gave up (cancelled)
            elif t.is_alive():
                self.abandoned += 1
                self._hung = t
            raise

    def _close_late(self, port: Any) -> None:
        self.closed_late += 1
        try:
            port.close()
        except Exception as exc:  # noqa: BLE001 - nothing else to do with a port nobody wants
            log.debug("closing an abandoned port failed: %s", exc)


class ChannelProtocol(asyncio.Protocol):
    """One port session: bytes to the channel, its items to ``on_item``, its frames to the device,
    and a timer for the channel's deadlines (delayed and periodic ACKs, NACK repeats)."""

    def __init__(self, stats: PortStats, channel: Channel, on_item: Callable[[Any, int], None],
                 warn: LogOnce) -> None:
        self.stats = stats
        self.channel = channel
        self.on_item = on_item
        self.warn = warn
        self._loop = asyncio.get_running_loop()
        self.lost: asyncio.Future[Exception | None] = self._loop.create_future()
        self.transport: asyncio.BaseTransport | None = None
        self._timer: asyncio.TimerHandle | None = None
        self._timer_at = 0.0

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport
        try:
            self._write(self.channel.open(self._loop.time()))
        except Exception as exc:
            self.stats.decode_errors += 1
            self.warn("open", "%s: channel failed to open a session: %s", self.stats.name, exc, exc_info=exc)
        self._arm()

    def data_received(self, data: bytes) -> None:
        read_ns = time.perf_counter_ns()
        st = self.stats
        st.bytes += len(data)
        ch = self.channel
        try:
            items, send = ch.feed(data, self._loop.time())
        except Exception as exc:  # a channel bug must not kill the port
            st.decode_errors += 1
            self.warn("decode", "%s: decoder failed on %d bytes: %s", st.name, len(data), exc, exc_info=exc)
            return
        if send:
            self._write(send)
        for item in items:
            st.frames += 1
            try:
                self.on_item(item, read_ns)
            except Exception as exc:
                st.handler_errors += 1
                self.warn("handler", "%s: frame handler failed: %s", st.name, exc, exc_info=exc)
        for text in ch.take_warnings():
            log.warning("%s", text)
        self._arm()

    def _write(self, frames: list[bytes]) -> None:
        tr = self.transport
        if not frames or tr is None or tr.is_closing():
            return
        st = self.stats
        if tr.get_write_buffer_size() > WRITE_BUFFER_MAX_B:  # type: ignore[attr-defined]
            st.write_dropped += len(frames)
            self.warn("write", "%s: the device does not read what we send; control frames are dropped "
                      "(counted in write_dropped)", st.name)
            return
        data = b"".join(frames)
        tr.write(data)  # type: ignore[attr-defined]
        st.frames_sent += len(frames)
        st.bytes_sent += len(data)

    def _arm(self) -> None:
        """Make sure the channel's next deadline has a timer (an earlier one replaces a later one)."""
        try:
            d = self.channel.next_deadline()
        except Exception as exc:
            self.warn("deadline", "%s: channel deadline failed: %s", self.stats.name, exc, exc_info=exc)
            return
        if d is None or self.lost.done():
            return
        when = max(d, self._loop.time() + TIMER_FLOOR_S)
        if self._timer is not None:
            if self._timer_at <= when:
                return
            self._timer.cancel()
        self._timer = self._loop.call_at(when, self._tick)
        self._timer_at = when

    def _tick(self) -> None:
        self._timer = None
        try:
            self._write(self.channel.tick(self._loop.time()))
        except Exception as exc:
            self.warn("tick", "%s: channel timer failed: %s", self.stats.name, exc, exc_info=exc)
        self._arm()

    def connection_lost(self, exc: Exception | None) -> None:
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        if not self.lost.done():
            self.lost.set_result(exc)


class PortSupervisor:
    """Keeps one serial device open, with ``channel`` speaking its protocol (its state restarts with
    every session, its counters run over all of them); every item it yields goes to ``on_item(item,
    read_ns)``. ``open_connection(protocol_factory)`` replaces the serial open (tests); ``opener``
    replaces the blocking open itself (tests of a hung device)."""

    def __init__(self, name: str, device: str, baudrate: int, channel: Channel,
                 on_item: Callable[[Any, int], None], *,
                 on_state: Callable[[str, str], None] | None = None, seed: int | None = None,
                 open_connection: Callable[..., Any] | None = None,
                 opener: Callable[[str, int], Any] | None = None, open_timeout_s: float = OPEN_TIMEOUT_S) -> None:
        self.stats = PortStats(name, device)
        self.channel = channel
        self._baudrate = baudrate
        self._on_item = on_item
        self._on_state = on_state
        self._rng = random.Random(seed)
        self._open_connection = open_connection
        self._serial_open = SerialOpen(opener or serial_opener, open_timeout_s)
        self._warn = LogOnce(log)
        self._transport: asyncio.BaseTransport | None = None

    @property
    def transport(self) -> asyncio.BaseTransport | None:
        """The open session's transport (``None`` while closed): where requests are written."""
        return self._transport

    def _set_state(self, state: str) -> None:
        if state != self.stats.state:
            self.stats.state = state
            if self._on_state is not None:
                self._on_state(self.stats.name, state)

    async def _open(self, protocol_factory: Callable[[], ChannelProtocol]):
        if self._open_connection is not None:
            return await self._open_connection(protocol_factory)
        port = await self._serial_open(self.stats.device, self._baudrate)
        return await serial_asyncio.connection_for_serial(asyncio.get_running_loop(), protocol_factory, port)

    def decoder_stats(self) -> dict[str, int]:
        """The MIN decoder's counters (e.g. ``crc_errors``) over every session of this port."""
        return dict(self.channel.status().get("decoder", {}))

    def status(self) -> dict[str, Any]:
        """Port state and counters, with the channel's: ``decoder``, ``transport``, ``ignored`` (by
        reason and MIN id) and, for a receiver, ``reports`` by kind."""
        out = self.stats.as_dict()
        out.update(self.channel.status())
        out["open_hung"] = self._serial_open.abandoned
        return out

    async def run(self) -> None:
        """Supervise forever (until cancelled)."""
        attempt = 0
        st = self.stats
        lost_at: float | None = None  # monotonic time the open port was lost, until it opens again
        try:
            while True:
                self._set_state("opening")
                proto: ChannelProtocol | None = None

                def factory() -> ChannelProtocol:
                    nonlocal proto
                    proto = ChannelProtocol(st, self.channel, self._on_item, self._warn)
                    return proto

                opened_at = 0.0
                try:
                    transport, _ = await asyncio.wait_for(self._open(factory), self._serial_open.timeout_s + 1.0)
                except asyncio.CancelledError:
                    raise
                except Exception as exc:  # device absent, in use, permission, timeout
                    why = describe_error(exc, self._serial_open.timeout_s)
                    st.last_error = f"open failed: {why}"
                    self._warn(f"open:{type(exc).__name__}", "%s: cannot open %s: %s", st.name, st.device, why)
                else:
                    assert proto is not None
                    self._transport = transport
                    st.opens += 1
                    st.last_error = ""
                    opened_at = time.monotonic()
                    self._set_state("open")
                    if lost_at is None:
                        log.info("%s: opened %s", st.name, st.device)
                    else:
                        self._warn("again", "%s: open again after %.1f s", st.name, opened_at - lost_at)
                    lost_at = None
                    try:
                        exc = await proto.lost
                    finally:
                        transport.close()
                        self._transport = None
                    st.losses += 1
                    lost_at = time.monotonic()
                    why = describe_error(exc) if exc else "closed by device"
                    st.last_error = f"lost: {why}"
                    self._warn("lost", "%s: %s lost (%s)", st.name, st.device, why)
                    if time.monotonic() - opened_at >= STABLE_AFTER_S:
                        attempt = 0
                delay = backoff_delay(attempt, self._rng)
                attempt += 1
                st.retry_in_s = round(delay, 3)
                self._set_state("backoff")
                await asyncio.sleep(delay)
        finally:
            if self._transport is not None:
                self._transport.close()
                self._transport = None
            self._set_state("closed")


def describe_error(exc: BaseException, timeout_s: float = OPEN_TIMEOUT_S) -> str:
    """A port error in one short phrase. pyserial repeats the device and the errno
    (``[Errno 2] could not open port X: [Errno 2] No such file or directory: 'X'``); the caller
    names the device, so this keeps ``[Errno 2] No such file or directory``."""
    if isinstance(exc, (asyncio.TimeoutError, TimeoutError)):
        return f"no answer in {timeout_s:g} s (a hung USB device?)"
    if isinstance(exc, OpenStillHung):
        return f"still hung: {exc.strerror}"
    text = str(exc)
    if "exclusively lock" in text:
        return "in use by another program (it holds the port's exclusive lock)"
    code = getattr(exc, "errno", None)
    if isinstance(code, int) and code > 0:
        return f"[Errno {code}] {os.strerror(code)}"
    return text or type(exc).__name__
