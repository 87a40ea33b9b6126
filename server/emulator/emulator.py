"""The hardware emulator: the simulated room played in real time onto seven pseudo-terminals.

Six receivers (``rx0`` .. ``rx5``, antenna order) write MIN-framed DW1000 reports (compact by default,
extended with 16-bit tag addresses, or full diagnostic) on any MIN application id, plain or with the
T-MIN transport (:mod:`server.emulator.firmware`: the MCU's window of 16 frames, retransmissions,
reports refused while the window is full); the gateway (``gateway``) speaks the LoRa host protocol of
:mod:`xrloc_core.wire.gateway`. Whoever opens the gateway drives the MAC: its TX_NOW / TX_AT requests
go on the simulated air with their LoRa air time (half duplex: the gateway hears nothing meanwhile), and
the tags' join requests come back as RX_PACKET indications with RSSI, SNR and gateway time.

Real time: the loop clock (``loop.time()``) is the simulation clock, offset to zero at start. Every
tick the engine runs up to "now" and everything due is written at once, so a stalled loop emits late
reports (counted in ``late_reports``, worst lateness in ``max_late_s``) instead of drifting behind.

Faults (all reversible, by receiver index): :meth:`Emulator.vanish` closes a receiver's terminal and
reopens it later (a USB unplug), :meth:`Emulator.silence` keeps it open but quiet, :meth:`Emulator.line_noise`
sprays random bytes between frames, :meth:`Emulator.bit_flips` corrupts frames, :meth:`Emulator.mute_gateway`
makes the gateway ignore the host and stop reporting packets.
"""

from __future__ import annotations

import asyncio
import functools
import json
import logging
import os
import tempfile
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from xrloc_core.errors import FrameError
from xrloc_core.files import write_text
from xrloc_core.geometry import setup_to_toml
from xrloc_core.sim.engine import (BlinkTruth, ReceiverOutput, RoomConfig, RoomSimulation, TxDoneOutput,
                                   UplinkOutput)
from xrloc_core.sim.scenario import Scenario, room_config
from xrloc_core.wire import gateway as gw
from xrloc_core.wire.airtime import lora_airtime_s
from xrloc_core.wire.dw1000 import REPORT_MIN_ID
from xrloc_core.wire.min import ID_MASK, MinDecoder

from .adapter import compact_report, downlink_message, full_report, uplink_packet
from .firmware import FRAMINGS, ReceiverFirmware
from .pty import PtyPort
from .truth import TruthHub

log = logging.getLogger(__name__)

TICK_S = 1e-3
"""Scheduling tick: reports leave within a millisecond of their time, like USB full-speed frames."""

TX_AT_HORIZON_S = 300.0
"""The gateway refuses TX_AT further ahead than this (TOO_FAR): three sync periods of 100 s."""

REPORT_FORMATS = ("compact", "extended", "full")


@dataclass(frozen=True)
class EmulatorOptions:
    """``scenario``: the room; ``run_dir``: where the symlinks, config and emulator.json go (a new
    temporary directory by default); ``reports``: "compact" (13 B, 8-bit tag addresses), "extended"
    (14 B, 16-bit addresses: up to 1000 tags) or "full"; ``min_id`` and ``framing`` ("plain" or
    "transport"): how the receivers frame them, one value for all or a tuple with one per receiver
    (firmware builds may differ between boards); ``truth_port``: TCP port of the ground-truth stream
    (0: any free port, ``None``: none); ``server_*``: written into the daemon config."""

    scenario: Scenario = field(default_factory=Scenario)
    run_dir: str | None = None
    reports: str = "compact"
    min_id: int | tuple[int, ...] = REPORT_MIN_ID
    framing: str | tuple[str, ...] = "plain"
    truth_port: int | None = 0
    server_host: str = "127.0.0.1"
    server_port: int = 8000
    state_dir: str | None = None

    def __post_init__(self) -> None:
        if self.reports not in REPORT_FORMATS:
            raise ValueError(f"reports must be one of {REPORT_FORMATS}, got {self.reports!r}")
        for f in _each(self.framing):
            if f not in FRAMINGS:
                raise ValueError(f"framing must be one of {FRAMINGS}, got {f!r}")
        for m in _each(self.min_id):
            if not isinstance(m, int) or not 0 <= m <= ID_MASK:
                raise ValueError(f"min_id must be 0..{ID_MASK} (a MIN application id), got {m!r}")
        n = self.scenario.setup.array.n
        for name in ("min_id", "framing"):
            v = getattr(self, name)
            if isinstance(v, tuple) and len(v) != n:
                raise ValueError(f"{name} has {len(v)} values for {n} receivers")
        bits = 16 if self.reports == "extended" else 8
        if self.scenario.address_bits != bits:
            raise ValueError(f"{self.reports} reports carry {bits}-bit tag addresses, the scenario has "
                             f"{self.scenario.address_bits}-bit ones")

    def per_receiver(self, name: str) -> list:
        """``min_id`` or ``framing`` of each receiver."""
        v = getattr(self, name)
        return list(v) if isinstance(v, tuple) else [v] * self.scenario.setup.array.n


