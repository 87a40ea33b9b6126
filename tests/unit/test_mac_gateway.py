"""The gateway client's pure parts: the gateway clock model and the air-time book."""

from __future__ import annotations

import numpy as np
import pytest

from server.gateway import AirTimeline, GatewayClock


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("ppm", [-20.0, 0.0, 7.0])
def test_clock_fit_recovers_offset_and_rate_despite_slow_replies(seed, ppm):
    rng = np.random.default_rng(seed)
    offset = rng.uniform(-1e4, 1e4)
    clock = GatewayClock(samples=16)
    truth = lambda h: h + offset + ppm * 1e-6 * h  # noqa: E731 - gateway seconds at host h
    h = 1000.0
    for _ in range(16):
        h += 10.0
        rtt = rng.uniform(1e-3, 3e-3)
        # The reply is stamped somewhere in the round trip; a few replies are delayed by the host.
        stamp_at = h + rtt * rng.uniform(0.4, 0.6)
        late = 0.05 if rng.random() < 0.25 else 0.0
        clock.add(h, h + rtt + late, int(round(truth(stamp_at) * 1e6)))
    # +-0.3 ms of stamp uncertainty over a 150 s baseline: a couple of ppm.
    assert clock.rate_ppm == pytest.approx(ppm, abs=3.0)
    for probe in (h, h + 30.0):
        assert clock.gateway_s(probe) == pytest.approx(truth(probe), abs=1e-3)
        assert clock.host_s(clock.gateway_s(probe)) == pytest.approx(probe, abs=1e-9)


def test_clock_is_unknown_until_the_first_pair_and_after_a_reset():
    clock = GatewayClock()
    assert clock.gateway_s(1.0) is None and clock.host_s(1.0) is None
    clock.add(10.0, 10.002, 123_456_789)
    assert clock.gateway_s(10.001) == pytest.approx(123.456789)
    assert clock.rate_ppm == 0.0  # one pair: no rate
    clock.reset()
    assert clock.gateway_s(10.0) is None and clock.samples == 0


def test_air_timeline_never_overlaps_bookings():
    air = AirTimeline(gap_s=0.002)
    a = air.book(10.0, 0.05)
    b = air.book(10.0, 0.05)  # asked for the same instant
    c = air.book(10.2, 0.04)  # free by then: kept
    assert a == 10.0 and b == pytest.approx(10.052) and c == 10.2
    assert not air.free_at(10.2 + 0.04) and air.free_at(10.2 + 0.042 + 1e-9)
    air.reset()
    assert air.book(1.0, 0.01) == 1.0
