"""The pieces of ``xrloc eval`` (xrloc_core.evaluation): layouts, baseline systems, the board, the
testbed's bias, the bound with given information, the plan and the pooling."""

from __future__ import annotations

import math

import numpy as np
import pytest

from xrloc_core import evaluation as ev
from xrloc_core.bound import WhiteAcceleration, fisher_information, track_bound
from xrloc_core.geometry import paper_setup
from xrloc_core.model import expected_phase, expected_toa
from xrloc_core.sim import testbed
from xrloc_core.sim.bias import random_bias

SETUP = paper_setup()


def test_coprime_offsets_are_the_textbook_arrays():
    assert np.allclose((ev.coprime_offsets(3, 4) + 0.5) * 9, [0, 3, 4, 6, 8, 9])
    assert np.allclose((ev.coprime_offsets(2, 3) + 0.5) * 4, [0, 2, 3, 4])
    with pytest.raises(ValueError):
        ev.coprime_offsets(2, 4)


def test_layouts_keep_the_line_and_centre():
    line = ev.array_line(SETUP)
    assert np.allclose(line.centre, [1.5, 0.0, 0.0]) and line.aperture == pytest.approx(1.0)
    assert np.allclose(line.normal, [0.0, 1.0])
    s = ev.layout_setup(SETUP, ("uniform", 4, 0.6))
    xs = s.array.antennas[:, 0]
    assert np.allclose(xs, 1.5 + np.linspace(-0.3, 0.3, 4)) and np.all(s.array.antennas[:, 1:] == 0)
    c = ev.layout_setup(SETUP, ("coprime", 6, 1.0)).array.antennas[:, 0]
    assert np.allclose(c, 1.0 + np.array([0, 3, 4, 6, 8, 9]) / 9)
    assert ev.layout_setup(SETUP, ("base",)) is SETUP
    r = ev.range_setup(SETUP)
    assert r.room.min == (-1.5, 0.0) and r.room.max == (4.5, 6.0)


@pytest.mark.parametrize("name", ["twr_diverse", "twr_linear", "tdoa_linear", "aoa_linear", "aoa_diverse", "fusion"])
def test_baseline_information_matches_the_numeric_jacobian(name):
    s = ev.baseline_systems(SETUP)[name]
    p = np.array([[1.1, 1.7], [2.4, 0.9]])
    z = s.simulate(p, np.random.default_rng(1))
    r0, jac = s.residuals(z, p)
    h = 1e-6
    for ax in range(2):
        dp = p.copy()
        dp[:, ax] += h
        r1, _ = s.residuals(z, dp)
        assert np.allclose((r1 - r0) / h, jac[:, :, ax], rtol=1e-4, atol=1e-3)
    info = s.information(p)
    assert np.allclose(info, np.einsum("mri,mrk->mik", jac, jac))
    # cost agrees with the residuals (both are -2 log L up to a constant)
    c = s.cost(z, p)
    assert np.allclose(np.diag(c), (r0 ** 2).sum(axis=1))


def test_baseline_ml_reaches_its_crlb_where_the_likelihood_is_smooth():
    """The fusion's per-blink ML error spread matches its single-blink CRLB at one point."""
    s = ev.baseline_systems(SETUP)["fusion"]
    p = np.tile([[1.3, 1.8]], (600, 1))
    est = s.locate(s.simulate(p, np.random.default_rng(2)), SETUP.room)
    cov = np.cov((est - p).T)
    crlb = np.linalg.inv(s.information(p[:1])[0])
    assert np.trace(cov) == pytest.approx(np.trace(crlb), rel=0.2)
    assert np.abs(np.mean(est - p, axis=0)).max() < 0.005


def test_board_adds_the_slab_excess():
    m = testbed.blinks(SETUP, testbed.static(SETUP, np.random.default_rng(0), 0.05, point=(1.5, 2.0)),
                       np.random.default_rng(0), 100.0, miss_prob=0.0, nlos_prob=0.0)
    out = ev._board(SETUP, m.meas, m.pos)
    d_toa = out[0].toa - m.meas[0].toa
    # receiver 2 and 3 (x = 1.4, 1.6) see the tag nearly at normal incidence: t (sqrt(eps) - 1)
    assert d_toa[2] * 299_792_458.0 == pytest.approx(0.025 * (math.sqrt(2.0) - 1.0), rel=0.01)
    assert np.all(np.diff(d_toa[:3]) < 0) and np.all(np.diff(d_toa[3:]) > 0)  # grows off broadside