def _each(v) -> tuple:
    return v if isinstance(v, tuple) else (v,)


@dataclass
class EmulatorCounters:
    reports: int = 0
    reports_dropped: int = 0
    reports_refused: int = 0
    """Reports a receiver's T-MIN window had no room for (16 frames unacknowledged), over all receivers."""
    late_reports: int = 0
    max_late_s: float = 0.0
    uplinks: int = 0
    host_frames: int = 0
    host_bad_frames: int = 0
    host_bad_packets: int = 0
    tx_requests: int = 0
    tx_refused: int = 0
    noise_bytes: int = 0
    flipped_bits: int = 0


def _us(seconds: float) -> int:
    return max(0, int(round(seconds * 1e6)))


def daemon_config_toml(setup_text: str, receivers: list[str], gateway: str | None, host: str, port: int,
                       state_dir: str) -> str:
    """The daemon's config (server/config.py format) for the emulated devices."""
    q = json.dumps  # a JSON string is a valid TOML basic string
    lines = ["# Written by xrloc emulate: the emulated module's devices and geometry.", "", setup_text]
    for p in receivers:
        lines += ["[[receivers]]", f"port = {q(p)}", ""]
    if gateway is not None:
        lines += ["[gateway]", f"port = {q(gateway)}", ""]
    lines += ["[server]", f"host = {q(host)}", f"port = {port}", f"state_dir = {q(state_dir)}", ""]
    return "\n".join(lines)


