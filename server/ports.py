"""Serial ports under supervision: one task per device, open -> read until lost -> back off -> reopen.

The asyncio :class:`FrameProtocol` only timestamps the bytes, hands them to the pure decoder
(``feed(bytes) -> frames``) and dispatches each frame; a decoder exception or a failing handler is
caught, counted and logged (first at WARNING, then at DEBUG) and never escapes ``data_received``.
Losing one port never stops another; the pipeline just sees fewer reports.
"""

from __future__ import annotations

import asyncio
import logging
import os
import random
import time
from dataclasses import dataclass
from typing import Any, Callable, Protocol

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


class Decoder(Protocol):
    def feed(self, data: bytes) -> list[Any]: ...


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


class FrameProtocol(asyncio.Protocol):
    """Buffers nothing itself: the decoder keeps partial frames between calls."""

    def __init__(self, stats: PortStats, decoder: Decoder, on_frame: Callable[[Any, int], None],
                 warn: LogOnce) -> None:
        self.stats = stats
        self.decoder = decoder
        self.on_frame = on_frame
        self.warn = warn
        self.lost: asyncio.Future[Exception | None] = asyncio.get_running_loop().create_future()
        self.transport: asyncio.BaseTransport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport

    def data_received(self, data: bytes) -> None:
        read_ns = time.perf_counter_ns()
        st = self.stats
        st.bytes += len(data)
        try:
            frames = self.decoder.feed(data)
        except Exception as exc:  # a decoder bug must not kill the port
            st.decode_errors += 1
            self.warn("decode", "%s: decoder failed on %d bytes: %s", st.name, len(data), exc, exc_info=exc)
            return
        for frame in frames:
            st.frames += 1
            try:
                self.on_frame(frame, read_ns)
            except Exception as exc:
                st.handler_errors += 1
                self.warn("handler", "%s: frame handler failed: %s", st.name, exc, exc_info=exc)

    def connection_lost(self, exc: Exception | None) -> None:
        if not self.lost.done():
            self.lost.set_result(exc)


class PortSupervisor:
    """Keeps one serial device open. ``decoder_factory`` makes a fresh decoder per session."""

    def __init__(self, name: str, device: str, baudrate: int, decoder_factory: Callable[[], Decoder],
                 on_frame: Callable[[Any, int], None], *,
                 on_state: Callable[[str, str], None] | None = None, seed: int | None = None,
                 open_connection: Callable[..., Any] | None = None) -> None:
        self.stats = PortStats(name, device)
        self._baudrate = baudrate
        self._decoder_factory = decoder_factory
        self._on_frame = on_frame
        self.decoder: Decoder | None = None
        self._past: dict[str, int] = {}  # decoder counters of closed sessions
        self._on_state = on_state
        self._rng = random.Random(seed)
        self._open_connection = open_connection
        self._warn = LogOnce(log)
        self._transport: asyncio.BaseTransport | None = None
        self._errors_base = 0

    def _set_state(self, state: str) -> None:
        if state != self.stats.state:
            self.stats.state = state
            if self._on_state is not None:
                self._on_state(self.stats.name, state)

    async def _open(self, protocol_factory: Callable[[], FrameProtocol]):
        if self._open_connection is not None:
            return await self._open_connection(protocol_factory)
        loop = asyncio.get_running_loop()
        return await serial_asyncio.create_serial_connection(
            loop, protocol_factory, self.stats.device, baudrate=self._baudrate)

    def _retire_decoder(self) -> None:
        for k, v in _decoder_counters(self.decoder).items():
            self._past[k] = self._past.get(k, 0) + v
        self.decoder = None

    def decoder_stats(self) -> dict[str, int]:
        """The decoder's counters (e.g. ``crc_errors``) summed over every session of this port."""
        out = dict(self._past)
        for k, v in _decoder_counters(self.decoder).items():
            out[k] = out.get(k, 0) + v
        return out

    def status(self) -> dict[str, Any]:
        return {**self.stats.as_dict(), "decoder": self.decoder_stats()}

    async def run(self) -> None:
        """Supervise forever (until cancelled)."""
        attempt = 0
        st = self.stats
        lost_at: float | None = None  # monotonic time the open port was lost, until it opens again
        try:
            while True:
                self._set_state("opening")
                self._retire_decoder()
                decoder = self.decoder = self._decoder_factory()
                proto: FrameProtocol | None = None

                def factory() -> FrameProtocol:
                    nonlocal proto
                    proto = FrameProtocol(st, decoder, self._on_frame, self._warn)
                    return proto

                opened_at = 0.0
                try:
                    transport, _ = await asyncio.wait_for(self._open(factory), OPEN_TIMEOUT_S)
                except asyncio.CancelledError:
                    raise
                except Exception as exc:  # device absent, permission, timeout
                    why = describe_error(exc)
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


def describe_error(exc: BaseException) -> str:
    """A port error in one short phrase. pyserial repeats the device and the errno
    (``[Errno 2] could not open port X: [Errno 2] No such file or directory: 'X'``); the caller
    names the device, so this keeps ``[Errno 2] No such file or directory``."""
    if isinstance(exc, (asyncio.TimeoutError, TimeoutError)):
        return f"no answer in {OPEN_TIMEOUT_S:g} s"
    code = getattr(exc, "errno", None)
    if isinstance(code, int) and code > 0:
        return f"[Errno {code}] {os.strerror(code)}"
    return str(exc) or type(exc).__name__


def _decoder_counters(decoder: Any) -> dict[str, int]:
    stats = getattr(decoder, "stats", None)
    if stats is None or not hasattr(stats, "as_dict"):
        return {}
    return {k: int(v) for k, v in stats.as_dict().items()}