def test_testbed_bias_follows_the_model():
    bias = random_bias(6, np.random.default_rng(3))
    track = testbed.static(SETUP, np.random.default_rng(4), 0.5, point=(0.9, 2.2))
    clean = testbed.blinks(SETUP, track, np.random.default_rng(5), 100.0, miss_prob=0.0, nlos_prob=0.0,
                           noise_scale=0.0)
    biased = testbed.blinks(SETUP, track, np.random.default_rng(5), 100.0, miss_prob=0.0, nlos_prob=0.0,
                            noise_scale=0.0, bias=bias)
    p = np.array([[0.9, 2.2, 0.0]])
    want_ph = (expected_phase(p, SETUP.array.antennas, SETUP.array.wavelength_m, bias)
               - expected_phase(p, SETUP.array.antennas, SETUP.array.wavelength_m))[0]
    got_ph = np.angle(np.exp(1j * (biased.meas[0].phase - clean.meas[0].phase)))
    assert np.allclose(got_ph, np.angle(np.exp(1j * want_ph)), atol=1e-9)
    want_t = (expected_toa(p, SETUP.array.antennas, bias) - expected_toa(p, SETUP.array.antennas))[0]
    assert np.allclose(biased.meas[0].toa - clean.meas[0].toa, want_t, atol=16e-12)  # one DW1000 tick
    with pytest.raises(ValueError):
        testbed.blinks(SETUP, track, np.random.default_rng(5), 100.0, bias=random_bias(4, np.random.default_rng(1)))


def test_track_bound_with_given_information_is_the_same_tracker():
    t = np.arange(200) / 100.0
    pos = np.column_stack([1.0 + 0.5 * t, 1.5 + 0.0 * t])
    vel = np.tile([0.5, 0.0], (200, 1))
    a = track_bound(SETUP, t, pos, vel, WhiteAcceleration(1.0))
    b = track_bound(SETUP, t, pos, vel, WhiteAcceleration(1.0), information=fisher_information(SETUP, pos))
    assert a.median_m == b.median_m and np.allclose(a.cov_m2, b.cov_m2)
    c = track_bound(SETUP, t, pos, vel, WhiteAcceleration(1.0), information=4 * fisher_information(SETUP, pos))
    assert c.median_m < a.median_m
    with pytest.raises(ValueError):
        track_bound(SETUP, t, pos, vel, WhiteAcceleration(1.0), information=np.zeros((3, 2, 2)))


def test_single_channel_bound_drops_the_other_channel():
    both = ev._bound_noise(SETUP, 1.0, "both")
    tdoa = ev._bound_noise(SETUP, 1.0, "tdoa")
    p = np.array([[1.5, 2.0]])
    jb = fisher_information(SETUP, p, noise=both)
    jt = fisher_information(SETUP, p, noise=tdoa)
    jp = fisher_information(SETUP, p, noise=ev._bound_noise(SETUP, 1.0, "pdoa"))
    assert np.allclose(jt + jp, jb, rtol=1e-9)
    assert np.trace(jt[0]) < np.trace(jp[0]) / 100


def test_run_case_is_seeded_and_pairs_its_draws():
    case = ev.Case("t", "ou", ev.OU_ARGS, 3.0, draw="x")
    a = ev.run_case(case, 100_001)
    b = ev.run_case(case, 100_001)
    assert np.array_equal(a.errors, b.errors) and len(a.errors) > 150
    pdoa = ev.run_case(ev.Case("t", "ou", ev.OU_ARGS, 3.0, draw="x", channels="pdoa"), 100_001)
    # the same blinks (paired), one channel removed: the bounds differ, the count of blinks does not
    assert len(pdoa.bound_mean) >= len(a.bound_mean) - 100
    assert np.median(a.errors) < 0.05


