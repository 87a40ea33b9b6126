"""The ideal tracker's bound: Fisher information, motion models, the error recursion kernel against
a plain Kalman filter, steady state, and the pooled figures."""

from __future__ import annotations

import math

import numpy as np
import pytest

from xrloc_core.bound import (OrnsteinUhlenbeck, WhiteAcceleration, fisher_information, steady_state_bound,
                              track_bound, tuned_track_bound)
from xrloc_core.geometry import NoiseModel, paper_setup
from xrloc_core.likelihood import log_likelihood
from xrloc_core.sim import testbed
from xrloc_core.sim.blinks import simulate_blinks

SETUP = paper_setup((3.0, 3.0))


@pytest.mark.parametrize("point", [(1.6, 2.0), (2.6, 1.0), (0.4, 0.5)])
def test_fisher_information_is_the_curvature_of_the_likelihood(point):
    # noise-free blink: the robust likelihood is the profiled Gaussian near the truth, and its
    # curvature there is the Fisher information
    t = np.array(point)
    toa, ph = simulate_blinks(SETUP, t[None], np.random.default_rng(0), noise_scale=0.0)
    h = 1e-5
    hess = np.zeros((2, 2))
    for i in range(2):
        for j in range(2):
            e = np.eye(2) * h
            f = lambda p: log_likelihood(SETUP, toa[0], ph[0], np.array([p]))[0]  # noqa: E731
            hess[i, j] = (f(t + e[i] + e[j]) - f(t + e[i] - e[j]) - f(t - e[i] + e[j]) + f(t - e[i] - e[j])) / (4 * h * h)
    np.testing.assert_allclose(fisher_information(SETUP, t[None])[0], -hess, rtol=1e-4)


def test_fisher_information_scales_with_noise_and_receivers():
    pts = np.array([[1.2, 1.5], [2.5, 2.5]])
    j = fisher_information(SETUP, pts)
    np.testing.assert_allclose(fisher_information(SETUP, pts, noise=NoiseModel(2 * 150e-12, math.radians(10))),
                               j / 4, rtol=1e-12)
    # the expectation over misses lies between all receivers and one fewer
    gone = np.ones((2, 6), dtype=bool)
    gone[:, 5] = False
    j5 = fisher_information(SETUP, pts, available=gone)
    jm = fisher_information(SETUP, pts, miss_prob=0.1)
    for k in range(2):
        assert np.trace(j5[k]) < np.trace(jm[k]) < np.trace(j[k])
    # fewer than three receivers: nothing
    two = np.zeros((2, 6), dtype=bool)
    two[:, :2] = True
    assert not fisher_information(SETUP, pts, available=two).any()


def test_ornstein_uhlenbeck_step_keeps_its_stationary_law():
    m = OrnsteinUhlenbeck(0.7, 1.3)
    f, q = m.step(np.array(0.05))
    # velocity: a^2 sigma^2 + Q_vv = sigma^2
    assert f[1, 1] ** 2 * 1.3 ** 2 + q[1, 1] == pytest.approx(1.3 ** 2)
    # two half steps make one step
    f2, q2 = m.step(np.array(0.025))
    np.testing.assert_allclose(f2 @ f2, f, rtol=1e-12)
    np.testing.assert_allclose(f2 @ q2 @ f2.T + q2, q, rtol=1e-10)
    # white acceleration: the same composition law
    w = WhiteAcceleration(2.0)
    fa, qa = w.step(np.array(0.1))
    fb, qb = w.step(np.array(0.05))
    np.testing.assert_allclose(fb @ qb @ fb.T + qb, qa, rtol=1e-12)


def naive_track(t, pos, vel, motion, j, still):
    """A plain 4-state Kalman filter with its error split into lag and noise, step by step."""
    m = len(t)
    dt = np.diff(t, prepend=t[0])
    p = np.diag([100.0, 100.0, 1.0, 1.0])
    b = np.array([0.0, 0.0, -vel[0, 0], -vel[0, 1]])
    mm = np.zeros((4, 4))
    h = np.hstack([np.eye(2), np.zeros((2, 2))])
    out = []
    for k in range(m):
        if k > 0:
            f2, q2 = motion.step(np.array(dt[k]))
            if still[k]:
                f2, q2 = np.array([[1.0, 0.0], [0.0, 0.0]]), np.zeros((2, 2))
            f, q = np.kron(f2, np.eye(2)), np.kron(q2, np.eye(2))
            s_prev = np.r_[pos[k - 1], vel[k - 1]][[0, 1, 2, 3]]
            s_now = np.r_[pos[k], vel[k]]
            w = s_now - f @ s_prev
            p = f @ p @ f.T + q
            mm = f @ mm @ f.T
            b = f @ b - w
        r = np.linalg.inv(j[k])
        kg = p @ h.T @ np.linalg.inv(h @ p @ h.T + r)
        a = np.eye(4) - kg @ h
        p = a @ p
        mm = a @ mm @ a.T + kg @ r @ kg.T
        b = a @ b
        out.append((b[:2].copy(), mm[:2, :2].copy(), p[:2, :2].copy()))
    return out


