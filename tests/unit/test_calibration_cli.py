"""``xrloc calibrate`` end to end on files: the contract, the report, and failures that write nothing."""

from __future__ import annotations

import json

import numpy as np
import pytest

from server import cli
from xrloc_core.calibration import load_calibration
from xrloc_core.geometry import setup_to_toml
from xrloc_core.measurement import Measurement
from xrloc_core.sim.bias import random_bias
from xrloc_core.sim.blinks import simulate_blinks

from .test_calibration import FIVE, SETUP, field_error_deg


@pytest.fixture
def only_calibrate(monkeypatch):
    # The real entry point and its error handling, without importing every other subcommand.
    monkeypatch.setattr(cli, "COMMANDS", {"calibrate": cli.COMMANDS["calibrate"]})


def _write_inputs(tmp_path, points, blinks=60, seed=0):
    rng = np.random.default_rng(seed)
    bias = random_bias(SETUP.array.n, rng)
    (tmp_path / "array.toml").write_text(setup_to_toml(SETUP), encoding="utf-8")
    lines, seq = [], 0
    for k, (x, y) in enumerate(points):
        toa, ph = simulate_blinks(SETUP, np.tile([x, y], (blinks, 1)), rng, bias=bias)
        for b in range(blinks):
            lines.append(json.dumps(Measurement("t1", seq % 256, 0.01 * seq, toa[b], ph[b], f"p{k}").to_json()))
            seq += 1
    (tmp_path / "cal.jsonl").write_text("\n".join(lines) + "\n", encoding="utf-8")
    table = "".join(f"p{k} = [{x}, {y}, 0.0]\n" for k, (x, y) in enumerate(points))
    (tmp_path / "points.toml").write_text("[points]\n" + table, encoding="utf-8")
    return bias


def _args(tmp_path, *extra):
    return ["calibrate", "--array", str(tmp_path / "array.toml"), "--input", str(tmp_path / "cal.jsonl"),
            "--points", str(tmp_path / "points.toml"), "--output", str(tmp_path / "out.toml"), *extra]


def test_calibrate_writes_a_calibration_the_replay_can_load(tmp_path, capsys, only_calibrate):
    bias = _write_inputs(tmp_path, FIVE)
    assert cli.main(_args(tmp_path)) == 0
    out = capsys.readouterr().out
    assert "phase residual" in out and "predicted localization error" in out and "reference receiver 2" in out
    for k in range(5):
        assert f"\np{k} " in out
    est = load_calibration(str(tmp_path / "out.toml"), SETUP.array)
    assert field_error_deg(bias, est, 2) < 2.0


def test_bad_geometry_fails_with_advice_and_writes_nothing(tmp_path, capsys, only_calibrate):
    _write_inputs(tmp_path, [(0.7, 1.0), (0.8, 1.1), (1.4, 2.6)])
    assert cli.main(_args(tmp_path)) == 2
    err = capsys.readouterr().err
    assert "xrloc calibrate:" in err and "poor calibration" in err and "apart" in err and "add a point" in err
    assert not (tmp_path / "out.toml").exists()


def test_unknown_point_label_and_bad_points_file_are_reported(tmp_path, capsys, only_calibrate):
    _write_inputs(tmp_path, FIVE)
    (tmp_path / "points.toml").write_text("[points]\np0 = [0.7, 1.0, 0.0]\n", encoding="utf-8")
    assert cli.main(_args(tmp_path)) == 2
    assert "'p1', which is not among the surveyed points" in capsys.readouterr().err
    (tmp_path / "points.toml").write_text("[points]\np0 = [0.7, 'x']\n", encoding="utf-8")
    assert cli.main(_args(tmp_path)) == 2
    assert "points.p0" in capsys.readouterr().err
    assert not (tmp_path / "out.toml").exists()


def test_malformed_lines_stop_the_run_unless_skipped(tmp_path, capsys, only_calibrate):
    _write_inputs(tmp_path, FIVE)
    path = tmp_path / "cal.jsonl"
    lines = path.read_text(encoding="utf-8").splitlines()
    lines.insert(3, '{"tag": "t1", "seq": 1, "t": 0.0, "toa": [1, 2], "phase": []}')
    lines.insert(7, "not json")
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    assert cli.main(_args(tmp_path)) == 2
    assert "line 4" in capsys.readouterr().err
    assert not (tmp_path / "out.toml").exists()
    assert cli.main(_args(tmp_path, "--skip-bad")) == 0
    assert "skipped 2 malformed line(s)" in capsys.readouterr().err
    assert (tmp_path / "out.toml").exists()