def test_plan_scales_and_dedupes():
    cfg = ev.mode_config("quick", 0.5)
    tasks = ev.plan(cfg, ["geometry"])
    cases = {t.key[1] for t in tasks}
    # aperture 1.0, 6 antennas and the uniform 6-antenna layout are the module itself (the fused
    # case), 4 antennas and the uniform 4-antenna layout one case
    assert len(cases) == len(ev.APERTURES) + len(ev.ANTENNAS) + len(ev.LAYOUTS) - 3
    assert ev.FUSED in cases
    assert all(t.kwargs["duration_share"] == 0.25 for t in tasks)
    assert [t.cost for t in tasks] == sorted((t.cost for t in tasks), reverse=True)
    mac = ev.plan(ev.mode_config("quick", 0.25), ["mac"])
    assert {t.key[1] for t in mac} == {10}, "a 30 s run of 1000 tags would measure onboarding only"
    assert {t.key[1] for t in ev.plan(ev.mode_config("quick"), ["mac"])} == {10, 1000}
    with pytest.raises(ValueError):
        ev.plan(cfg, ["nope"])
    with pytest.raises(ValueError):
        ev.mode_config("quick", 0.0)


def test_figures_pool_errors_and_bounds():
    e = np.linspace(0.0, 0.1, 1001)
    cov = np.tile(np.eye(2) * 1e-4, (10, 1, 1))
    f = ev.figures(e, np.zeros((10, 2)), cov, cov * 4, paper="static")
    assert f["median_cm"] == pytest.approx(5.0) and f["p90_cm"] == pytest.approx(9.0)
    # |e| of a 2-D normal with sigma 1 cm: median sqrt(2 ln 2) = 1.177 cm
    assert f["tracker_bound_median_cm"] == pytest.approx(1.177, rel=0.03)
    assert f["crlb_median_cm"] == pytest.approx(2.355, rel=0.03)
    assert f["bound_median_cm"] == f["tracker_bound_median_cm"]
    assert ev.figures(e, None, None, cov, single_blink=True)["bound_median_cm"] == pytest.approx(1.177, rel=0.03)
    assert f["paper_median_cm"] == 1.5 and len(f["cdf_m"]) == 201


def test_mac_per_tag_series_agree_with_the_totals():
    r = ev.mac_run(4, 100.0, 6.0, mac=False, seed=2, bins=6)
    assert set(r["per_tag_over_time"]) == set(r["per_tag"])
    for name, series in r["per_tag_over_time"].items():
        vals = [v for v in series if v is not None]
        assert len(vals) == 6
        assert np.mean(vals) == pytest.approx(r["per_tag"][name], abs=2.0)


def test_a_user_array_moves_every_case():
    from dataclasses import replace

    from xrloc_core.geometry import ArrayGeometry

    base = paper_setup((4.0, 4.0), 5, 0.8)
    geo = ev.geometry_cases(base)
    assert geo["antennas/5"].layout == ("base",)           # five antennas over its own 0.8 m: the array itself
    assert geo["aperture/1.0"].layout == ("uniform", 6, 1.0)
    assert ev.cold_rooms(base) == ((4.0, 4.0),)
    assert ev.range_possible(base)
    r = ev.run_case(geo["antennas/4"], 100_000, base=base, duration_share=0.1)
    assert len(r.errors) > 100 and np.median(r.errors) < 0.2   # 4 antennas over 0.8 m, 2 s from a cold start
    standing = replace(base, array=ArrayGeometry(base.array.antennas[:, [1, 0, 2]]))   # along the y axis
    assert not ev.range_possible(standing)
    assert not any(t.key[1].range_m for t in ev.plan(ev.mode_config("quick", 0.25), ["range"], standing))


def test_eval_command_refuses_bad_options_before_computing(tmp_path, capsys):
    from server.cli import main

    assert main(["eval", "--out", str(tmp_path), "--sections", "accuracy,nope"]) == 2
    assert "unknown nope" in capsys.readouterr().err
    assert main(["eval", "--out", str(tmp_path), "--scale", "2"]) == 2
    assert main(["eval", "--out", str(tmp_path), "--config", str(tmp_path / "missing.toml"),
                 "--sections", "geometry"]) == 2
    assert "missing.toml" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())
