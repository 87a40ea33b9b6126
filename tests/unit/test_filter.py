"""The particle filter: kernels vs the numpy twin on the same draws, reproducibility, state
handling (gaps, late blinks, missing receivers), adaptive count, divergence recovery, threads."""

from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from tests.naive import reference_step
from xrloc_core.filter import FilterParams, TagFilter, _scratch
from xrloc_core.geometry import paper_setup
from xrloc_core.kernels import pf, reference
from xrloc_core.kernels.rng import _fill_normal, _fill_uniform, seed_state
from xrloc_core.likelihood import log_likelihood
from xrloc_core.measurement import STATES, Measurement
from xrloc_core.model import HardwareBias
from xrloc_core.sim.blinks import simulate_blinks, simulate_track
from xrloc_core.sim.trajectory import static, walk

SETUP = paper_setup((3.0, 3.0))


def track(seed, seconds=2.0, path=None, **kw):
    rng = np.random.default_rng(seed)
    path = path or walk(SETUP.room, rng, seconds + 1)
    return simulate_track(SETUP, path, rng, duration_s=seconds, **kw)


def run(f, meas):
    return [f.update(m) for m in meas]


def err(fix, truth):
    return math.hypot(fix.x - truth[0], fix.y - truth[1])


# -- kernels against the numpy twin, same inputs and draws ---------------------------------------

def snapshot(f):
    n = f.n_particles
    return [a.copy() for a in (f._px, f._py, f._vx, f._vy, f._mo, f._logw, f._pv)], n, f._rs.copy()


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_step_kernel_equals_numpy_reference(seed):
    meas, _ = track(seed, 1.5)
    f = TagFilter(SETUP, seed=seed)
    f.update(meas[0])
    compared = resampled = guided = same_n = 0
    for k, m in enumerate(meas[1:100], start=1):
        arrays, n, rs = snapshot(f)
        st = f._st.copy()                      # the last step's results: the guided step starts there
        lp = f._lp.copy()
        guide = bool(pf._guide_ok(f._bk, f._fp))   # the decision the kernel takes
        dt = m.t - f._t_last
        f.update(m)
        if f.reseeds:
            break
        ma = f._ma
        n_ref = reference_step(*arrays, n, dt, guide, rs, f._fp, ma.tag_z, ma.ants, ma.kwave, ma.alpha,
                               ma.beta, ma.gamma, ma.delta_m, f._rho, f._ph, f._vt, f._vp, lp, st)
        # same moments (the kernels' polynomial sine and bias series differ by < 1e-6 rad)
        np.testing.assert_allclose(st[[pf.ST_X, pf.ST_Y]], f._st[[pf.ST_X, pf.ST_Y]], atol=1e-6)
        np.testing.assert_allclose(st[[pf.ST_VX, pf.ST_VY]], f._st[[pf.ST_VX, pf.ST_VY]], atol=1e-4)
        for i in (pf.ST_CXX, pf.ST_CYY, pf.ST_CVXX, pf.ST_PV, pf.ST_SXX, pf.ST_SYY):
            assert st[i] == pytest.approx(f._st[i], rel=1e-3, abs=1e-12), (k, i)
        # cross terms to 1e-3 of the scale of their axes
        for i, a, b in ((pf.ST_CXY, pf.ST_CXX, pf.ST_CYY), (pf.ST_CXU, pf.ST_CXX, pf.ST_CVXX),
                        (pf.ST_SXY, pf.ST_SXX, pf.ST_SYY)):
            assert st[i] == pytest.approx(f._st[i], abs=1e-3 * math.sqrt(st[a] * st[b]) + 1e-15), (k, i)
        np.testing.assert_allclose(st[[pf.ST_SX, pf.ST_SY]], f._st[[pf.ST_SX, pf.ST_SY]], atol=1e-6)
        assert st[pf.ST_GUIDED] == f._st[pf.ST_GUIDED]
        assert st[pf.ST_NIS] == pytest.approx(f._st[pf.ST_NIS], rel=1e-4, abs=1e-6)
        assert st[pf.ST_FULL] == pytest.approx(f._st[pf.ST_FULL], rel=1e-4, abs=1e-6)
        for i in (pf.ST_ESS, pf.ST_P_STATIC, pf.ST_RHO_T, pf.ST_RHO_P, pf.ST_BETA):
            assert st[i] == pytest.approx(f._st[i], rel=1e-3, abs=1e-9), i
        assert st[pf.ST_RESAMPLED] == f._st[pf.ST_RESAMPLED]
        compared += 1
        # a rounding difference may move a few resampling boundaries, and with them a KLD cell
        assert abs(st[pf.ST_BINS] - f._st[pf.ST_BINS]) <= 2
        if n_ref != f.n_particles:
            continue
        same_n += 1
        assert np.array_equal(rs, f._rs)  # both consumed the same draws (8 per kept particle to roughen)
        same = np.abs(arrays[0][:n_ref] - f._px[:n_ref]) < 1e-6
        assert same.mean() > 0.97
        np.testing.assert_array_equal(arrays[4][:n_ref][same], f._mo[:n_ref][same])
        resampled += int(st[pf.ST_RESAMPLED])
        guided += guide
    assert compared >= 90 and resampled >= 10 and guided >= 60 and same_n >= 0.9 * compared


def _cloud(rng, n):
    px, py = rng.uniform(-0.2, 3.2, (2, n))  # roughening may push particles past the walls
    vx, vy = rng.normal(0, 1.5, (2, n))
    mo = rng.integers(0, pf.NREG, n).astype(float)
    vx *= mo > 0
    vy *= mo > 0
    return [px, py, vx, vy, mo, np.zeros(n)]


