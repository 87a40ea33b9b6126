"""``xrloc eval`` end to end: a scaled-down quick run in its own process, then its outputs.

One run (module fixture) of ``xrloc eval --quick --scale SCALE --json`` over every section but the
latency benchmark (its own command is tested elsewhere; here it would only add seconds). The
trends of the paper's evaluation must hold with margins that a broken filter, bound, baseline
or MAC would not meet; figures are compared with their bounds with a tolerance for the few runs of
a smoke run (a still tag's run is one draw of its slowly averaging error).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from server.eval_report import parse_tables

SCALE = "0.5"
SECTIONS = "accuracy,channels,geometry,calibration,range,section2,mac"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("eval")
    env = dict(os.environ)
    env.setdefault("NUMBA_CACHE_DIR", os.path.join(os.getcwd(), ".venv", "numba-cache"))
    proc = subprocess.run([sys.executable, "-m", "server.cli", "eval", "--quick", "--scale", SCALE,
                           "--sections", SECTIONS, "--out", str(out), "--json", "--no-progress"],
                          capture_output=True, text=True, timeout=600, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    figs = json.loads(proc.stdout.strip().splitlines()[-1])
    return out, figs, proc.stdout


def _leaves(d, path=""):
    """Every figure leaf (a dict with median_cm) with its path."""
    if isinstance(d, dict):
        if "median_cm" in d:
            yield path, d
        for k, v in d.items():
            if isinstance(v, dict):
                yield from _leaves(v, f"{path}/{k}")


def test_json_has_the_keys_the_issue_promises(run):
    _, figs, _ = run
    leaf = {"median_cm", "p90_cm", "bound_median_cm"}
    for key in ("static", "dynamic", "tdoa_only", "pdoa_only", "aoa_linear"):
        assert leaf <= set(figs[key]), key
    assert set(figs["aperture"]) == {"1.0", "0.8", "0.6", "0.4"}
    assert set(figs["antennas"]) == {"6", "5", "4"}
    assert {"with", "without"} <= set(figs["calibration"])
    for group in ("aperture", "antennas", "calibration"):
        for k, v in figs[group].items():
            assert leaf <= set(v), (group, k)
            assert all(isinstance(v[f], (int, float)) for f in leaf), (group, k, v)
    assert isinstance(figs["mac"]["with"]["success_pct"], float)
    assert isinstance(figs["mac"]["without"]["success_pct"], float)
    assert figs["static"]["paper_median_cm"] == 1.5 and figs["dynamic"]["paper_p90_cm"] == 5.3
    assert "cdf_m" not in figs["static"], "the stdout JSON leaves the CDFs to eval.json"


def test_fusion_beats_either_channel_alone(run):
    _, f, _ = run
    fused, tdoa, pdoa = f["fused"], f["tdoa_only"], f["pdoa_only"]
    # TDoA alone is an order of magnitude worse (the paper's point; its printed figure is a slip)
    assert tdoa["median_cm"] > 5 * fused["median_cm"], (tdoa, fused)
    # PDoA alone: no better in steady state, and far worse from a cold start (ambiguities)
    assert pdoa["median_cm"] >= 0.9 * fused["median_cm"]
    cold = f["cold_starts"]
    both = sum(cold[r]["both"]["within_5cm_at_5_pct"] for r in cold)
    phase = sum(cold[r]["pdoa"]["within_5cm_at_5_pct"] for r in cold)
    time_ = sum(cold[r]["tdoa"]["within_5cm_at_5_pct"] for r in cold)
    assert both >= phase + 60 and both >= time_ + 60, cold     # percentage points over three rooms
    assert cold["5x5"]["pdoa"]["median_at_5_cm"] > 4 * cold["5x5"]["both"]["median_at_5_cm"]


def test_accuracy_falls_with_aperture_and_antenna_count(run):
    _, f, _ = run
    ap = {k: v["median_cm"] for k, v in f["aperture"].items()}
    assert ap["1.0"] < ap["0.8"] < ap["0.6"] < ap["0.4"], ap
    assert ap["0.4"] > 2.5 * ap["1.0"], ap
    n = {k: v for k, v in f["antennas"].items()}
    bound = {k: v["tracker_bound_median_cm"] for k, v in n.items()}
    assert bound["6"] < bound["5"] < bound["4"], bound
    # the smoke run's 5 s runs are dominated by their cold starts: the antenna count's effect on the
    # tracking error is checked on quick-mode runs below


def test_quick_geometry_trends(tmp_path):
    """The geometry section alone at quick size (4 runs of 10 s per case, some 20 s): fewer antennas
    and a smaller aperture track worse, medians and p90s alike."""
    env = dict(os.environ)
    env.setdefault("NUMBA_CACHE_DIR", os.path.join(os.getcwd(), ".venv", "numba-cache"))
    proc = subprocess.run([sys.executable, "-m", "server.cli", "eval", "--quick", "--sections", "geometry",
                           "--out", str(tmp_path), "--json", "--no-progress"],
                          capture_output=True, text=True, timeout=600, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    f = json.loads(proc.stdout.strip().splitlines()[-1])
    n = {k: v["median_cm"] for k, v in f["antennas"].items()}
    n90 = {k: v["p90_cm"] for k, v in f["antennas"].items()}
    assert n["6"] < n["4"] and n90["6"] < n90["4"], f["antennas"]
    ap = {k: v["median_cm"] for k, v in f["aperture"].items()}
    assert ap["1.0"] < ap["0.8"] < ap["0.6"] < ap["0.4"], ap


def test_calibration_and_the_mac_do_their_jobs(run):
    _, f, _ = run
    cal = f["calibration"]
    assert cal["without"]["median_cm"] > 10 * cal["with"]["median_cm"], cal
    assert cal["with"]["median_cm"] < 1.5 * cal["unbiased"]["median_cm"], cal
    mac = f["mac"]
    assert mac["with"]["success_pct"] >= 99.5, mac
    assert mac["without"]["success_pct"] < 90.0, mac
    assert mac["with"]["success_pct"] > mac["without"]["success_pct"] + 10


def test_every_figure_at_or_above_its_bound(run):
    """Each median against the bound of its estimator's class. Left out: figures from fewer than
    100 errors (a smoke run's handful of oracle blinks), and bounds whose p90 exceeds 20 cm, where
    one blink says little and the room's walls (which no bound here knows) inform every estimator."""
    _, f, _ = run
    checked = 0
    for path, leaf in _leaves(f):
        b = leaf.get("bound_median_cm")
        if b is None or leaf.get("median_cm") is None or leaf.get("n", 0) < 100 \
                or (leaf.get("bound_p90_cm") or 0.0) > 20.0:
            continue
        # moving errors decorrelate within a second; a still tag's run is one draw of its average
        still = bool({"static", "range", "stop_and_go"} & set(path.split("/")))
        tol = 0.5 if still else 0.75
        assert leaf["median_cm"] >= tol * b, (path, leaf["median_cm"], b)
        checked += 1
    assert checked >= 30


def test_section2_and_baselines_are_physical(run):
    _, f, _ = run
    s2 = f["section2"]["systems"]
    # anchors around the room beat any single-vantage TWR; TDoA alone over 1 m is the worst
    assert s2["twr_diverse"]["median_cm"] < s2["twr_linear"]["median_cm"]
    assert s2["tdoa_linear"]["median_cm"] > max(v["median_cm"] for k, v in s2.items() if k != "tdoa_linear")
    assert s2["xrloc_filter"]["median_cm"] < s2["xrloc_oracle"]["median_cm"]
    # XRLoc's filter beats the AoA-L baseline by far, as in the paper (9.5x static, 11x moving)
    assert f["aoa_linear"]["median_cm"] > 4 * f["dynamic"]["median_cm"]


def test_report_tables_parse_and_plots_are_pngs(run):
    out, figs, stdout = run
    text = (out / "report.md").read_text(encoding="utf-8")
    tables = parse_tables(text)
    assert len(tables) >= 10
    numeric = 0
    for t in tables:
        for row in t[1:]:
            for cell in row[1:]:
                for part in cell.replace(",", " ").replace("/", " ").split():
                    try:
                        float(part)
                        numeric += 1
                    except ValueError:
                        pass
    assert numeric > 200
    plots = figs["meta"]["plots"]
    assert set(plots) >= {"accuracy_cdf.png", "microbenchmarks.png", "calibration_cdf.png", "range.png",
                          "heatmap.png", "mac.png"}
    for name in plots:
        data = (out / name).read_bytes()
        assert data[:8] == PNG_MAGIC and len(data) > 10_000, name
        assert f"]({name})" in text
    full = json.loads((out / "eval.json").read_text(encoding="utf-8"))
    assert len(full["static"]["cdf_m"]) == 201
    assert any(line.strip().startswith("static ") and "paper 1.5" in line for line in stdout.splitlines())


def test_parse_tables_rejects_a_ragged_table():
    with pytest.raises(ValueError):
        parse_tables("| a | b |\n|---|---|\n| 1 | 2 | 3 |\n")
    with pytest.raises(ValueError):
        parse_tables("| a | b |\n| 1 | 2 |\n")
    assert parse_tables("x\n| a | b |\n|---|---|\n| 1 | 2 |\n\ny") == [[["a", "b"], ["1", "2"]]]
