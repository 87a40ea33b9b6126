"""T-MIN transport: byte-exact control frames, the receive and send rules one by one, and a property test
of an MCU-side sender against the host-side receiver over a link that loses, reorders, duplicates and
corrupts frames."""

from __future__ import annotations

import random
import zlib

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from xrloc_core.wire.min import MinDecoder, MinFrame, encode_frame
from xrloc_core.wire.transport import (
    ACK_DELAY_S,
    ACK_EVERY,
    NACK_REPEAT_S,
    RESYNC_AFTER,
    Transport,
    encode_ack,
    encode_nack,
    encode_reset,
)


def _crc(body: bytes) -> bytes:
    return zlib.crc32(body).to_bytes(4, "big")


def _frames(data: list[bytes]) -> list[MinFrame]:
    dec = MinDecoder()
    out = []
    for d in data:
        out += dec.feed(d)
    return out


def _data(seq: int, payload: bytes = b"x", app_id: int = 0) -> MinFrame:
    return MinFrame(0x80 | app_id, payload, seq)


# -- control frames, byte by byte (the reference's on_wire_bytes for ACK and RESET) -------------------

def test_ack_nack_and_reset_bytes():
    assert encode_ack(3) == bytes.fromhex("aaaaaa ff 03 01 03") + _crc(bytes.fromhex("ff030103")) + b"\x55"
    assert encode_nack(3, 7) == bytes.fromhex("aaaaaa ff 03 01 07") + _crc(bytes.fromhex("ff030107")) + b"\x55"
    assert encode_reset() == bytes.fromhex("aaaaaa fe 00 00") + _crc(bytes.fromhex("fe0000")) + b"\x55"
    # sequence numbers wrap
    assert _frames([encode_ack(256 + 5)]) == [MinFrame(0xFF, b"\x05", 5)]


# -- receiving ------------------------------------------------------------------------------------

def test_in_order_frames_are_delivered_and_each_acked():
    rx = Transport()
    assert rx.open(0.0) == [encode_reset()]
    for seq in range(300):  # across the 8-bit wrap
        got, send = rx.received(_data(seq & 0xFF, bytes([seq & 0xFF])), seq * 1e-3)
        assert [f.payload for f in got] == [bytes([seq & 0xFF])]
        assert send == [encode_ack((seq + 1) & 0xFF)]
    assert rx.stats.delivered == 300 and rx.stats.acks_sent == 300


def test_plain_frames_pass_through_untouched():
    rx = Transport()
    f = MinFrame(0x05, b"abc")
    assert rx.received(f, 0.0) == ([f], [])
    assert rx.stats.plain == 1 and rx.rn == 0
    assert rx.tick(10.0) == [] and rx.next_deadline() is None


def test_a_gap_is_nacked_once_stashed_and_delivered_in_order():
    rx = Transport()
    rx.received(_data(0, b"0"), 0.0)
    got, send = rx.received(_data(2, b"2"), 0.001)      # 1 is missing
    assert got == [] and send == [encode_nack(1, 2)]
    got, send = rx.received(_data(3, b"3"), 0.002)      # one NACK per gap
    assert got == [] and send == []
    got, send = rx.received(_data(1, b"1"), 0.003)      # the retransmission closes the gap
    assert [f.payload for f in got] == [b"1", b"2", b"3"]
    assert send == [encode_ack(4)]
    assert rx.stats.stashed == 2 and rx.stats.nacks_sent == 1 and rx.stashed == 0


def test_second_gap_behind_a_closed_one_is_nacked_when_the_first_closes():
    rx = Transport()
    rx.received(_data(0), 0.0)
    rx.received(_data(2), 0.0)        # NACK 1..1
    rx.received(_data(5), 0.0)        # 3, 4 missing too, NACK outstanding: quiet
    got, send = rx.received(_data(1), 0.0)
    assert [f.seq for f in got] == [1, 2]
    assert send == [encode_nack(3, 5)]   # rn = 3, holding 5


def test_duplicates_are_dropped_and_answered_with_an_ack():
    rx = Transport()
    for s in range(4):
        rx.received(_data(s), 0.0)
    got, send = rx.received(_data(2), 0.01)
    assert got == [] and send == [encode_ack(4)]
    assert rx.stats.duplicates == 1


def test_frames_far_out_of_window_are_counted_then_resynchronised_by_a_reset():
    rx = Transport()
    rx.open(0.0)
    for i in range(RESYNC_AFTER - 1):
        assert rx.received(_data(100 + i), 0.01 * i) == ([], [])
    got, send = rx.received(_data(100 + RESYNC_AFTER), 1.0)
    assert got == [] and send == [encode_reset()]
    assert rx.stats.out_of_window == RESYNC_AFTER and rx.stats.resyncs == 1
    # the peer restarts at 0 after our RESET
    assert rx.received(_data(0, b"a"), 1.01)[0][0].payload == b"a"