@pytest.mark.parametrize("kind", ["ou", "stop_and_go"])
def test_error_recursion_kernel_equals_a_plain_kalman_filter(kind):
    rng = np.random.default_rng(5)
    track = testbed.make_track(kind, SETUP, rng, 4.0)
    bl = testbed.blinks(SETUP, track, rng, 50.0)
    motion = OrnsteinUhlenbeck(1.0, 1.0)
    got = track_bound(SETUP, bl.times, bl.pos, bl.vel, motion, still=bl.still)
    want = naive_track(bl.times, bl.pos, bl.vel, motion, fisher_information(SETUP, bl.pos), bl.still)
    for k, (b, mm, p) in enumerate(want):
        np.testing.assert_allclose(got.mean_m[k], b, atol=1e-12)
        np.testing.assert_allclose(got.cov_m2[k], mm, rtol=1e-8, atol=1e-18)
        np.testing.assert_allclose(got.filter_cov_m2[k], p, rtol=1e-8, atol=1e-18)


def test_steady_state_is_where_the_time_varying_filter_settles():
    pt = np.array([[1.5, 2.0]])
    t = np.arange(4000) / 100.0
    ss = steady_state_bound(SETUP, pt, 100.0, WhiteAcceleration(1.0))
    tv = track_bound(SETUP, t, np.tile(pt, (len(t), 1)), np.zeros((len(t), 2)), WhiteAcceleration(1.0))
    np.testing.assert_allclose(tv.filter_cov_m2[-1], ss.cov_m2[0], rtol=1e-6)
    # a still tag (no process noise) has no lag and its noise part is below the filter's own
    assert np.all(tv.mean_m == 0) and np.all(np.diag(tv.cov_m2[-1]) < np.diag(tv.filter_cov_m2[-1]))
    # the error distribution of a zero-mean 2-D Gaussian: median and p90 of its pooled draws
    c = ss.cov_m2[0]
    z = np.random.default_rng(1).standard_normal((200_000, 2)) @ np.linalg.cholesky(c).T
    e = np.hypot(*z.T)
    assert ss.median_m == pytest.approx(np.median(e), rel=0.05)
    assert ss.p90_m == pytest.approx(np.percentile(e, 90), rel=0.05)


def test_more_blinks_and_less_noise_make_a_smaller_bound():
    rng = np.random.default_rng(2)
    track = testbed.ou(SETUP, rng, 6.0)
    figs = []
    for rate in (30.0, 100.0, 300.0):
        bl = testbed.blinks(SETUP, track, np.random.default_rng(3), rate)
        figs.append(track_bound(SETUP, bl.times, bl.pos, bl.vel, OrnsteinUhlenbeck(1.0, 1.0), skip=5).median_m)
    assert figs[0] > figs[1] > figs[2]
    bl = testbed.blinks(SETUP, track, np.random.default_rng(3), 100.0)
    base = track_bound(SETUP, bl.times, bl.pos, bl.vel, OrnsteinUhlenbeck(1.0, 1.0)).median_m
    noisy = track_bound(SETUP, bl.times, bl.pos, bl.vel, OrnsteinUhlenbeck(1.0, 1.0),
                        noise=NoiseModel(300e-12, math.radians(10))).median_m
    assert noisy > 1.3 * base


def test_tuned_bound_picks_the_least_squared_error_tracker():
    rng = np.random.default_rng(4)
    bl = testbed.blinks(SETUP, testbed.circle(SETUP, rng, 5.0, speed_m_s=1.5), rng, 100.0)
    tuned = tuned_track_bound(SETUP, bl.times, bl.pos, bl.vel, q_grid=(0.1, 1.0, 10.0, 100.0))
    each = [track_bound(SETUP, bl.times, bl.pos, bl.vel, WhiteAcceleration(q)) for q in (0.1, 1.0, 10.0, 100.0)]
    best = min(each, key=lambda r: float(np.mean(r.rms_m ** 2)))
    assert tuned.motion == best.motion and tuned.median_m == best.median_m


def test_bad_inputs_are_refused():
    with pytest.raises(ValueError, match="points"):
        fisher_information(SETUP, np.zeros((3, 4)))
    with pytest.raises(ValueError, match="increasing"):
        track_bound(SETUP, np.array([1.0, 0.0]), np.zeros((2, 2)), np.zeros((2, 2)), WhiteAcceleration(1.0))
    with pytest.raises(ValueError, match="rate_hz"):
        steady_state_bound(SETUP, np.ones((1, 2)), 0.0, WhiteAcceleration(1.0))
