"""Counters' rates on a simulated clock, and the Prometheus text exposition."""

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
