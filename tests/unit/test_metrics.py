"""Counters' rates on a simulated clock, and the Prometheus text exposition."""

import math

import pytest

from server.metrics import RATE_WINDOW_S, Metrics


class Clock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def run(clock: Clock, counter, rate_hz: float, seconds: float, step_s: float = 0.01) -> None:
    """``rate_hz`` events per second for ``seconds`` of simulated time."""
    for _ in range(round(seconds / step_s)):
        clock.t += step_s
        counter.inc(round(rate_hz * step_s))


@pytest.mark.parametrize("gap_s", [0.5, RATE_WINDOW_S + 1.0, 3 * RATE_WINDOW_S, 60.0])
def test_rate_is_right_at_any_poll_interval(gap_s):
    clock = Clock()
    c = Metrics(clock=clock).counter("x_total")
    polls = max(3, round(2 * RATE_WINDOW_S / gap_s))  # two windows, or three polls, per rate
    seen = {}
    for rate_hz in (100.0, 300.0):
        for _ in range(polls):
            run(clock, c, rate_hz, gap_s)
            seen.setdefault(rate_hz, []).append(c.rate())
    # the first read already has the counter's creation as its baseline
    assert seen[100.0][0] == pytest.approx(100.0)
    assert seen[100.0][-1] == pytest.approx(100.0)
    # after a change the rate settles within one window (or one gap, when polls are further apart)
    assert seen[300.0][-1] == pytest.approx(300.0)
    assert 100.0 < seen[300.0][0] < 300.0 + 1e-6


def test_rate_follows_a_drop_within_the_window():
    clock = Clock()
    c = Metrics(clock=clock).counter("x_total")
    for _ in range(100):
        run(clock, c, 200.0, 0.1)
        c.rate()
    assert c.rate() == pytest.approx(200.0)
    for _ in range(round(RATE_WINDOW_S / 0.1) + 2):
        run(clock, c, 0.0, 0.1)
        c.rate()
    assert c.rate() == 0.0


def test_a_fresh_read_is_not_a_rate():
    clock = Clock()
    c = Metrics(clock=clock).counter("x_total")
    c.inc(5)
    clock.t += 0.05
    assert c.rate() == 0.0  # 5 events in 50 ms says nothing yet


def families(text: str) -> dict[str, dict]:
    """name -> {"help", "type", "samples"} from Prometheus text, checking HELP/TYPE precede samples."""
    out: dict[str, dict] = {}
    current = None
    for line in text.splitlines():
        if line.startswith("# HELP "):
            name, help_text = line[7:].split(" ", 1)
            assert name not in out, f"{name} described twice"
            current = out[name] = {"help": help_text, "type": None, "samples": []}
        elif line.startswith("# TYPE "):
            name, kind = line[7:].split(" ")
            assert current is not None and name in out and out[name]["type"] is None
            out[name]["type"] = kind
        else:
            series = line.split("{")[0].split(" ")[0]
            base = series.removesuffix("_sum").removesuffix("_count") if current["type"] == "summary" else series
            assert base == next(reversed(out)), f"sample {line!r} outside its family"
            out[base]["samples"].append(line)
    return out