@pytest.mark.parametrize("h", [0.002, 0.01, 0.1])
def test_predict_kernel_equals_numpy(h):
    rng = np.random.default_rng(3)
    n = 500
    f = TagFilter(SETUP, seed=0)
    fp = f._fp.copy()
    za = rng.normal(size=2 * n + 2)
    um = rng.random(3 * n)
    a = _cloud(rng, n)
    b = [x.copy() for x in a]
    mats = np.zeros((4, pf.NREG, pf.NREG))
    pf._transitions(fp, h, mats, np.zeros(pf.ST_SIZE))
    np.testing.assert_allclose(mats[0], reference.transitions(fp, h), atol=1e-12)
    pf._predict(*a, n, h, za, um, fp, mats[0])
    reference.predict(*b, h, za, um, fp, reference.transitions(fp, h))
    for x, y in zip(a, b):
        np.testing.assert_allclose(x, y, rtol=0, atol=1e-11)
    assert np.all(np.hypot(a[2], a[3]) <= fp[pf.FP_V_MAX] + 1e-12)
    assert np.all((a[0] >= fp[pf.FP_XMIN]) & (a[0] <= fp[pf.FP_XMAX]))
    still = a[4] == 0
    np.testing.assert_array_equal(a[2][still], 0.0)


def test_guided_predict_and_linearisation_equal_numpy():
    from xrloc_core.likelihood import pack_measurement
    rng = np.random.default_rng(5)
    f = TagFilter(SETUP, seed=0)
    fp = f._fp.copy()
    ma = f._ma
    truth = np.array([2.1, 1.7])
    toa, ph = simulate_blinks(SETUP, truth[None], rng)
    toa[0, 3] += 1.0e-9  # one NLOS receiver: left out of the linearisation
    rho, phv, vt, vp, _, _ = pack_measurement(toa[0], ph[0], 6)
    w = np.linalg.inv(np.array([[4e-4, 1e-4], [1e-4, 9e-4]]))
    start = truth + [0.012, -0.02]
    lin = np.zeros(pf.NREG * pf.NREG)
    ok = pf._linearise(*start, w[0, 0], w[0, 1], w[1, 1], ma.tag_z, ma.ants, ma.kwave, ma.alpha, ma.beta,
                       ma.gamma, ma.delta_m, rho, phv, vt, vp, f._lp, fp, lin, np.zeros((6, 6)))
    want = reference.linearise(*start, w, ma.tag_z, ma.ants, ma.kwave, ma.alpha, ma.beta, ma.gamma, ma.delta_m,
                               rho, phv, vt, vp, f._lp, fp)
    assert ok and want is not None
    np.testing.assert_allclose(lin[:5], want, rtol=1e-6, atol=1e-9)
    # the likelihood's mean is near the truth and its information near the Fisher information
    from xrloc_core.bound import fisher_information
    fisher = fisher_information(SETUP, truth[None], available=np.arange(6)[None] != 3)[0]
    assert np.linalg.norm(lin[:2] - truth) < 0.1
    assert lin[2] == pytest.approx(fisher[0, 0], rel=0.05) and lin[4] == pytest.approx(fisher[1, 1], rel=0.05)
    # too far from the prediction: refused
    far = np.zeros(pf.NREG * pf.NREG)
    assert not pf._linearise(*(truth + [0.5, 0.5]), 1e8, 0.0, 1e8, ma.tag_z, ma.ants, ma.kwave, ma.alpha, ma.beta,
                             ma.gamma, ma.delta_m, rho, phv, vt, vp, f._lp, fp, far, np.zeros((6, 6)))
    # the guided predict against its twin, from a cloud around the prediction
    n = 400
    cloud = _cloud(rng, n)
    cloud[0] = truth[0] + rng.normal(0, 0.02, n)
    cloud[1] = truth[1] + rng.normal(0, 0.03, n)
    logw = np.full(n, -math.log(n))
    za = rng.normal(size=2 * n + 2)
    um = rng.random(3 * n)
    cum = reference.transitions(fp, 0.01)
    a = [x.copy() for x in cloud]
    b = [x.copy() for x in cloud]
    la, lb = logw.copy(), logw.copy()
    pf._predict_guided(*a, la, n, 0.01, za, um, fp, cum, lin, np.zeros((pf.GUIDE_TABLE, pf.NREG)))
    reference.predict_guided(*b, lb, 0.01, za, um, fp, cum, lin)
    for x, y in zip(a, b):
        np.testing.assert_allclose(x, y, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(la, lb, rtol=1e-7, atol=1e-7)
    moving = b[4] > 0
    assert np.all(b[5][moving] > 0) and np.all(b[5][~moving] == 0)


# -- the motion model is continuous in time ----------------------------------------------------

def _evolve(fp, n, total_s, h, mo0, seed):
    """n particles at the origin at rest in regime mo0, predicted for total_s in steps of h
    (one call of the sub-stepping predict when h == total_s)."""
    px, py, vx, vy, pv = (np.full(n, 1.5) if i < 2 else np.zeros(n) for i in range(5))
    mo = np.full(n, float(mo0))
    rs = seed_state(seed)
    z = np.empty(8 * n)
    u = np.empty(3 * n + 2)
    mats = np.zeros((4, pf.NREG, pf.NREG))
    st = np.zeros(pf.ST_SIZE)
    steps = int(round(total_s / h))
    for _ in range(steps):
        pf._predict_steps(px, py, vx, vy, mo, pv, n, h, rs, z, u, fp, mats, st)
    return px, py, vx, vy, mo, pv


@pytest.mark.parametrize("h", [0.002, 0.01, 0.1, 1.0])
def test_regime_switches_are_rates_the_same_at_any_blink_rate(h):
    f = TagFilter(SETUP, seed=0)
    fp = f._fp.copy()
    fp[pf.FP_V_MAX] = 1e9   # the walls and the cap do not matter here
    fp[pf.FP_XMIN] = fp[pf.FP_YMIN] = -1e9
    fp[pf.FP_XMAX] = fp[pf.FP_YMAX] = 1e9
    g = fp[pf.FP_GEN:pf.FP_GEN + pf.NREG * pf.NREG].reshape(pf.NREG, pf.NREG)
    lam, vec = np.linalg.eig(g * 1.0)
    want = np.real(vec @ np.diag(np.exp(lam)) @ np.linalg.inv(vec))   # P(regime after 1 s)
    n = 40_000
    for r0 in range(pf.NREG):
        mo = _evolve(fp, n, 1.0, h, r0, 7 + r0)[4]
        got = np.bincount(mo.astype(int), minlength=pf.NREG) / n
        np.testing.assert_allclose(got, want[r0], atol=0.012)


@pytest.mark.parametrize("h", [0.002, 0.01, 0.1, 1.0])
def test_white_acceleration_spread_is_the_same_at_any_blink_rate(h):
    # one moving regime, no switching, from a known position: after T the position variance per
    # axis is P0 T^2 + q T^3 / 3 and the velocity variance P0 + q T, whatever the step (1.0: one
    # call, sub-stepped). P0 is the velocity variance a moving particle carries, q h / sqrt(12)
    # for steps of h (the steady state given its positions): the only trace of the step length
    p = FilterParams(start_rate_hz=0.0, stop_rate_hz=0.0, switch_rate_hz=0.0, share_slow=0.0, share_agile=0.0,
                     q_walk_m2_s3=2.0, v_max_m_s=1e3, room_margin_m=1e3)
    fp = TagFilter(SETUP, params=p, seed=0)._fp.copy()
    n, T, q = 40_000, 1.0, 2.0
    px, py, vx, vy, mo, pv = _evolve(fp, n, T, h, 2, 3)
    assert np.all(mo == 2)
    step = min(h, p.max_substep_s)
    p0 = q * step / math.sqrt(12.0)
    np.testing.assert_allclose(pv, p0)
    for pos, vel in ((px, vx), (py, vy)):
        assert np.var(pos) == pytest.approx(p0 * T ** 2 + q * T ** 3 / 3.0, rel=0.03)
        # the velocity is a per-particle mean plus its own variance P
        assert np.var(vel) + np.mean(pv) == pytest.approx(p0 + q * T, rel=0.03)
        assert np.cov(pos, vel)[0, 1] == pytest.approx(p0 * T + q * T ** 2 / 2.0, rel=0.04)
    assert p0 * T ** 2 < 0.1 * q * T ** 3 / 3.0   # ... and a small one up to 0.1 s steps


def test_systematic_resampling_offspring_and_roundoff_clamp():
    rng = np.random.default_rng(4)
    w = rng.random(1000) ** 4
    w /= w.sum()
    idx = np.zeros(1000, dtype=np.int64)
    pf._systematic(w, 1000, 1000, 0.37, idx)
    counts = np.bincount(idx, minlength=1000)
    # systematic resampling gives every particle floor or ceil of n w offspring
    assert np.all(counts >= np.floor(1000 * w) - 1e-9) and np.all(counts <= np.ceil(1000 * w) + 1e-9)
    want = np.minimum(np.searchsorted(np.cumsum(w), (np.arange(1000) + 0.37) / 1000), 999)
    np.testing.assert_array_equal(idx, want)
    # weights that sum to a hair below 1 must not index past the end
    short = np.full(10, 0.1 - 1e-15)
    pf._systematic(short, 10, 10, 0.999999, idx)
    assert idx[:10].max() == 9


def test_kld_count_and_bins_hand_computed():
    # k = 4 bins, eps 0.05, z 2.326: 3 / 0.1 * (1 - 2/27 + sqrt(2/27) * 2.326)^3
    a = 2 / 27
    assert pf._kld_count(4, 0.05, 2.326) == pytest.approx(30 * (1 - a + math.sqrt(a) * 2.326) ** 3)
    assert pf._kld_count(1, 0.05, 2.326) == 1.0
    px = np.array([0.001, 0.019, 0.021, 0.5, 0.5, -0.001])
    py = np.array([0.0, 0.0, 0.0, 0.5, 0.51, 0.0])
    assert pf._occupied_bins(px, py, 6, 0.02, np.zeros(64, dtype=np.int64)) == 4


def test_misfit_equals_naive_leave_one_out():
    from tests.naive import naive_loglik
    from xrloc_core.likelihood import model_arrays, pack_lp, pack_measurement
    from xrloc_core.likelihood import LikelihoodParams

    rng = np.random.default_rng(15)
    truth = np.array([1.6, 1.9])
    toa, ph = simulate_blinks(SETUP, truth[None], rng)
    toa, ph = toa[0], ph[0]
    toa[4] += 1.5 / 299_792_458.0  # one NLOS receiver
    ph[4] += 2.0
    ma = model_arrays(SETUP)
    rho, phv, vt, vp, _, _ = pack_measurement(toa, ph, 6)
    lp = pack_lp(SETUP, LikelihoodParams())
    for p in (truth, truth + [0.01, 0.03], truth + [0.3, -0.2]):
        got = pf._misfit(p[0], p[1], ma.tag_z, ma.ants, ma.kwave, ma.alpha, ma.beta, ma.gamma, ma.delta_m,
                         rho, phv, vt, vp, lp)
        full = -2 * naive_loglik(SETUP, toa, ph, p[None])[0] / 10
        loo = []
        for i in range(6):
            t, q = toa.copy(), ph.copy()
            t[i] = q[i] = np.nan
            loo.append(-2 * naive_loglik(SETUP, t, q, p[None])[0] / 8)
        assert got == pytest.approx(min(full, *loo), rel=1e-5, abs=1e-6)
    # at the truth the NLOS receiver is the one left out, and the rest fits
    at_truth = pf._misfit(truth[0], truth[1], ma.tag_z, ma.ants, ma.kwave, ma.alpha, ma.beta, ma.gamma,
                          ma.delta_m, rho, phv, vt, vp, lp)
    assert at_truth < 3.0


def test_roughening_keeps_mean_and_joint_covariance():
    rng = np.random.default_rng(16)
    n = 20_000
    fp = TagFilter(SETUP, seed=0)._fp.copy()
    # position and velocity strongly correlated along x (corr 0.8), as far to the side of the array
    c4 = np.array([[1e-4, 5e-5, 1.6e-3, 0.0], [5e-5, 4e-4, 0.0, 3e-4],
                   [1.6e-3, 0.0, 0.04, 0.01], [0.0, 3e-4, 0.01, 0.09]])
    s4 = rng.multivariate_normal([1.5, 2.0, 0.3, -0.2], c4, n)
    mo = np.full(n, 2.0)
    st = np.zeros(pf.ST_SIZE)
    c = np.cov(s4.T, bias=True)
    m = s4.mean(0)
    st[[pf.ST_X, pf.ST_Y, pf.ST_VX, pf.ST_VY]] = m
    st[[pf.ST_CXX, pf.ST_CXY, pf.ST_CYY, pf.ST_CVXX, pf.ST_CVYY, pf.ST_CUV]] = [c[0, 0], c[0, 1], c[1, 1], c[2, 2],
                                                                                c[3, 3], c[2, 3]]
    st[[pf.ST_CXU, pf.ST_CXV, pf.ST_CYU, pf.ST_CYV]] = [c[0, 2], c[0, 3], c[1, 2], c[1, 3]]
    fp[pf.FP_ROUGH] = 3.0  # a large bandwidth makes a wrong shrinkage visible
    u = rng.random(8 * n)
    px, py, vx, vy = (s4[:, i].copy() for i in range(4))
    pf._roughen(px, py, vx, vy, mo, n, u, st, fp, np.zeros((4, 4)))
    out = np.column_stack([px, py, vx, vy])
    h = min(3.0 * n ** (-1 / 6), 0.9)
    np.testing.assert_allclose(out.mean(0), m, atol=4.0 * h * np.sqrt(np.diag(c) / n).max())
    got = np.cov(out.T, bias=True)
    sd = np.sqrt(np.diag(c))
    np.testing.assert_allclose(np.diag(got), np.diag(c), rtol=0.05)
    np.testing.assert_allclose(got / np.outer(sd, sd), c / np.outer(sd, sd), atol=0.04)
    # the jitter itself follows the joint covariance: position and velocity move together
    a = math.sqrt(1.0 - h * h)
    jit = out - a * s4 - (1.0 - a) * m
    assert np.corrcoef(jit[:, 0], jit[:, 2])[0, 1] == pytest.approx(0.8, abs=0.03)
    # standing particles keep a zero velocity
    mo[:100] = 0.0
    pf._roughen(px, py, vx, vy, mo, n, u, st, fp, np.zeros((4, 4)))
    assert np.all(vx[:100] == 0) and np.all(vy[:100] == 0)


def test_rng_is_reproducible_and_sane():
    a, b = seed_state(11), seed_state(11)
    x, y = np.empty(100_000), np.empty(100_000)
    _fill_normal(a, x, len(x))
    _fill_normal(b, y, len(y))
    np.testing.assert_array_equal(x, y)
    assert abs(x.mean()) < 0.02 and abs(x.std() - 1) < 0.02
    u = np.empty(100_000)
    _fill_uniform(a, u, len(u))
    assert 0 <= u.min() and u.max() < 1 and abs(u.mean() - 0.5) < 0.01
    assert not np.array_equal(seed_state(11), seed_state(12))


def _xoshiro256ss(state, count):
    """xoshiro256** in plain Python integers, from Blackman and Vigna's description."""
    mask = (1 << 64) - 1
    rotl = lambda x, k: ((x << k) | (x >> (64 - k))) & mask  # noqa: E731
    s = list(state)
    out = []
    for _ in range(count):
        out.append((rotl((s[1] * 5) & mask, 7) * 9) & mask)
        t = (s[1] << 17) & mask
        s[2] ^= s[0]
        s[3] ^= s[1]
        s[1] ^= s[2]
        s[0] ^= s[3]
        s[2] ^= t
        s[3] = rotl(s[3], 45)
    return out, s


def test_rng_known_answer():
    # the reference generator's first outputs from the state {1, 2, 3, 4} (xoshiro256starstar.c)
    ref, after = _xoshiro256ss([1, 2, 3, 4], 8)
    assert ref[:4] == [11520, 0, 1509978240, 1215971899390074240]
    state = np.array([1, 2, 3, 4], dtype=np.uint64)
    u = np.empty(8)
    _fill_uniform(state, u, 8)
    # uniforms are the top 53 bits over 2**53
    assert list(u) == [(r >> 11) / 2.0 ** 53 for r in ref]
    assert list(state) == after
    # normals: Box-Muller on consecutive pairs, r = sqrt(-2 ln(1 - u1)), angle 2 pi u2
    state = np.array([1, 2, 3, 4], dtype=np.uint64)
    z = np.empty(8)
    _fill_normal(state, z, 8)
    uu = [(r >> 11) / 2.0 ** 53 for r in ref]
    for k in range(4):
        rad = math.sqrt(-2.0 * math.log(1.0 - uu[2 * k]))
        assert z[2 * k] == pytest.approx(rad * math.cos(2 * math.pi * uu[2 * k + 1]), abs=3e-7 * rad)
        assert z[2 * k + 1] == pytest.approx(rad * math.sin(2 * math.pi * uu[2 * k + 1]), abs=3e-7 * rad)
    # the seeding is numpy's SeedSequence
    np.testing.assert_array_equal(seed_state(7), np.random.SeedSequence(7).generate_state(4, np.uint64))


# -- behaviour -------------------------------------------------------------------------------------

def test_reproducible_from_seed():
    meas, _ = track(5, 1.0)
    a = run(TagFilter(SETUP, seed=42), meas)
    b = run(TagFilter(SETUP, seed=42), meas)
    c = run(TagFilter(SETUP, seed=43), meas)
    assert [(f.x, f.y, f.cov) for f in a] == [(f.x, f.y, f.cov) for f in b]
    assert [f.x for f in a] != [f.x for f in c]
    f = TagFilter(SETUP, seed=42)
    run(f, meas[:30])
    f.reset()
    assert [g.x for g in run(f, meas)] == [g.x for g in a]


def test_fix_fields_and_convergence():
    meas, truth = track(6, 2.0)
    f = TagFilter(SETUP, seed=1, tag="t9")
    fixes = run(f, meas)
    assert fixes[0].state == "converging" and f.n_particles > 0
    assert all(x.state in STATES for x in fixes)
    assert fixes[-1].state == "tracking" and fixes[-1].tag == "t9" and fixes[-1].z == SETUP.room.tag_z
    cov = np.array(fixes[-1].cov)
    np.testing.assert_allclose(cov, cov.T)
    assert np.all(np.linalg.eigvalsh(cov) >= 0)
    e = [err(x, t) for x, t in zip(fixes, truth)]
    assert max(e[10:]) < 0.2 and np.median(e[10:]) < 0.02


def test_adaptive_particle_count():
    meas, _ = track(7, 2.0)
    f = TagFilter(SETUP, seed=2)
    f.update(meas[0])
    first = f._st[pf.ST_N]
    assert first == math.ceil(500 * 9.0)  # 500 per m^2 over 3 x 3 m for the first blink
    run(f, meas[1:100])
    converged = f.n_particles
    assert converged <= 3 * FilterParams().n_min
    # half a second of silence spreads the cloud: it grows before the next blink is weighted
    late = meas[150]
    f.update(late)
    assert f._st[pf.ST_N] > 2 * converged
    # and shrinks again, memory included, once the blinks have pinned it down
    run(f, meas[151:])
    assert f.n_particles <= 3 * FilterParams().n_min
    assert f._cap * 6 * 8 < 100_000


def test_predict_only_below_three_receivers_and_recovery():
    meas, truth = track(8, 1.5)
    f = TagFilter(SETUP, seed=3)
    run(f, meas[:60])
    m = meas[60]
    toa = m.toa.copy()
    ph = m.phase.copy()
    toa[2:] = np.nan
    ph[2:] = np.nan
    before = f.n_particles
    assert f.update(Measurement(m.tag, m.seq, m.t, toa, ph)) is None
    assert f.n_particles == before
    fixes = run(f, meas[61:])
    assert err(fixes[-1], truth[-1]) < 0.05
    # the very first blink too: nothing to report from two receivers
    g = TagFilter(SETUP, seed=3)
    assert g.update(Measurement("t", 0, 0.0, toa, ph)) is None and g.n_particles == 0


def test_late_and_repeated_timestamps():
    meas, truth = track(9, 1.0)
    f = TagFilter(SETUP, seed=4)
    run(f, meas[:50])
    t_last = f._t_last
    m = meas[50]
    again = f.update(Measurement(m.tag, m.seq, meas[49].t, m.toa, m.phase))   # dt = 0
    late = f.update(Measurement(m.tag, m.seq, meas[40].t, m.toa, m.phase))    # dt < 0
    assert again is not None and late is not None and f._t_last == t_last
    fixes = run(f, meas[51:])
    assert err(fixes[-1], truth[-1]) < 0.05


def test_time_base_reset_starts_over():
    meas, truth = track(14, 1.0)
    f = TagFilter(SETUP, seed=9)
    run(f, meas[:60])
    # the same blinks again with times from zero: a reset clock, not sixty late blinks
    again = [Measurement(m.tag, m.seq, m.t - 5.0, m.toa, m.phase) for m in meas[60:]]
    first = f.update(again[0])
    assert first.state == "converging" and f._t_last == again[0].t
    fixes = run(f, again[1:])
    assert fixes[-1].state == "tracking" and err(fixes[-1], truth[-1]) < 0.05


def test_long_gap_reseeds_and_reconverges():
    meas, truth = track(10, 1.0, path=static((1.2, 1.6), 100.0))
    f = TagFilter(SETUP, seed=5)
    run(f, meas[:50])
    later = [Measurement(m.tag, m.seq, m.t + 30.0, m.toa, m.phase) for m in meas[50:]]
    first = f.update(later[0])
    assert first.state == "converging" and f._st[pf.ST_N] > 2000  # a fresh cloud, not the tight one
    fixes = run(f, later[1:20])
    assert fixes[-1].state == "tracking" and err(fixes[-1], truth[-1]) < 0.03


def test_bad_measurement_is_rejected_and_the_filter_unchanged():
    meas, _ = track(11, 0.5)
    f = TagFilter(SETUP, seed=6)
    run(f, meas[:20])
    state = f._state[:, :f.n_particles].copy()
    m = meas[20]
    with pytest.raises(ValueError, match="shape"):
        f.update(Measurement(m.tag, m.seq, m.t, m.toa[:5], m.phase[:5]))
    bad = m.toa.copy()
    bad[1] = np.inf
    with pytest.raises(ValueError, match="finite"):
        f.update(Measurement(m.tag, m.seq, m.t, bad, m.phase))
    with pytest.raises(ValueError, match="time"):
        f.update(Measurement(m.tag, m.seq, math.nan, m.toa, m.phase))
    np.testing.assert_array_equal(f._state[:, :f.n_particles], state)
    assert f.update(m) is not None


def test_params_validation():
    for bad in ({"n_min": 1}, {"ess_threshold": 0.0}, {"stop_rate_hz": -1.0}, {"share_slow": 0, "share_walk": 0,
                "share_agile": 0}, {"init_density_per_m2": -1.0}, {"divergence_fast_blinks": 0}, {"kld_bin_m": math.nan},
                {"guide_share": 1.5}, {"noise_scale_min": 1.2}, {"max_substep_s": 0.0}, {"wall_turn_zone_m": -0.1},
                {"divergence_clip": 1.0}, {"divergence_evidence": 0.0}):
        with pytest.raises(ValueError):
            FilterParams(**bad)


def wrong_ambiguity(truth):
    """The best local maximum of a noise-free blink's likelihood at least 10 cm from the truth."""
    toa, ph = simulate_blinks(SETUP, np.array([truth]), np.random.default_rng(0), noise_scale=0.0)
    g = np.arange(-0.4, 0.4001, 0.004)
    X, Y = np.meshgrid(truth[0] + g, truth[1] + g)
    ll = log_likelihood(SETUP, toa[0], ph[0], np.column_stack([X.ravel(), Y.ravel()])).reshape(X.shape)
    c = ll[1:-1, 1:-1]
    peak = np.ones_like(c, dtype=bool)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            if dx or dy:
                peak &= c >= ll[1 + dy:ll.shape[0] - 1 + dy, 1 + dx:ll.shape[1] - 1 + dx]
    js, is_ = np.nonzero(peak)
    far = [(c[j, i], X[j + 1, i + 1], Y[j + 1, i + 1]) for j, i in zip(js, is_)
           if math.hypot(X[j + 1, i + 1] - truth[0], Y[j + 1, i + 1] - truth[1]) > 0.1]
    return max(far)[1:]


@pytest.mark.parametrize("truth", [(1.9, 2.0), (1.1, 1.4), (2.2, 0.9)])
def test_divergence_recovery_from_a_wrong_ambiguity(truth):
    x, y = wrong_ambiguity(truth)
    meas, tr = track(12, 1.0, path=static(truth, 100.0))
    f = TagFilter(SETUP, seed=7)
    rng = np.random.default_rng(1)
    f.set_particles(np.column_stack([x + rng.normal(0, 0.002, 300), y + rng.normal(0, 0.002, 300),
                                     np.zeros(300), np.zeros(300)]), meas[0].t - 0.01)
    fixes = run(f, meas)
    assert err(fixes[0], truth) > 0.1          # it really started on the wrong peak
    assert f.reseeds >= 1
    assert max(err(x, truth) for x in fixes[30:]) < 0.05
    assert fixes[-1].state == "tracking"


def test_set_bias_swaps_the_model_at_run_time():
    rng = np.random.default_rng(13)
    bias = HardwareBias.from_deg_mm(rng.uniform(-180, 180, 6), rng.uniform(0.09, 1.0, 6),
                                    rng.uniform(0.74, 1.0, 6), np.zeros(6))
    meas, truth = track(13, 2.0, path=static((1.4, 1.8), 100.0), bias=bias)
    f = TagFilter(SETUP, seed=8)   # uncalibrated: phases are wrong by hundreds of degrees
    early = run(f, meas[:50])
    assert np.median([err(x, t) for x, t in zip(early[10:], truth[10:50])]) > 0.05
    f.set_bias(bias)
    late = run(f, meas[50:])
    assert np.median([err(x, t) for x, t in zip(late[-50:], truth[-50:])]) < 0.01


def test_filters_in_a_thread_pool_match_sequential_runs():
    tracks = [track(20 + k, 1.0)[0] for k in range(4)]

    def go(k):
        return [(x.x, x.y) for x in run(TagFilter(SETUP, seed=k), tracks[k])]

    sequential = [go(k) for k in range(4)]
    with ThreadPoolExecutor(2) as pool:
        threaded = list(pool.map(go, range(4)))
    assert threaded == sequential


def test_scratch_is_per_thread():
    mine = _scratch(6, 100)
    with ThreadPoolExecutor(1) as pool:
        other = pool.submit(_scratch, 6, 100).result()
    assert other is not mine


# -- the fused per-blink kernel against the general path ------------------------------------------

class GeneralOnly(TagFilter):
    """The same filter with every blink through the general (Python-driven) path."""

    def update(self, m):
        return self._update_general(m)


@pytest.mark.parametrize("seed", [0, 3])
def test_fused_update_equals_the_general_path(seed):
    # a walk with a gap, late blinks, a blink seen by two receivers and a wrong-ambiguity start,
    # so that both paths also pass through growth, predict-only steps and a re-seed
    meas, truth = track(30 + seed, 2.0)
    meas = list(meas)
    m = meas[80]
    meas[80] = Measurement(m.tag, m.seq, m.t, np.where(np.arange(6) < 2, m.toa, np.nan),
                           np.where(np.arange(6) < 2, m.phase, np.nan))
    meas[120] = Measurement(meas[120].tag, meas[120].seq, meas[110].t, meas[120].toa, meas[120].phase)
    meas = meas[:150] + [Measurement(x.tag, x.seq, x.t + 0.4, x.toa, x.phase) for x in meas[150:]]
    x, y = wrong_ambiguity(tuple(truth[0]))
    starts = np.column_stack([np.full(200, x), np.full(200, y), np.zeros(200), np.zeros(200)])
    fused, general = TagFilter(SETUP, seed=seed), GeneralOnly(SETUP, seed=seed)
    for f in (fused, general):
        f.set_particles(starts, meas[0].t - 0.01)
    slow = []
    plain = fused._update_general
    fused._update_general = lambda m: slow.append(m.seq) or plain(m)
    a, b = run(fused, meas), run(general, meas)
    assert a == b
    assert 0 < len(slow) < 0.15 * len(meas)  # the fused kernel took the plain blinks
    assert fused.reseeds == general.reseeds >= 1
    assert sum(x is None for x in a) == 1 and a[-1].state == "tracking"
    assert (fused.n_particles, fused._t_last, fused._since_seed, fused._loose, fused._lost) == \
        (general.n_particles, general._t_last, general._since_seed, general._loose, general._lost)
    np.testing.assert_array_equal(fused._bk, general._bk)


def test_divergence_evidence_is_a_cusum_and_the_fast_window_a_running_median():
    fp = TagFilter(SETUP, seed=0)._fp
    kf = int(fp[pf.FP_DIV_FAST_BLINKS])
    bk = np.zeros(pf.bk_size(fp, 6))
    bk[pf.BK_NOISE_N] = 100.0
    rng = np.random.default_rng(17)
    costs = []
    s = 0.0
    fired = 0
    for k in range(600):
        if k % 97 == 96:  # a loose blink forgets both
            pf._clear_windows(bk)
            costs, s = [], 0.0
            continue
        c = float(rng.choice([0.7, 3.0, 12.0], p=[0.6, 0.3, 0.1]))
        full = c + float(rng.choice([0.0, 0.5, 6.0], p=[0.5, 0.4, 0.1]))
        costs.append(c)
        pf._push_windows(bk, fp, c, full)
        s = max(0.0, s + min(full, fp[pf.FP_DIV_CLIP]) - fp[pf.FP_DIV_COST])
        assert bk[pf.BK_CUSUM] == pytest.approx(s)
        fast = len(costs) >= kf and np.median(costs[-kf:]) > fp[pf.FP_DIV_FAST_COST]
        assert pf._diverged(bk, fp) == (s > fp[pf.FP_DIV_EVIDENCE] or fast)
        fired += s > fp[pf.FP_DIV_EVIDENCE]
    assert fired > 0


def test_divergence_evidence_separates_a_point_beside_the_truth_from_the_truth():
    # the misfit of the truth (chi-square per degree of freedom, ~6 % of blinks with an NLOS
    # receiver at the clip) re-seeds at most once in 2 10^5 blinks; one receiver off on every
    # other blink (a point beside the array that fits all but one) within a few dozen
    fp = TagFilter(SETUP, seed=0)._fp
    rng = np.random.default_rng(18)
    bk = np.zeros(pf.bk_size(fp, 6))
    bk[pf.BK_NOISE_N] = 100.0   # a settled noise estimate
    truth = rng.chisquare(8, 200_000) / 10.0
    truth[rng.random(len(truth)) < 0.06] = 20.0
    fired = 0
    for m in truth:
        pf._push_windows(bk, fp, 0.5, m)
        if pf._diverged(bk, fp):
            fired += 1
            pf._clear_windows(bk)
    assert fired <= 1
    # before the noise estimate settles the misfit says nothing (a mis-declared noise)
    bk[pf.BK_NOISE_N] = 3.0
    for _ in range(100):
        pf._push_windows(bk, fp, 0.5, 4.0)
    assert not pf._diverged(bk, fp)
    bk[pf.BK_NOISE_N] = 100.0
    blinks = 0
    while not pf._diverged(bk, fp):
        blinks += 1
        pf._push_windows(bk, fp, 0.5, rng.chisquare(8) / 10.0 + (3.0 if blinks % 2 else 0.0))
    assert blinks <= 40


def test_fix_covariance_widens_with_the_innovation_and_the_misfit():
    # known answer of the reported covariance from the cloud's moments and the two running means
    f = TagFilter(SETUP, seed=0)
    fp = f._fp
    bk = np.zeros(pf.bk_size(fp, 6))
    pf._noise_reset(bk, fp)
    pf._doubt_reset(bk)
    bk[pf.ST_CXX], bk[pf.ST_CXY], bk[pf.ST_CYY], bk[pf.ST_ESS] = 4e-6, 1e-6, 9e-6, 99.0
    fl = fp[pf.FP_COV_FLOOR] ** 2

    def cov(nis_ew, misfit_ew):
        bk[pf.BK_NIS_EW], bk[pf.BK_MISFIT_EW] = nis_ew, misfit_ew
        r = pf._fix_tuple(bk, fp, pf.STATE_TRACKING)
        return np.array([[r[5], r[6]], [r[6], r[7]]])

    base = (1.0 + 1.0 / 99.0) * np.array([[4e-6, 1e-6], [1e-6, 9e-6]]) + fl * np.eye(2)
    peak = fp[pf.FP_COV_PEAK] ** 2 * np.eye(2)

    def p_peak(m):
        return 1.0 / (1.0 + math.exp(-(m - fp[pf.FP_COV_MISFIT_LEVEL]) / fp[pf.FP_COV_MISFIT_WIDTH]))

    assert p_peak(0.8) < 1e-5 and p_peak(1.2) < 1e-3   # on the truth and with NLOS receivers: nothing
    np.testing.assert_allclose(cov(1.0, 0.8), base + p_peak(0.8) * peak, rtol=1e-9)
    np.testing.assert_allclose(cov(0.6, 0.8), base + p_peak(0.8) * peak, rtol=1e-9)  # never narrower
    np.testing.assert_allclose(cov(3.0, 0.8), 3.0 * base + p_peak(0.8) * peak, rtol=1e-9)  # lagging: scaled
    np.testing.assert_allclose(cov(1.0, fp[pf.FP_COV_MISFIT_LEVEL]), base + 0.5 * peak, rtol=1e-9)
    np.testing.assert_allclose(cov(2.0, 3.0), 2.0 * base + p_peak(3.0) * peak, rtol=1e-9)
    assert p_peak(3.0) > 0.9999
    # the running means: NIS / 2 and the clipped misfit, gains from the parameters
    pf._doubt_reset(bk)
    bk[pf.ST_NIS], bk[pf.ST_FULL] = 10.0, 50.0
    pf._doubt_update(bk, fp)
    assert bk[pf.BK_NIS_EW] == pytest.approx(1.0 + fp[pf.FP_COV_NIS_GAIN] * (5.0 - 1.0))
    assert bk[pf.BK_MISFIT_EW] == pytest.approx(0.8 + fp[pf.FP_COV_MISFIT_GAIN] * (fp[pf.FP_DIV_CLIP] - 0.8))


def test_a_reseed_keeping_the_old_cloud_also_searches_around_it():
    # prior after a divergence: 1/2 the old cloud, 1/4 a dense box around it, 1/4 the room
    f = TagFilter(SETUP, seed=4)
    old = np.column_stack([np.full(300, 1.4), np.full(300, 0.12), np.zeros(300), np.zeros(300)])
    old[:, :2] += np.random.default_rng(2).normal(0, 0.002, (300, 2))
    f.set_particles(old, 0.0)
    f._seed_cloud(keep=True)
    s, w = f.particles()
    n = len(w)
    assert n == f._n_init
    r = f.params.reseed_local_m
    near_old = np.hypot(s[:, 0] - 1.4, s[:, 1] - 0.12) < 0.02
    in_box = (np.abs(s[:, 0] - 1.4) <= r) & (s[:, 1] >= 0.0) & (s[:, 1] <= 0.12 + r) & ~near_old
    assert w[near_old].sum() == pytest.approx(0.5, abs=0.01)
    # the box (clipped at the wall) is ~0.6 x 0.42 m: 1/4 of the weight on half the new particles
    half_new = (n - n // 2) // 2
    assert in_box.sum() >= half_new
    room_box = 0.25 * 0.6 * 0.42 / SETUP.room.area_m2      # the room part's share inside the box
    assert w[in_box].sum() == pytest.approx(0.25 + room_box, abs=0.01)
    assert w.sum() == pytest.approx(1.0)
    # disabled: the new half over the room only
    g = TagFilter(SETUP, params=FilterParams(reseed_local_m=0.0), seed=4)
    g.set_particles(old, 0.0)
    g._seed_cloud(keep=True)
    s2, w2 = g.particles()
    in_box2 = (np.abs(s2[:, 0] - 1.4) <= r) & (s2[:, 1] <= 0.12 + r) & ~(np.hypot(s2[:, 0] - 1.4, s2[:, 1] - 0.12) < 0.02)
    assert w2[in_box2].sum() == pytest.approx(0.5 * 0.6 * 0.42 / SETUP.room.area_m2, abs=0.01)


def test_any_array_type_is_fused_like_float64():
    meas, _ = track(15, 0.6)
    a, b = TagFilter(SETUP, seed=1), TagFilter(SETUP, seed=1)
    for k, m in enumerate(meas):
        toa = m.toa.copy()
        ph = m.phase.astype(np.float32).astype(np.float64)
        alt = [toa.copy(), ph.copy()]
        if k % 3 == 0:
            alt = [np.repeat(toa, 2)[::2], np.repeat(ph, 2)[::2]]    # strided views
        elif k % 3 == 1:
            for v in alt:
                v.setflags(write=False)                              # read-only
        fa = a.update(Measurement(m.tag, m.seq, m.t, toa, ph))
        fb = b.update(Measurement(m.tag, m.seq, np.float64(m.t) if k % 2 else m.t, *alt))
        assert fa == fb
    assert b.state == "tracking"
    c = TagFilter(SETUP, seed=1)
    c.update(meas[0])
    with pytest.raises(ValueError, match="shape"):
        c.update(Measurement("t", 1, meas[1].t, meas[1].toa.reshape(2, 3), meas[1].phase.reshape(2, 3)))


def test_scratch_views_are_the_kernels_buffers():
    sc = _scratch(6, 100)
    for name in ("ll", "w", "tmp", "z", "u", "ws", "work", "llt", "mats", "tab"):
        assert np.shares_memory(getattr(sc, name), sc.f), name
    assert np.shares_memory(sc.idx, sc.f) and np.shares_memory(sc.table, sc.f)
    assert sc.idx.dtype == sc.table.dtype == np.int64
    assert sc.work.shape[1:] == (6, sc.cap) and sc.tmp.shape == (6, sc.cap) and sc.table.size == 4 * sc.cap
    views = [sc.ll, sc.w, sc.tmp, sc.z, sc.u, sc.ws, sc.work, sc.llt, sc.mats, sc.tab, sc.idx, sc.table]
    assert sum(v.size for v in views) == sc.f.size  # disjoint and covering
    assert not any(np.shares_memory(a, b) for k, a in enumerate(views) for b in views[k + 1:])


def test_fused_fix_is_a_plain_fix():
    import dataclasses

    from xrloc_core import filter as filter_module
    from xrloc_core.measurement import Fix

    assert filter_module._FIX_DIRECT  # Fix is still a plain frozen dataclass: the direct path runs
    meas, _ = track(16, 0.3)
    f = TagFilter(SETUP, seed=2)
    fixes = run(f, meas)
    fx = fixes[-1]
    again = Fix(*[getattr(fx, x.name) for x in dataclasses.fields(Fix)])
    assert type(fx) is Fix and fx == again and hash(fx) == hash(again) and repr(fx) == repr(again)
    assert fx.to_json() == again.to_json() and dataclasses.replace(fx, x=0.0).x == 0.0
    assert all(type(v) is float for v in (fx.t, fx.x, fx.y, fx.vx, fx.vy, *fx.cov[0], *fx.cov[1]))
    with pytest.raises(dataclasses.FrozenInstanceError):
        fx.x = 1.0
