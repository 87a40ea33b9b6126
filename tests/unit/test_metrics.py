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
    m = Metrics(clock=Clock())
    m.counter("a_total", port="rx0").inc(3)
    m.describe("a_total", "Things\nthat happened")
    m.summary("lat_seconds").observe(0.002)
    text = m.render([("g_open", {"port": "rx0"}, 1.0)], [("b_total", {"port": 'r"1'}, 7), ("b_total", {}, 2)])
    fam = families(text)
    assert {k: v["type"] for k, v in fam.items()} == {
        "a_total": "counter", "b_total": "counter", "g_open": "gauge", "lat_seconds": "summary"}
    assert fam["a_total"]["help"] == "Things\\nthat happened" and fam["b_total"]["help"] == "b total"
    assert fam["a_total"]["samples"] == ['a_total{port="rx0"} 3']
    assert sorted(fam["b_total"]["samples"]) == ['b_total 2', 'b_total{port="r\\"1"} 7']
    assert fam["g_open"]["samples"] == ['g_open{port="rx0"} 1.0']
