"""``xrloc replay`` as a user runs it: files and pipes in, JSONL fixes out."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from xrloc_core.geometry import paper_setup, setup_to_toml
from xrloc_core.measurement import write_jsonl
from xrloc_core.sim.blinks import simulate_track
from xrloc_core.sim.trajectory import figure_eight, static

XRLOC = [sys.executable, "-m", "server.cli"]


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    d = tmp_path_factory.mktemp("replay")
    setup = paper_setup((3.0, 3.0))
    (d / "array.toml").write_text(setup_to_toml(setup), encoding="utf-8")
    rng = np.random.default_rng(11)
    a, truth_a = simulate_track(setup, figure_eight((1.5, 1.6), (1.6, 1.0), 6.0, 4.0), rng,
                                rate_hz=100, duration_s=4.0, tag="a")
    b, truth_b = simulate_track(setup, static((2.1, 1.2)), rng, rate_hz=50, duration_s=4.0, tag="b")
    merged = sorted(a + b, key=lambda m: m.t)
    with open(d / "meas.jsonl", "w", encoding="utf-8") as fh:
        write_jsonl(merged, fh)
    truth = {("a", m.seq): p for m, p in zip(a, truth_a)} | {("b", m.seq): p for m, p in zip(b, truth_b)}
    return d, merged, truth


def run(*args, stdin=None):
    return subprocess.run(XRLOC + ["replay", *args], input=stdin, capture_output=True, text=True,
                          timeout=300, env=os.environ | {"PYTHONUNBUFFERED": "1"})


def read_fixes(text):
    return [json.loads(t) for t in text.splitlines() if t.strip()]


def test_replay_files_localizes_each_tag(recording):
    d, merged, truth = recording
    out = d / "fixes.jsonl"
    r = run("--array", str(d / "array.toml"), "--input", str(d / "meas.jsonl"), "--output", str(out))
    assert r.returncode == 0, r.stderr
    fixes = read_fixes(out.read_text(encoding="utf-8"))
    assert len(fixes) >= 0.99 * len(merged)
    assert {f["tag"] for f in fixes} == {"a", "b"}
    for f in fixes:
        assert set(f) >= {"tag", "seq", "t", "x", "y", "cov", "state", "p_static"}
        assert f["state"] in ("converging", "tracking", "lost")
        assert np.asarray(f["cov"]).shape == (2, 2)
    # the still tag is known to be still, the figure eight to move
    late_p = {tag: np.median([f["p_static"] for f in fixes if f["tag"] == tag and f["t"] > 2.0]) for tag in "ab"}
    assert late_p["b"] > 0.9 and late_p["a"] < 0.1, late_p
    # one line per tag with the noise estimate (simulated with the declared noise)
    for tag in "ab":
        line = next(t for t in r.stderr.splitlines() if t.startswith(f"xrloc replay: tag {tag}:"))
        scale = [float(w[:-1]) for w in line.split() if w.endswith("x") and w[:-1].replace(".", "").isdigit()]
        assert len(scale) == 2 and all(0.8 < s < 1.3 for s in scale), line
    # the second half of the run, after convergence: centimetre level (strict figures live in tests/sim)
    late = [f for f in fixes if f["t"] > 2.0]
    err = [np.hypot(f["x"] - truth[f["tag"], f["seq"]][0], f["y"] - truth[f["tag"], f["seq"]][1]) for f in late]
    assert np.median(err) < 0.03, np.median(err)
    assert np.percentile(err, 90) < 0.08


def test_replay_is_reproducible_and_pipes(recording):
    d, _, _ = recording
    text = (d / "meas.jsonl").read_text(encoding="utf-8")
    r1 = run("--array", str(d / "array.toml"), "--input", "-", "--output", "-", stdin=text)
    r2 = run("--array", str(d / "array.toml"), "--input", "-", "--output", "-", stdin=text)
    assert r1.returncode == 0, r1.stderr
    assert r1.stdout == r2.stdout and r1.stdout.count("\n") > 100
    r3 = run("--array", str(d / "array.toml"), "--input", "-", "--output", "-", "--seed", "5", stdin=text)
    assert r3.stdout != r1.stdout  # the seed really reaches the filters


def test_malformed_line_stops_with_its_number_or_is_skipped(recording):
    d, _, _ = recording
    lines = (d / "meas.jsonl").read_text(encoding="utf-8").splitlines()[:60]
    lines[40] = '{"tag": "a", "seq": 3, "t": 1.0, "toa": [1, 2], "phase": [0, 0]}'
    text = "\n".join(lines) + "\n"
    r = run("--array", str(d / "array.toml"), "--input", "-", "--output", "-", stdin=text)
    assert r.returncode == 2
    assert "line 41" in r.stderr and "toa" in r.stderr
    # a failed run to a file leaves neither a partial output nor its temporary file
    (d / "in.jsonl").write_text(text, encoding="utf-8")
    r = run("--array", str(d / "array.toml"), "--input", str(d / "in.jsonl"), "--output", str(d / "out.jsonl"))
    assert r.returncode == 2
    assert not [p.name for p in d.iterdir() if "out.jsonl" in p.name]
    r = run("--array", str(d / "array.toml"), "--input", "-", "--output", "-", "--skip-bad", stdin=text)
    assert r.returncode == 0
    assert "skipped 1 malformed line" in r.stderr
    assert len(read_fixes(r.stdout)) >= 55


def test_output_to_a_fifo_is_written_in_place_and_a_symlink_followed(recording, tmp_path):
    import stat
    import threading

    d, merged, _ = recording
    fifo = tmp_path / "fixes.fifo"
    os.mkfifo(fifo)
    link = tmp_path / "out.jsonl"
    link.symlink_to(fifo)
    got: list[str] = []

    def read():
        with open(fifo, encoding="utf-8") as fh:
            got.append(fh.read())

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    r = run("--array", str(d / "array.toml"), "--input", str(d / "meas.jsonl"), "--output", str(link))
    reader.join(30)
    assert r.returncode == 0, r.stderr
    assert stat.S_ISFIFO(os.lstat(fifo).st_mode) and link.is_symlink()  # neither replaced by a file
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fixes.fifo", "out.jsonl"]
    assert len(read_fixes(got[0])) >= 0.99 * len(merged)


def test_bad_array_file_names_the_key(tmp_path):
    (tmp_path / "a.toml").write_text("[array]\nantennas = [[0,0,0]]\n[room]\nmin=[0,0]\nmax=[1,1]\n",
                                     encoding="utf-8")
    r = run("--array", str(tmp_path / "a.toml"), "--input", "-", "--output", "-", stdin="")
    assert r.returncode == 2 and "array.antennas" in r.stderr