class Emulator:
    """Run with ``async with Emulator(options) as emu: ...`` or :meth:`start` / :meth:`stop`.

    ``room`` replaces the room built from ``options.scenario`` (tests shrink time constants that way).
    After :meth:`start`: :attr:`receiver_paths` / :attr:`gateway_path` are the slave devices,
    :attr:`receiver_links` / :attr:`gateway_link` the stable symlinks, :attr:`config_path` the daemon
    config, :attr:`truth` the ground-truth hub and :attr:`truth_port` its TCP port.
    """

    def __init__(self, options: EmulatorOptions = EmulatorOptions(), *, room: RoomConfig | None = None) -> None:
        self.options = options
        sc = options.scenario
        cfg = room if room is not None else room_config(sc)
        if options.reports == "full" and not cfg.full_reports:
            cfg = replace(cfg, full_reports=True)
        self.room = cfg
        self.sim = RoomSimulation(cfg, seed=sc.seed)
        self.truth = TruthHub()
        self.counters = EmulatorCounters()
        self._rng = np.random.default_rng(np.random.SeedSequence(sc.seed).spawn(3)[2])
        self._own_dir = options.run_dir is None
        self.run_dir = options.run_dir or tempfile.mkdtemp(prefix="xrloc-emulator-")
        os.makedirs(self.run_dir, exist_ok=True)
        n = cfg.setup.array.n
        self.firmware = [ReceiverFirmware(m, f) for m, f in zip(options.per_receiver("min_id"),
                                                                 options.per_receiver("framing"))]
        self.receivers = [PtyPort(f"rx{i}", self.run_dir, data_received=functools.partial(self._receiver_bytes, i))
                          for i in range(n)]
        self.gateway = PtyPort("gateway", self.run_dir, data_received=self._host_bytes)
        self._decoder = MinDecoder()
        self._silent_until = [0.0] * n
        self._batch: dict[int, list[bytes]] = {i: [] for i in range(n)}
        self._noise_bps = [0.0] * n
        self._flip_prob = [0.0] * n
        self._gateway_muted_until = 0.0
        self._loop: asyncio.AbstractEventLoop | None = None
        self._t0 = 0.0
        self._task: asyncio.Task | None = None
        self._handles: set[asyncio.TimerHandle] = set()
        self.truth_port: int | None = None
        self.config_path = os.path.join(self.run_dir, "xrloc.toml")

    # -- lifecycle ------------------------------------------------------------------------------------

    async def __aenter__(self) -> "Emulator":
        await self.start()
        return self

    async def __aexit__(self, *exc) -> None:
        await self.stop()

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        self._loop = loop
        try:
            for p in [*self.receivers, self.gateway]:
                p.open(loop)
        except BaseException:
            for p in [*self.receivers, self.gateway]:
                p.close()
            raise
        if self.options.truth_port is not None:
            self.truth_port = await self.truth.serve_tcp("127.0.0.1", self.options.truth_port)
        state = self.options.state_dir or os.path.join(self.run_dir, "state")
        write_text(self.config_path, daemon_config_toml(
            setup_to_toml(self.room.setup), self.receiver_links, self.gateway_link if self.room.mac else None,
            self.options.server_host, self.options.server_port, state))
        write_text(os.path.join(self.run_dir, "emulator.json"), json.dumps(self.describe(), indent=2) + "\n")
        self._t0 = loop.time()
        self._task = loop.create_task(self._play(), name="emulator-play")

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            try:
                await self._task
            except asyncio.CancelledError:
                pass
            self._task = None
        for h in self._handles:
            h.cancel()
        self._handles.clear()
        await self.truth.close()
        for p in [*self.receivers, self.gateway]:
            p.close()
        if self._own_dir:
            for name in ("xrloc.toml", "emulator.json"):
                path = os.path.join(self.run_dir, name)
                if os.path.exists(path):
                    os.unlink(path)
            try:
                os.rmdir(self.run_dir)
            except OSError:
                pass

    async def wait(self) -> None:
        """Until the emulator is stopped (or its play loop fails)."""
        if self._task is not None:
            await self._task

    # -- views ----------------------------------------------------------------------------------------

    @property
    def receiver_paths(self) -> list[str | None]:
        return [p.path for p in self.receivers]

    @property
    def receiver_links(self) -> list[str]:
        return [p.link for p in self.receivers]

    @property
    def gateway_path(self) -> str | None:
        return self.gateway.path

    @property
    def gateway_link(self) -> str:
        return self.gateway.link

    def now(self) -> float:
        """Simulation time (s): the loop clock since start."""
        return self._loop.time() - self._t0

    def describe(self) -> dict:
        """What ``emulator.json`` holds: devices, links, config, truth port, tags."""
        return {
            "receivers": self.receiver_paths, "receiver_links": self.receiver_links,
            "gateway": self.gateway_path, "gateway_link": self.gateway_link,
            "config": self.config_path, "truth_port": self.truth_port, "pid": os.getpid(),
            "mac": self.room.mac, "reports": self.options.reports, "min_id": self.options.min_id,
            "framing": self.options.framing,
            "tags": [{"name": t.name, "eui": f"{t.eui:016x}", "address": t.eui & ((1 << self.room.address_bits) - 1),
                      "rate_hz": t.rate_hz} for t in self.room.tags],
        }

    def status(self) -> dict:
        """Counters of the emulator, the simulation and every port."""
        return {"emulator": asdict(self.counters), "sim": asdict(self.sim.counters),
                "ports": {p.name: asdict(p.counters) for p in [*self.receivers, self.gateway]},
                "firmware": {p.name: fw.status() for p, fw in zip(self.receivers, self.firmware)},
                "truth": {"published": self.truth.published, "dropped": self.truth.dropped}}

    # -- faults ---------------------------------------------------------------------------------------

    def check_receiver(self, receiver: int) -> None:
        if not 0 <= receiver < len(self.receivers):
            raise ValueError(f"receiver must be 0..{len(self.receivers) - 1}, got {receiver}")

    def vanish(self, receiver: int, duration_s: float | None = None) -> None:
        """Close receiver ``receiver``'s terminal now; reopen it after ``duration_s`` (``None``: never)."""
        self.check_receiver(receiver)
        self.receivers[receiver].close(unlink=True)
        if duration_s is not None:
            self.call_later(duration_s, self.reappear, receiver)

    def reappear(self, receiver: int) -> None:
        """Reopen a vanished receiver (a new /dev/pts; the symlink follows)."""
        self.check_receiver(receiver)
        p = self.receivers[receiver]
        if not p.is_open:
            p.counters.reopened += 1
            self.firmware[receiver].restart()  # re-plugged: the MCU boots afresh
            p.open(self._loop)

    def silence(self, receiver: int, duration_s: float) -> None:
        """Receiver ``receiver`` reports nothing for ``duration_s`` (its port stays open)."""
        self.check_receiver(receiver)
        self._silent_until[receiver] = self.now() + duration_s

    def line_noise(self, receiver: int, bytes_per_s: float) -> None:
        """Random bytes between frames at ``bytes_per_s`` (0: off)."""
        self.check_receiver(receiver)
        self._noise_bps[receiver] = max(0.0, float(bytes_per_s))

    def bit_flips(self, receiver: int, prob_per_byte: float) -> None:
        """Flip one random bit in each written byte with probability ``prob_per_byte`` (0: off)."""
        self.check_receiver(receiver)
        if not 0 <= prob_per_byte <= 1:
            raise ValueError("prob_per_byte must be a probability")
        self._flip_prob[receiver] = float(prob_per_byte)

    def mute_gateway(self, duration_s: float) -> None:
        """The gateway ignores the host and reports no packets for ``duration_s``."""
        self._gateway_muted_until = self.now() + duration_s

    def call_later(self, delay_s: float, fn, *args) -> None:
        """Run ``fn(*args)`` after ``delay_s`` on the loop; cancelled when the emulator stops."""
        def run() -> None:
            self._handles.discard(handle)
            fn(*args)
        handle = self._loop.call_later(delay_s, run)
        self._handles.add(handle)

    # -- the play loop --------------------------------------------------------------------------------

    async def _play(self) -> None:
        loop = self._loop
        k = 0
        while True:
            self._advance()
            self._inject_noise()
            k = max(k + 1, int((loop.time() - self._t0) / TICK_S))
            await asyncio.sleep(max(0.0, self._t0 + (k + 1) * TICK_S - loop.time()))

    def _advance(self) -> None:
        now = self.now()
        for out in self.sim.run_until(now):
            if isinstance(out, ReceiverOutput):
                self._report(out, now)
            elif isinstance(out, BlinkTruth):
                self.truth.publish(out)
            elif isinstance(out, UplinkOutput):
                self._uplink(out, now)
            elif isinstance(out, TxDoneOutput):
                pass  # TX_RESULT went out when the packet started
        # One write per port and tick: the frames of a tick are due together anyway. With T-MIN the
        # window decides what goes now (new reports, retransmissions after 50 ms).
        for rx, frames in self._batch.items():
            fw = self.firmware[rx]
            if fw.transport is not None and self.receivers[rx].is_open:
                frames += fw.tick(now)
            if frames:
                self._write(rx, frames)
                frames.clear()

    def _write(self, rx: int, frames: list[bytes]) -> None:
        p = self._flip_prob[rx]
        if p > 0:
            frames = [self._flip(f, p) for f in frames]
        self.counters.reports_dropped += len(frames) - self.receivers[rx].write_frames(frames)

    def _report(self, out: ReceiverOutput, now: float) -> None:
        """Queue the MIN frame of one report for this tick's write (unless the receiver is silent or gone)."""
        r = out.report
        late = now - out.t
        behind = late > 2 * TICK_S
        if behind:
            self.counters.late_reports += 1
            self.counters.max_late_s = max(self.counters.max_late_s, late)
        if now < self._silent_until[r.receiver] or not self.receivers[r.receiver].is_open:
            self.counters.reports_dropped += 1
            return
        kind = self.options.reports
        payload = full_report(r).encode() if kind == "full" else compact_report(r).encode(extended=kind == "extended")
        if not self.firmware[r.receiver].report(payload, self._batch[r.receiver], behind):
            self.counters.reports_refused += 1
            return
        self.counters.reports += 1

    def _receiver_bytes(self, rx: int, data: bytes) -> None:
        """What the host wrote to receiver ``rx`` (its RESETs, ACKs and NACKs)."""
        out = self.firmware[rx].host_bytes(data, self.now())
        if out:
            self._write(rx, out)

    def _flip(self, frame: bytes, p: float) -> bytes:
        arr = np.frombuffer(frame, dtype=np.uint8).copy()
        hit = self._rng.random(len(arr)) < p
        if hit.any():
            arr[hit] ^= (1 << self._rng.integers(0, 8, int(hit.sum()))).astype(np.uint8)
            self.counters.flipped_bits += int(hit.sum())
        return arr.tobytes()

    def _inject_noise(self) -> None:
        for i, bps in enumerate(self._noise_bps):
            if bps <= 0 or not self.receivers[i].is_open:
                continue
            n = int(self._rng.poisson(bps * TICK_S))
            if n:
                self.receivers[i].write_frame(self._rng.integers(0, 256, n, dtype=np.uint8).tobytes())
                self.counters.noise_bytes += n

    # -- the gateway ----------------------------------------------------------------------------------

    def _muted(self) -> bool:
        return self.now() < self._gateway_muted_until

    def _send(self, msg) -> None:
        self.gateway.write_frame(msg.frame())

    def _uplink(self, out: UplinkOutput, now: float) -> None:
        if self._muted():
            return
        self.counters.uplinks += 1
        self._send(gw.RxPacket(_us(out.gateway_time_s), out.rssi_dbm, out.snr_db, uplink_packet(out.message)))

    def _host_bytes(self, data: bytes) -> None:
        if self._muted():
            return
        for frame in self._decoder.feed(data):
            if frame.is_ack or frame.is_reset:
                continue
            self.counters.host_frames += 1
            try:
                msg = gw.decode_frame(frame)
            except FrameError as exc:
                self.counters.host_bad_frames += 1
                level = logging.WARNING if self.counters.host_bad_frames == 1 else logging.DEBUG
                log.log(level, "gateway: bad host message (%s); answered with ERROR", exc)
                self._send(gw.GatewayError(gw.REQ_NONE, gw.ErrorCode.BAD_LENGTH, str(exc)))
                continue
            self._advance()  # the engine's "now" must be the request's arrival
            self._host_message(msg)

    def _host_message(self, msg) -> None:
        sim = self.sim
        if isinstance(msg, gw.TimeQuery):
            self._send(gw.TimeReply(msg.req, _us(sim.gateway_time())))
        elif isinstance(msg, gw.SetRadio):
            s = msg.settings
            sim.lora_airtime = functools.partial(lora_airtime_s, sf=s.sf, bw_hz=s.bw_hz, cr=s.cr,
                                                 preamble=s.preamble, crc=s.crc,
                                                 explicit_header=s.explicit_header, ldro=s.ldro)
            self._send(gw.RadioAck(msg.req, 0))
        elif isinstance(msg, (gw.TxNow, gw.TxAt)):
            self._transmit(msg)
        else:
            self._send(gw.GatewayError(msg.req, gw.ErrorCode.UNKNOWN_MESSAGE,
                                       f"{type(msg).__name__} is a gateway-to-host message"))

    def _transmit(self, msg: gw.TxNow | gw.TxAt) -> None:
        self.counters.tx_requests += 1
        try:
            air_msg = downlink_message(msg.packet, self.sim.tags)
        except FrameError as exc:
            self.counters.host_bad_packets += 1
            level = logging.WARNING if self.counters.host_bad_packets == 1 else logging.DEBUG
            log.log(level, "gateway: transmitting a packet the tags cannot decode (%s)", exc)
            air_msg = bytes(msg.packet)  # still a LoRa packet on the air; the tags drop it
        at = None
        if isinstance(msg, gw.TxAt):
            at = msg.t_us * 1e-6
            if at - self.sim.gateway_time() > TX_AT_HORIZON_S:
                self.counters.tx_refused += 1
                self._send(gw.TxResult(msg.req, gw.TxStatus.TOO_FAR, 0))
                return
        status, start = self.sim.gateway_transmit(air_msg, len(msg.packet), at_gateway_s=at)
        if status != "sent":
            self.counters.tx_refused += 1
            code = gw.TxStatus.TOO_LATE if status == "too_late" else gw.TxStatus.BUSY
            self._send(gw.TxResult(msg.req, code, 0))
            return
        started_us = _us(self.sim.gateway_time(start))
        reply = gw.TxResult(msg.req, gw.TxStatus.SENT, started_us)
        self.call_later(max(0.0, start - self.now()), self._send, reply)


def format_paths(emu: Emulator) -> str:
    """The human summary ``xrloc emulate`` prints: devices, links, config, truth port."""
    lines = [f"receiver {i}: {p}  ->  {link}" for i, (p, link) in
             enumerate(zip(emu.receiver_paths, emu.receiver_links))]
    lines.append(f"gateway:    {emu.gateway_path}  ->  {emu.gateway_link}")
    lines.append(f"config:     {emu.config_path}")
    if emu.truth_port is not None:
        lines.append(f"truth:      tcp://127.0.0.1:{emu.truth_port} (JSON lines)")
    return "\n".join(lines)


