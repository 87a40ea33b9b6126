"""The gateway client on a real pseudo-terminal, against a scripted gateway speaking the host protocol."""

from __future__ import annotations

import asyncio
import os
import time
import tty

import pytest

from xrloc_core.wire.gateway import (
    ErrorCode,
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
    decode_frame,
)
from xrloc_core.wire.min import TRANSPORT_BIT, MinDecoder, encode_frame

import server.gateway
from server.gateway import GatewayClient, GatewayRejected, GatewayTimeout, GatewayUnavailable


class ScriptedGateway:
    """The device side of a pty: answers like an SX1272 gateway, with a clock ``offset_s`` ahead of the
    host and running ``ppm`` fast, by the host clock ``clock`` (s). ``mute`` stops answers of the given
    message types."""

    def __init__(self, folder, *, offset_s: float = 1234.5, ppm: float = 0.0,
                 clock=time.perf_counter) -> None:
        self.path = os.path.join(str(folder), "lora-gw")
        self.offset_s = offset_s
        self.ppm = ppm
        self.clock = clock
        self.received: list[object] = []
        self.control: list[object] = []
        self.mute: set[type] = set()
        self.refuse_radio = False
        self.fd: int | None = None
        self._slave: int | None = None
        self._dec = MinDecoder()
        self.plug()

    def now_us(self) -> int:
        h = self.clock()
        return int(round((h + self.offset_s + self.ppm * 1e-6 * h) * 1e6))

    def plug(self) -> None:
        self.control = []  # this session's
        m, s = os.openpty()
        tty.setraw(m)
        tty.setraw(s)
        self.fd, self._slave = m, s
        self._dec = MinDecoder()
        tmp = self.path + ".new"
        os.symlink(os.ttyname(s), tmp)
        os.replace(tmp, self.path)
        asyncio.get_running_loop().add_reader(m, self._readable)

    def unplug(self) -> None:
        if self.fd is not None:
            asyncio.get_running_loop().remove_reader(self.fd)
            os.close(self.fd)
            os.close(self._slave)
            self.fd = self._slave = None
            os.unlink(self.path)

    def send(self, msg) -> None:
        if self.fd is not None:
            os.write(self.fd, msg.frame())

    def _readable(self) -> None:
        try:
            data = os.read(self.fd, 4096)
        except OSError:
            return
        for frame in self._dec.feed(data):
            if frame.is_transport:  # T-MIN control frames (the RESET of every session): a plain-MIN
                self.control.append(frame)  # gateway ignores them, as the protocol requires
                continue
            msg = decode_frame(frame)
            self.received.append(msg)
            if type(msg) in self.mute:
                continue
            if isinstance(msg, SetRadio):
                self.send(RadioAck(msg.req, ErrorCode.BAD_SETTINGS if self.refuse_radio else 0))
            elif isinstance(msg, TimeQuery):
                self.send(TimeReply(msg.req, self.now_us()))
            elif isinstance(msg, TxNow):
                self.send(TxResult(msg.req, TxStatus.SENT, self.now_us()))
            elif isinstance(msg, TxAt):
                delay = (msg.t_us - self.now_us()) * 1e-6
                status = TxStatus.TOO_LATE if delay < 0 else TxStatus.SENT
                asyncio.get_running_loop().call_later(
                    max(delay, 0.0), self.send, TxResult(msg.req, status, msg.t_us if delay >= 0 else 0))

    def of(self, kind):
        return [m for m in self.received if isinstance(m, kind)]


@pytest.fixture
async def gateway(tmp_path):
    gw = ScriptedGateway(tmp_path, offset_s=4321.0, ppm=15.0)
    yield gw
    gw.unplug()


@pytest.fixture
async def client(gateway):
    c = GatewayClient(gateway.path, radio=RadioSettings(sf=8, tx_power_dbm=10), request_timeout_s=0.3,
                      seed=1)
    await c.start()
    assert await c.wait_ready(5.0)
    yield c
    await c.stop()


async def test_start_applies_radio_settings_and_learns_the_clock(tmp_path, monkeypatch):
    # One host clock for both ends that stands still unless the test moves it: every query's round
    # trip is then zero and the clock model must reproduce the gateway's reading exactly.
    host = [1000.0]
    monkeypatch.setattr(server.gateway, "host_now_s", lambda: host[0])
    gateway = ScriptedGateway(tmp_path, offset_s=4321.0, ppm=15.0, clock=lambda: host[0])
    client = GatewayClient(gateway.path, radio=RadioSettings(sf=8, tx_power_dbm=10), request_timeout_s=0.3,
                           seed=1)
    await client.start()
    try:
        assert await client.wait_ready(5.0)
        radio = gateway.of(SetRadio)
        assert len(radio) == 1 and radio[0].settings.sf == 8 and radio[0].settings.tx_power_dbm == 10
        assert len(gateway.of(TimeQuery)) >= 3
        assert abs(client.gateway_time_us() - gateway.now_us()) <= 1  # us rounding only
        assert client.gateway_time_us(host_s=1010.0) == pytest.approx(1010.0e6 + 4321.0e6 + 15.0 * 1000.0,
                                                                     abs=2)  # no rate from a 0 s baseline
        host[0] += 0.5
        # Not queried since: the model extrapolates its offset and misses the 15 ppm of the half second.
        assert gateway.now_us() - client.gateway_time_us() == pytest.approx(7.5, abs=1)
        t_us = await client.query_time()
        assert t_us == gateway.now_us()
        st = client.status()
        assert st["ready"] and st["port"]["state"] == "open" and st["clock"]["known"]
        assert st["clock"]["samples"] == len(gateway.of(TimeQuery))
    finally:
        await client.stop()
        gateway.unplug()


