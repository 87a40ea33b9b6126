"""The module clock mapped to the host clock: the read jitter removed, drift followed, jumps survived."""

import numpy as np
import pytest

from xrloc_core.clockmap import ClockMap


def feed(cm, stamps, offset, skew, delays):
    """Reads happen at host = stamp * (1 + skew) + offset + delay; returns mapped minus true host time."""
    err = []
    for t, d in zip(stamps, delays):
        true_host = t * (1 + skew) + offset
        err.append(cm.observe(t, true_host + d) - true_host)
    return np.array(err)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_jittery_reads_map_to_the_measurement_time(seed):
    rng = np.random.default_rng(seed)
    stamps = np.arange(0.0, 60.0, 0.01) + 1234.5
    # USB + loop delay: 150 us floor, exponential jitter of 400 us, and a few 30 ms stalls
    delays = 150e-6 + rng.exponential(400e-6, stamps.size)
    delays[rng.choice(stamps.size, 30, replace=False)] += 0.03
    cm = ClockMap()
    err = feed(cm, stamps, offset=1.7e3, skew=40e-6, delays=delays)
    late = err[stamps > stamps[0] + 5] - 150e-6  # after the first buckets; the floor is not knowable
    # the read time alone would be off by the delay: median 0.43 ms, p99 past 2 ms
    assert np.median(delays) > 400e-6 and np.percentile(delays, 99) > 1.9e-3
    assert np.median(np.abs(late)) < 50e-6 and np.percentile(np.abs(late), 99) < 120e-6
    assert np.all(err <= delays + 1e-12)  # never later than the read
    assert cm.resets == 0 and cm.status()["skew_ppm"] == pytest.approx(40.0, abs=5.0)


def test_a_reset_module_clock_and_a_stepped_host_clock_restart_the_map():
    cm = ClockMap()
    t = np.arange(0.0, 10.0, 0.01)
    feed(cm, t, offset=100.0, skew=0.0, delays=np.full(t.size, 2e-4))
    # a SYNC pulse restarts the receivers' counters at 0: the offset jumps by 10 s
    err = feed(cm, t, offset=110.0, skew=0.0, delays=np.full(t.size, 2e-4))
    assert cm.resets == 1 and np.all(np.abs(err[5:]) < 1e-3)
    # the host clock steps back 1 s
    err = feed(cm, t + 10.0, offset=109.0, skew=0.0, delays=np.full(t.size, 2e-4))
    assert cm.resets == 2 and np.all(np.abs(err[5:]) < 1e-3)


def test_bad_arguments_and_non_finite_samples():
    with pytest.raises(ValueError):
        ClockMap(buckets=1)
    cm = ClockMap()
    assert cm.observe(float("nan"), 5.0) == 5.0 and cm.samples == 0
    assert cm.offset(0.0) is None