def test_reset_from_the_peer_clears_the_receive_state():
    rx = Transport()
    for s in range(5):
        rx.received(_data(s), 0.0)
    rx.received(MinFrame(0xFE, b"", 0), 0.1)
    assert rx.rn == 0 and rx.stats.resets_received == 1
    assert rx.received(_data(0, b"new"), 0.2)[0][0].payload == b"new"


def test_periodic_ack_while_the_peer_is_active_then_keepalive():
    rx = Transport(ack_period_s=0.025, idle_timeout_s=1.0, keepalive_s=0.5)
    rx.received(MinFrame(0x01, b"plain"), 0.0)
    assert rx.tick(0.9) == []                          # a plain-MIN peer gets no ACKs
    rx.received(_data(0), 1.0)
    assert rx.tick(1.02) == []
    assert rx.tick(1.03) == [encode_ack(1)]
    assert rx.tick(1.04) == []
    assert rx.tick(1.06) == [encode_ack(1)]
    # idle (no frame for 1 s): only the keepalive, every 0.5 s
    assert rx.tick(2.2) == [encode_ack(1)]
    assert rx.tick(2.5) == []
    assert rx.tick(2.75) == [encode_ack(1)]
    d = rx.next_deadline()
    assert d == pytest.approx(3.25, abs=1e-6)


def test_nack_repeated_while_the_gap_stays_open():
    # beyond the reference: the retransmission the first NACK asked for may be lost as well
    rx = Transport(nack_repeat_s=0.004)  # 4 ms here: round numbers
    rx.received(_data(0), 0.0)
    assert rx.received(_data(2), 0.001)[1] == [encode_nack(1, 2)]
    assert rx.received(_data(3), 0.003)[1] == []                  # within the repeat period
    assert rx.next_deadline() == pytest.approx(0.005)
    assert rx.received(_data(4), 0.0051)[1] == [encode_nack(1, 2)]  # the next early frame repeats it
    assert rx.tick(0.0092) == [encode_nack(1, 2)]                  # and so does the timer
    got, send = rx.received(_data(1), 0.010)
    assert [f.seq for f in got] == [1, 2, 3, 4] and send == [encode_ack(5)]
    assert rx.tick(0.02) == [] and rx.stats.nacks_sent == 3


def test_delayed_ack_every_few_frames_or_after_a_delay():
    rx = Transport(ack_every=4, ack_delay_s=0.003)
    sends = [rx.received(_data(s), s * 1e-3)[1] for s in range(4)]
    assert sends == [[], [], [], [encode_ack(4)]]                 # the 4th frame, at once
    assert rx.received(_data(4), 0.0045)[1] == []
    assert rx.next_deadline() == pytest.approx(0.0075)
    assert rx.tick(0.007) == []
    assert rx.tick(0.0076) == [encode_ack(5)]                     # 3 ms after the first un-ACKed one
    # a gap is NACKed at once whatever the delay
    assert rx.received(_data(6), 0.008)[1] == [encode_nack(5, 6)]
    assert rx.stats.acks_sent == 2


def test_host_options_keep_every_frame_and_cost_fewer_writes():
    slim = dict(nack_repeat_s=NACK_REPEAT_S, ack_every=ACK_EVERY, ack_delay_s=ACK_DELAY_S)
    accepted, delivered, mcu, host = _run_pair(2, 0.0, 0.0, 0.0, 0.0, 0.0, rate_hz=1000.0, host_options=slim)
    assert delivered == accepted and mcu.stats.refused == 0
    assert host.stats.acks_sent < 0.3 * len(accepted)
    # with corruption (about 1 % of bytes: a fifth of the frames), repeated NACKs keep the window open
    ref = _run_pair(4, 0.0, 0.01, 0.0, 0.0, 1.5, rate_hz=1000.0)
    new = _run_pair(4, 0.0, 0.01, 0.0, 0.0, 1.5, rate_hz=1000.0, host_options=slim)
    for accepted, delivered, mcu, _ in (ref, new):
        assert delivered == accepted
    assert new[2].stats.refused < 0.01 * len(new[0]) and ref[2].stats.refused > 0.2 * len(new[0])


# -- sending --------------------------------------------------------------------------------------

def test_sender_window_of_16_then_refuses_and_counts():
    tx = Transport(stash=False)
    tx.open(0.0)
    assert all(tx.send(0, bytes([i]) * 13) for i in range(16))
    assert not tx.send(0, b"x" * 13)
    assert tx.stats.refused == 1
    out = _frames(tx.tick(0.0))
    assert [f.seq for f in out] == list(range(16)) and all(f.min_id == 0x80 for f in out)
    assert tx.tick(0.01) == []