def test_render_types_and_describes_every_series():
    from prometheus_client.parser import text_string_to_metric_families

    from server.exposition import Exporter

    m = Metrics(clock=Clock())
    m.counter("a_total", port="rx0").inc(3)
    m.describe("a_total", "Things\nthat happened")
    m.counter("c_total").inc()  # described by nobody
    m.summary("lat_seconds").observe(0.002)

    def scraped(scrape):  # series another part owns, read at scrape time
        scrape.gauge("g_open", "1 while open", 1.0, {"port": "rx0"})
        scrape.counter("b_total", "Bees", 7, {"port": 'r"1'})
        scrape.counter("b_total", "Bees", 2)

    text = Exporter(m, scraped).render().decode("utf-8")
    fam = {k: v for k, v in families(text).items() if not k.startswith(("process_", "python_"))}
    assert {k: v["type"] for k, v in fam.items()} == {
        "a_total": "counter", "b_total": "counter", "c_total": "counter", "g_open": "gauge", "lat_seconds": "summary"}
    assert fam["a_total"]["help"] == "Things\\nthat happened" and fam["c_total"]["help"] == "c total"
    assert fam["a_total"]["samples"] == ['a_total{port="rx0"} 3.0']
    assert sorted(fam["b_total"]["samples"]) == ['b_total 2.0', 'b_total{port="r\\"1"} 7.0']
    assert fam["g_open"]["samples"] == ['g_open{port="rx0"} 1.0']
    assert len(fam["lat_seconds"]["samples"]) == 5  # three quantiles, _sum, _count
    # and Prometheus' own parser reads it back: values, labels, quantiles
    parsed = {f.name: f for f in text_string_to_metric_families(text)}
    assert [(s.labels, s.value) for s in parsed["a"].samples] == [({"port": "rx0"}, 3.0)]
    assert {s.labels["port"] for s in parsed["b"].samples if s.labels} == {'r"1'}
    lat = {(s.name, s.labels.get("quantile")): s.value for s in parsed["lat_seconds"].samples}
    assert lat[("lat_seconds", "0.5")] == pytest.approx(0.002) and lat[("lat_seconds_count", None)] == 1
    assert "process_resident_memory_bytes" in parsed  # the library's process collector rides along


def test_a_counter_must_be_named_total():
    from server.exposition import Scrape

    with pytest.raises(ValueError, match="_total"):
        Scrape().counter("fixes", "Fixes", 1)


def test_histogram_quantile_of_a_window_between_two_readings():
    from server.metrics import Histogram, histogram_quantile

    h = Histogram((1.0, 2.0, 5.0, 10.0))
    for v in [0.5] * 50:
        h.observe(v)
    before = h.cumulative()
    for v in [1.5] * 90 + [7.0] * 9 + [50.0]:  # the window: 100 samples
        h.observe(v)
    after = h.cumulative()
    assert after[-1] - before[-1] == 100
    assert histogram_quantile(h.bounds, before, after, 0.5) == pytest.approx(1.0 + 0.5 / 0.9)
    assert 5.0 < histogram_quantile(h.bounds, before, after, 0.99) <= 10.0  # the 99th of 100: in (5, 10]
    assert histogram_quantile(h.bounds, before, after, 1.0) == 10.0  # beyond the last bound
    assert math.isnan(histogram_quantile(h.bounds, after, after, 0.5))


def test_stage_clock_estimates_every_event_from_the_sampled_ones():
    from server.metrics import FEED, FILTER, INGEST, STAGE_SAMPLE_EVERY, StageClock, TimedDecoder

    ticks = iter(range(0, 10**12, 1000))  # a fake CPU clock: every reading 1 us later
    clock = StageClock(clock=lambda: next(ticks))
    assert clock.clock_cost_ns == 1000

    class Dec:
        stats = "the decoder's own"

        def feed(self, data):
            return [data]

    dec = TimedDecoder(Dec(), clock)
    assert dec.stats == "the decoder's own" and dec.feed(b"x") == [b"x"]
    clock = StageClock()
    dec = TimedDecoder(Dec(), clock)
    for _ in range(10 * STAGE_SAMPLE_EVERY):
        dec.feed(b"x")
    assert clock.events[FEED] == 10 * STAGE_SAMPLE_EVERY and clock.sampled[FEED] == 10
    # ingest 10 ms of which the filter took 6 and the encoding 0: assembly is the rest
    clock.events[INGEST], clock.sampled[INGEST], clock.cpu_ns[INGEST] = 100, 10, 1_000_000
    clock.events[FILTER], clock.sampled[FILTER], clock.cpu_ns[FILTER] = 20, 5, 1_500_000
    est = clock.estimate_ns((40, 5, 500_000))
    assert est["assembly"] == pytest.approx(10e6 - 6e6) and est["filter"] == pytest.approx(6e6)
    assert est["send"] == pytest.approx(4e6) and est["encode"] == 0.0
    assert est["decode"] < 80 * 50_000  # 80 feeds of a list: microseconds each at most
    assert clock.estimate_ns(nested=False)["assembly"] == pytest.approx(10e6)
