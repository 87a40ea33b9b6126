"""The calibration file: TOML and mapping round trips, atomic writes, refusals."""

from __future__ import annotations

import json
import math
import os
import tomllib

import numpy as np
import pytest

from xrloc_core.calibration import (SCHEMA_VERSION, Calibration, calibration_from_mapping, calibration_from_toml,
                                    calibration_to_mapping, calibration_to_toml, load_calibration, read_calibration,
                                    save_calibration, solve_calibration)
from xrloc_core.errors import CalibrationError
from xrloc_core.geometry import ArrayGeometry
from xrloc_core.sim.bias import random_bias

from .test_calibration import FIVE, SETUP, simulate_points


@pytest.fixture(scope="module")
def cal() -> Calibration:
    rng = np.random.default_rng(21)
    samples = simulate_points(random_bias(SETUP.array.n, rng), FIVE, rng, blinks=60)
    # A missing receiver at one point exercises the NaN entries of the file.
    s = samples[4]
    phase = s.phase.copy()
    phase[:, 0] = np.nan
    samples[4] = type(s)("Küche \"Ost\"", s.position, s.toa, phase)
    return solve_calibration(SETUP, samples, created_utc="2026-12-13T12:00:00Z")


def _assert_same(a: Calibration, b: Calibration) -> None:
    for name in ("alpha", "beta", "gamma", "delta"):
        np.testing.assert_allclose(getattr(a.bias, name), getattr(b.bias, name), rtol=1e-12, atol=1e-20)
    assert a.reference == b.reference and a.fingerprint == b.fingerprint and a.created_utc == b.created_utc
    assert a.warnings == b.warnings
    assert [p.name for p in a.points] == [p.name for p in b.points]
    for p, q in zip(a.points, b.points):
        assert p.position == pytest.approx(q.position) and p.n_blinks == q.n_blinks
        np.testing.assert_allclose(p.phase_residual_rad, q.phase_residual_rad, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(p.toa_residual_s, q.toa_residual_s, rtol=1e-12, atol=1e-24)
    np.testing.assert_allclose(a.phase_rms_rad, b.phase_rms_rad, rtol=1e-12)
    np.testing.assert_allclose(a.gamma_std, b.gamma_std, rtol=1e-12)
    np.testing.assert_allclose(a.beta_std, b.beta_std, rtol=1e-9)
    assert a.predicted_position_error_m == pytest.approx(b.predicted_position_error_m, rel=1e-12)
    assert a.predicted_phase_error_rad == pytest.approx(b.predicted_phase_error_rad, rel=1e-12)


def test_toml_round_trip_keeps_everything(cal):
    text = calibration_to_toml(cal)
    doc = tomllib.loads(text)
    assert doc["schema"] == SCHEMA_VERSION and doc["array_fingerprint"] == SETUP.array.fingerprint()
    assert doc["receivers"]["gamma"] == pytest.approx(list(cal.bias.gamma))
    assert math.isnan(doc["points"][4]["phase_residual_deg"][0])
    _assert_same(calibration_from_toml(text, SETUP.array), cal)


def test_mapping_round_trip_through_json_text(cal):
    # The daemon keeps calibrations as text in SQLite; JSON must carry the mapping too.
    text = json.dumps(calibration_to_mapping(cal))
    _assert_same(calibration_from_mapping(json.loads(text), SETUP.array), cal)


def test_file_holds_released_code_units_and_si(cal):
    doc = tomllib.loads(calibration_to_toml(cal))
    a, b, g, d = cal.bias.to_deg_mm()
    np.testing.assert_allclose(doc["receivers"]["beta_deg_per_mm_gamma"], b)
    np.testing.assert_allclose(doc["receivers"]["delta_ns"], d * 1e9)
    np.testing.assert_allclose(doc["si"]["beta_rad_per_m_gamma"], cal.bias.beta)
    # Everything in [receivers] is in hardware range: degrees per mm**gamma, not radians per metre.
    assert np.all(np.array(b) < 2.0)


def test_save_is_atomic_utf8_and_load_returns_the_bias(cal, tmp_path):
    path = tmp_path / "cal.toml"
    path.write_text("old content", encoding="utf-8")
    save_calibration(path, cal)
    assert os.listdir(tmp_path) == ["cal.toml"]  # no temporary file left behind
    raw = path.read_bytes()
    assert "Küche".encode("utf-8") in raw
    bias = load_calibration(str(path), SETUP.array)
    np.testing.assert_allclose(bias.beta, cal.bias.beta, rtol=1e-12)
    _assert_same(read_calibration(path, SETUP.array), cal)


def test_failed_save_keeps_the_old_file(cal, tmp_path, monkeypatch):
    path = tmp_path / "cal.toml"
    save_calibration(path, cal)
    before = path.read_bytes()

    def boom(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "fsync", boom)
    with pytest.raises(OSError):
        save_calibration(path, cal)
    assert path.read_bytes() == before
    assert os.listdir(tmp_path) == ["cal.toml"]


def test_calibration_for_another_array_is_refused(cal, tmp_path):
    path = tmp_path / "cal.toml"
    save_calibration(path, cal)
    ants = SETUP.array.antennas.copy()
    ants[3, 0] += 0.01
    with pytest.raises(CalibrationError, match="made for array .* recalibrate"):
        load_calibration(path, ArrayGeometry(ants))
    with pytest.raises(CalibrationError, match="made for array"):
        load_calibration(path, ArrayGeometry(SETUP.array.antennas, 3993.6e6))


def _edited(cal, edit):
    doc = calibration_to_mapping(cal)
    edit(doc)
    return doc


@pytest.mark.parametrize("edit,match", [
    (lambda d: d.update(schema=SCHEMA_VERSION + 1), "not supported"),
    (lambda d: d.update(kind="something-else"), "not an xrloc calibration"),
    (lambda d: d.pop("array_fingerprint"), "missing 'array_fingerprint'"),
    (lambda d: d["receivers"].update(gamma=[0.9] * 5), "list of 6 numbers"),
    (lambda d: d["receivers"].update(gamma=[0.9] * 5 + ["x"]), "list of 6 numbers"),
    (lambda d: d["receivers"]["gamma"].__setitem__(1, -0.5), "gamma must be positive"),
    (lambda d: d["receivers"]["alpha_deg"].__setitem__(1, float("nan")), "finite"),
    (lambda d: d["receivers"]["beta_deg_per_mm_gamma"].__setitem__(1, 0.5), r"\[si\] beta disagrees"),
    (lambda d: d.update(reference=9), "does not exist"),
    (lambda d: d["receivers"]["alpha_deg"].__setitem__(d["reference"], 3.0), "must have alpha = 0"),
])
def test_corrupt_or_edited_files_are_refused(cal, edit, match):
    with pytest.raises(CalibrationError, match=match):
        calibration_from_mapping(_edited(cal, edit), SETUP.array)


def test_hand_edited_receivers_table_is_accepted_without_si(cal):
    def edit(d):
        d.pop("si")
        d["receivers"]["beta_deg_per_mm_gamma"][1] = 0.5
    out = calibration_from_mapping(_edited(cal, edit), SETUP.array)
    assert out.bias.to_deg_mm()[1][1] == pytest.approx(0.5)


def test_unreadable_files_are_refused_clearly(tmp_path):
    with pytest.raises(CalibrationError, match="not found"):
        load_calibration(tmp_path / "missing.toml", SETUP.array)
    bad = tmp_path / "bad.toml"
    bad.write_text("schema = = 1\n", encoding="utf-8")
    with pytest.raises(CalibrationError, match="not valid TOML"):
        load_calibration(bad, SETUP.array)
    latin = tmp_path / "latin.toml"
    latin.write_bytes(b'name = "K\xfcche"\n')
    with pytest.raises(CalibrationError, match="cannot read"):
        load_calibration(latin, SETUP.array)