async def test_transmissions_are_matched_counted_and_never_overlap(gateway, client):
    res = await client.transmit(b"\x01hello")
    assert res.status == TxStatus.SENT and client.counters.tx == 1
    at = gateway.now_us() + 100_000
    first, second, third = await asyncio.gather(client.transmit(b"A" * 12, at_us=at),
                                                client.transmit(b"B" * 12, at_us=at),
                                                client.transmit(b"C" * 12))
    assert first.status == second.status == third.status == TxStatus.SENT
    air_us = client.airtime_s(12) * 1e6
    assert first.t_us == at and second.t_us >= at + air_us  # half duplex: booked one after the other
    assert third.t_us >= second.t_us + air_us  # "now" waited for what was booked ahead
    assert client.counters.tx == 4 and client.counters.air_s == pytest.approx(
        client.airtime_s(6) + 3 * client.airtime_s(12))
    ahead = client.earliest_start_us(at, 12)
    assert ahead >= second.t_us + air_us


async def test_received_packets_reach_the_callback_and_garbage_is_counted(gateway, client):
    got = []
    client.on_packet = got.append
    os.write(gateway.fd, b"\x00\xaa\x13garbage")
    gateway.send(RxPacket(987_654_321, -71.25, 7.5, b"\x01\x01join"))
    bad = bytearray(RxPacket(1, -70.0, 5.0, b"corrupted").frame())
    bad[10] ^= 0x01  # a payload bit flipped: the CRC no longer matches
    os.write(gateway.fd, bytes(bad))
    gateway.send(RxPacket(987_654_999, -80.0, -2.0, b"second"))
    # a gateway firmware that queues its messages with T-MIN: delivered once, in order, and ACKed
    third = RxPacket(987_655_000, -80.0, -2.0, b"third")
    framed = encode_frame(TRANSPORT_BIT | 0x22, third.encode(), seq=0)
    os.write(gateway.fd, framed + framed)  # the second is a retransmission: a duplicate
    os.write(gateway.fd, encode_frame(0x05, b"\x07 a log line"))  # no gateway message: counted
    for _ in range(100):
        if len(got) == 3 and gateway.control[1:]:
            break
        await asyncio.sleep(0.01)
    assert [p.packet for p in got] == [b"\x01\x01join", b"second", b"third"]
    assert got[0].gateway_time_us == 987_654_321 and got[0].rssi_dbm == -71.25 and got[0].snr_db == 7.5
    st = client.status()
    assert st["port"]["decoder"]["crc_errors"] >= 1 and client.counters.rx == 3
    assert st["port"]["ignored"]["by_reason"] == {"duplicate": 1, "unexpected_id": 1}
    assert st["counters"]["decode_errors"] == 2
    assert gateway.control[0].is_reset and any(f.is_ack and f.seq == 1 for f in gateway.control[1:])


async def test_a_failing_packet_handler_is_counted_not_raised(gateway, client):
    def broken(_pkt):
        raise RuntimeError("bug in the MAC")

    client.on_packet = broken
    gateway.send(RxPacket(1, -70.0, 5.0, b"x"))
    for _ in range(100):
        if client.counters.errors:
            break
        await asyncio.sleep(0.01)
    assert client.counters.errors == 1
    assert (await client.transmit(b"still fine")).status == TxStatus.SENT


async def test_an_unanswered_request_times_out(gateway, client):
    gateway.mute.add(TxNow)
    with pytest.raises(GatewayTimeout):
        await client.transmit(b"lost")
    gateway.mute.add(TimeQuery)
    with pytest.raises(GatewayTimeout):
        await client.query_time()
    assert client.counters.timeouts == 2


async def test_gateway_errors_fail_their_request(gateway, client):
    gateway.mute.add(TxNow)
    task = asyncio.ensure_future(client.transmit(b"x"))
    for _ in range(100):
        if gateway.of(TxNow):
            break
        await asyncio.sleep(0.01)
    gateway.send(GatewayError(gateway.of(TxNow)[-1].req, ErrorCode.QUEUE_FULL, "queue full"))
    with pytest.raises(GatewayRejected) as err:
        await task
    assert err.value.code == ErrorCode.QUEUE_FULL and "queue full" in client.status()["last_error"]


async def test_losing_the_port_fails_requests_and_reconnects_with_the_radio_set_again(gateway, client):
    gateway.mute.add(TxNow)
    pending = asyncio.ensure_future(client.transmit(b"in flight"))
    await asyncio.sleep(0.05)
    gateway.unplug()
    with pytest.raises(GatewayUnavailable):
        await pending
    with pytest.raises(GatewayUnavailable):
        await client.transmit(b"while away")
    gateway.mute.clear()
    gateway.plug()
    assert await client.wait_ready(5.0)
    assert len(gateway.of(SetRadio)) == 2  # applied again on the new session
    assert gateway.control[0].is_reset  # the new session's transport starts with a RESET
    assert (await client.transmit(b"back")).status == TxStatus.SENT
    assert client.status()["port"]["losses"] >= 1


async def test_refused_radio_settings_keep_the_client_not_ready(tmp_path):
    gw = ScriptedGateway(tmp_path)
    gw.refuse_radio = True
    c = GatewayClient(gw.path, request_timeout_s=0.3, seed=2)
    await c.start()
    try:
        assert not await c.wait_ready(0.8)
        assert "refused the radio settings" in c.status()["last_error"]
        with pytest.raises(GatewayUnavailable):
            await c.transmit(b"x")
    finally:
        await c.stop()
        gw.unplug()