def test_sender_fifo_bytes_limit_five_full_reports():
    tx = Transport(stash=False)
    assert sum(tx.send(0, bytes(183)) for _ in range(8)) == 5   # 1024 B of payload FIFO


def test_sender_retransmits_oldest_after_50_ms_only_while_connected():
    tx = Transport(stash=False)
    tx.open(0.0)
    tx.send(1, b"a")
    tx.send(1, b"b")
    tx.tick(0.0)
    assert tx.tick(0.049) == []
    assert [f.payload for f in _frames(tx.tick(0.05))] == [b"a", b"b"]
    assert tx.stats.retransmitted == 2
    # nothing heard from the host for a second: the reference stops retransmitting
    assert tx.tick(1.2) == []


def test_ack_releases_frames_and_nack_resends_the_range_at_once():
    tx = Transport(stash=False)
    for i in range(6):
        tx.send(0, bytes([i]))
    tx.tick(0.0)
    got = _frames(tx.received(MinFrame(0xFF, b"\x04", 2), 0.01)[1])   # NACK: rn 2, holding 4
    assert [f.seq for f in got] == [2, 3]
    assert tx.unacked == 4 and tx.stats.acked == 2
    assert tx.received(MinFrame(0xFF, b"\x06", 6), 0.02) == ([], [])
    assert tx.unacked == 0 and tx.queued == 0
    # an ACK beyond the window is an old session's
    tx.received(MinFrame(0xFF, b"\x50", 0x50), 0.03)
    assert tx.stats.spurious_acks == 1


def test_reset_drops_the_senders_queue():
    tx = Transport(stash=False)
    for i in range(3):
        tx.send(0, b"q")
    tx.tick(0.0)
    tx.received(MinFrame(0xFE, b"", 0), 0.01)
    assert tx.queued == 0 and tx.sn_max == 0 and tx.tick(0.1) == []


def test_a_host_that_never_acks_gets_16_frames():
    tx = Transport(stash=False)
    tx.open(0.0)
    accepted = 0
    t = 0.0
    for _ in range(1000):           # 1 s of reports at 1 kHz
        accepted += tx.send(0, bytes(13))
        tx.tick(t)
        t += 0.001
    assert accepted == 16 and tx.stats.refused == 1000 - 16


# -- the pair over a bad link -------------------------------------------------------------------------

class _Link:
    """One direction of a serial link carrying whole frames with impairments, 1 ms granularity."""

    def __init__(self, rng: random.Random, loss: float, flip: float, dup: float, reorder: float) -> None:
        self.rng, self.loss, self.flip, self.dup, self.reorder = rng, loss, flip, dup, reorder
        self.flight: list[tuple[float, int, bytes]] = []
        self.n = 0
        self.dec = MinDecoder()
        self.bad = True

    def write(self, frames: list[bytes], now: float) -> None:
        for f in frames:
            copies = 1
            if self.bad:
                if self.rng.random() < self.loss:
                    continue
                if self.rng.random() < self.dup:
                    copies = 2
            for _ in range(copies):
                data = bytearray(f)
                delay = 0.001
                if self.bad:
                    for i in range(len(data)):
                        if self.rng.random() < self.flip:
                            data[i] ^= 1 << self.rng.randrange(8)
                    if self.rng.random() < self.reorder:
                        delay += self.rng.uniform(0.0, 0.01)
                self.n += 1
                self.flight.append((now + delay, self.n, bytes(data)))

    def arrivals(self, now: float) -> list[MinFrame]:
        self.flight.sort()
        out = []
        while self.flight and self.flight[0][0] <= now:
            out += self.dec.feed(self.flight.pop(0)[2])
        return out


def _run_pair(seed: int, loss: float, flip: float, dup: float, reorder: float, bad_s: float,
              rate_hz: float = 500.0, total_s: float = 3.5, host_options: dict | None = None):
    rng = random.Random(seed)
    mcu = Transport(stash=False)
    host = Transport(**(host_options or {}))
    up = _Link(rng, loss, flip, dup, reorder)     # mcu -> host
    down = _Link(rng, loss, flip, dup, reorder)   # host -> mcu
    down.write(host.open(0.0), 0.0)
    mcu.open(0.0)  # a freshly booted MCU: its state is clear anyway
    accepted, delivered = [], []
    # The MCU starts streaming once the host's opening RESET has reached it (at most 11 ms): a RESET
    # drops whatever the MCU had queued, by the reference's rules.
    n, t, next_frame = 0, 0.0, 0.02
    while t < total_s:
        t = round(t + 0.001, 6)
        up.bad = down.bad = t < bad_s
        for f in down.arrivals(t):
            got, send = mcu.received(f, t)
            up.write(send, t)
        for f in up.arrivals(t):
            got, send = host.received(f, t)
            delivered += [g.payload for g in got]
            down.write(send, t)
        if t >= next_frame and t < total_s - 1.5:
            payload = n.to_bytes(4, "big")
            if mcu.send(0, payload):
                accepted.append(payload)
            n += 1
            next_frame += 1.0 / rate_hz
        up.write(mcu.tick(t), t)
        down.write(host.tick(t), t)
    return accepted, delivered, mcu, host


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), loss=st.floats(0.0, 0.3), flip=st.floats(0.0, 0.003),
       dup=st.floats(0.0, 0.2), reorder=st.floats(0.0, 0.3), bad_s=st.floats(0.1, 1.8))
def test_every_accepted_frame_is_delivered_once_in_order_after_the_link_recovers(seed, loss, flip, dup,
                                                                                reorder, bad_s):
    accepted, delivered, mcu, host = _run_pair(seed, loss, flip, dup, reorder, bad_s)
    assert delivered == accepted
    assert mcu.unacked == 0 and host.stashed == 0
    # the same with the host-side options (repeated NACKs, delayed ACKs)
    accepted, delivered, mcu, host = _run_pair(seed, loss, flip, dup, reorder, bad_s, host_options=dict(
        nack_repeat_s=NACK_REPEAT_S, ack_every=ACK_EVERY, ack_delay_s=ACK_DELAY_S))
    assert delivered == accepted
    assert mcu.unacked == 0 and host.stashed == 0


def test_clean_link_at_1000_reports_per_second_refuses_nothing():
    accepted, delivered, mcu, _ = _run_pair(1, 0, 0, 0, 0, 0.0, rate_hz=1000.0)
    assert delivered == accepted and mcu.stats.refused == 0 and mcu.stats.retransmitted == 0


def test_outage_longer_than_the_idle_timeout_recovers_through_the_keepalive():
    # A 2.5 s total outage: the MCU stops retransmitting after 1 s, the host's keepalive wakes it.
    accepted, delivered, mcu, host = _run_pair(3, 1.0, 0, 0, 0, 2.5, rate_hz=200.0, total_s=5.0)
    assert delivered == accepted and len(accepted) >= 16
    assert mcu.stats.refused > 0   # reports offered during the outage beyond the window are refused


def test_transport_frames_of_any_application_id_are_delivered_with_it():
    rx = Transport()
    for seq, app in enumerate((0, 5, 63)):
        got, _ = rx.received(_data(seq, b"p", app), 0.0)
        assert got[0].app_id == app
    assert _frames([encode_frame(0x85, b"p", seq=0)])[0].app_id == 5


# -- byte-exact against the reference MCU ---------------------------------------------------------
# Recorded once from the MIN reference implementation (target/min.c, built with gcc and driven through
# its callbacks with a millisecond clock, polled 20 times per step), for this script of inputs. The
# reference MCU also repeats an ACK of rn = 0 during its first second after boot (its "last frame
# received" time starts at 0 ms); that frame is left out below: it carries nothing and the host ignores it.
_REF_SCRIPT = [
    (0, "queue", bytes(range(13)), "aaaaaa85000d000102030405060708090a0b0c946f0bd655"),
    (0, "queue", bytes(range(1, 14)), "aaaaaa85010d0102030405060708090a0b0c0d7c4aff0b55"),
    (0, "queue", bytes(range(2, 15)), "aaaaaa85020d02030405060708090a0b0c0d0e3fd33fb255"),
    (10, "in", encode_ack(1), ""),
    (20, "in", encode_nack(1, 3), "aaaaaa85010d0102030405060708090a0b0c0d7c4aff0b55"
                                  "aaaaaa85020d02030405060708090a0b0c0d0e3fd33fb255"),
    (75, "poll", b"", "aaaaaa85010d0102030405060708090a0b0c0d7c4aff0b55"
                      "aaaaaa85020d02030405060708090a0b0c0d0e3fd33fb255"),
    (80, "in", encode_ack(3), ""),
    (90, "queue", b"\xaa\xaa\xaa\x00", "aaaaaa850304aaaa55aa009687bbf155"),
    (95, "in", encode_reset(), ""),
    (100, "queue", b"z", "aaaaaa8500017a5208307655"),
]


def test_mcu_side_matches_the_reference_byte_for_byte():
    mcu = Transport(stash=False)
    mcu.open(0.0)
    for ms, action, arg, expected in _REF_SCRIPT:
        t = ms / 1000
        out = b""
        if action == "queue":
            assert mcu.send(0x05, arg)
        elif action == "in":
            for f in MinDecoder().feed(arg):
                out += b"".join(mcu.received(f, t)[1])
        out += b"".join(mcu.tick(t))
        assert out.hex() == expected, (ms, action)
