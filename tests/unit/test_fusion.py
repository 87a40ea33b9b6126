"""Site frame and fusion of one tag's estimates from several modules, against plain numpy."""

import math

import numpy as np
import pytest

from xrloc_core.fusion import Estimate, Pose, TagTrack, fuse, mahalanobis2, to_site


def rot(yaw_deg):
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def est(t, x, y, var=1e-4, vx=0.0, vy=0.0, pxy=0.0, state="tracking"):
    return Estimate(t, x, y, 0.0, vx, vy, 0.0, var, pxy, var, 1e-2, state)


@pytest.mark.parametrize("pose", [Pose(), Pose(4.5, 1.0, 90.0, 0.2), Pose(-2.0, 7.5, -137.0, 0.0)])
def test_to_site_is_rotation_then_shift_of_position_velocity_and_covariance(pose):
    rng = np.random.default_rng(3)
    for _ in range(20):
        p, v = rng.normal(size=3), rng.normal(size=3)
        L = rng.normal(size=(3, 3))
        C = L @ L.T * 1e-3
        e = to_site(pose.frame_map(), 1.5, p, v, C)
        R = rot(pose.yaw_deg)
        ps, vs, Cs = R @ p + [pose.x, pose.y, pose.z], R @ v, R @ C @ R.T
        assert np.allclose([e.x, e.y, e.z], ps, atol=1e-12) and np.allclose([e.vx, e.vy, e.vz], vs, atol=1e-12)
        assert np.allclose([[e.pxx, e.pxy], [e.pxy, e.pyy]], Cs[:2, :2], atol=1e-15) and math.isclose(e.pzz, Cs[2, 2])


def test_fuse_matches_the_information_form_in_numpy():
    rng = np.random.default_rng(4)
    for n in (2, 3, 5):
        ests, infos, hs = [], [], []
        for _ in range(n):
            L = rng.normal(size=(2, 2))
            C = L @ L.T * 1e-3 + np.eye(2) * 1e-5
            x = rng.normal(size=2)
            ests.append(Estimate(0.0, x[0], x[1], 0.0, 0.0, 0.0, 0.0, C[0, 0], C[0, 1], C[1, 1], 1.0))
            infos.append(np.linalg.inv(C))
            hs.append(np.linalg.inv(C) @ x)
        P = np.linalg.inv(sum(infos))
        xf = P @ sum(hs)
        f = fuse(ests)
        assert np.allclose([f.x, f.y], xf, atol=1e-9)
        assert np.allclose([[f.pxx, f.pxy], [f.pxy, f.pyy]], P, rtol=1e-9)
        # fusing never claims less certainty than the best single estimate
        assert f.trace <= min(e.trace for e in ests) + 1e-15


def test_mahalanobis_matches_numpy():
    a, b = est(0, 1.0, 2.0, 1e-4, pxy=2e-5), est(0, 1.03, 1.98, 4e-4)
    S = np.array([[5e-4, 2e-5], [2e-5, 5e-4]])
    d = np.array([a.x - b.x, a.y - b.y])
    assert math.isclose(mahalanobis2(a, b), d @ np.linalg.solve(S, d), rel_tol=1e-9)


def test_consistent_modules_are_fused_and_an_inconsistent_one_is_left_out():
    tr = TagTrack()
    tr.update("a", est(0.00, 1.00, 1.00, 1e-4))
    f = tr.update("b", est(0.00, 1.01, 1.00, 1e-4))
    # b joins: the output stays put and glides to the fused estimate (half-way, half the variance)
    assert f.modules == ("a", "b") and abs(f.estimate.x - 1.00) < 1e-9 and abs(f.glide_m - 0.005) < 1e-9
    for k in range(1, 200):
        tr.update("a", est(k * 0.01, 1.00, 1.00, 1e-4))
        f = tr.update("b", est(k * 0.01, 1.01, 1.00, 1e-4))
    assert f.glide_m < 1e-5 and abs(f.estimate.x - 1.005) < 1e-5 and math.isclose(f.estimate.trace, 1e-4, rel_tol=1e-3)
    # b now says 40 cm elsewhere with a small covariance: beyond the gate, the better (a) alone
    tr2 = TagTrack()
    tr2.update("a", est(0.00, 1.00, 1.00, 1e-4))
    f2 = tr2.update("b", est(0.00, 1.40, 1.00, 4e-4))
    assert f2.modules == ("a",) and tr2.reference == "a"
    assert abs(f2.estimate.x - 1.00) < 0.01  # the output did not move towards b


def test_stale_estimates_time_out_and_late_ones_are_kept_for_later():
    tr = TagTrack(timeout_s=0.5)
    tr.update("a", est(0.0, 1.0, 1.0))
    f = tr.update("b", est(0.6, 1.0, 1.0))
    assert f.modules == ("b",) and set(tr.latest) == {"b"}  # a's estimate is 0.6 s old: gone
    assert tr.update("a", est(0.59, 1.0, 1.0)) is None  # older than the last output
    assert "a" in tr.latest
    assert tr.update("b", est(0.55, 1.0, 1.0)) is None and tr.latest["b"].t_s == 0.6  # out of order from b


def test_handover_glides_without_a_jump_and_ends_on_the_new_module():
    """A tag walks at 1 m/s from a's room into b's; b is 4 cm off from a (both honest: within the
    gate). a times out at t = 2 s. No step of the output is larger than the motion plus the
    disagreement, the step at the handover is the motion's alone, and a second later the output
    is b's estimate."""
    dt, bias = 0.01, 0.04
    tr = TagTrack(timeout_s=0.2, glide_s=0.2)
    out, handover_k = [], None
    for k in range(400):
        t = k * dt
        x = t * 1.0
        if t < 2.0:
            f = tr.update("a", est(t, x, 1.0, 4e-4, vx=1.0))
            out.append((t, f.estimate.x, f.modules))
        if t >= 1.0:
            f = tr.update("b", est(t + 0.004, x + 0.004 + bias, 1.0, 4e-4, vx=1.0))
            out.append((t + 0.004, f.estimate.x, f.modules))
            if handover_k is None and f.modules == ("b",):
                handover_k = len(out) - 1
    assert handover_k is not None and tr.handovers >= 2  # a -> a+b -> b
    ts, xs = np.array([o[0] for o in out]), np.array([o[1] for o in out])
    motion = np.diff(ts) * 1.0
    steps = np.abs(np.diff(xs) - motion)
    assert steps.max() < bias / 2 + 1e-3  # the fused middle is half-way: nothing ever jumps by the bias
    assert steps[handover_k - 1] < 2e-3
    t_end, x_end = out[-1][0], out[-1][1]
    assert abs(x_end - (t_end - 0.004 + 0.004 + bias)) < 1e-3  # settled on b


def test_two_disagreeing_modules_do_not_swap_on_every_blink():
    tr = TagTrack(hold_s=0.5)
    for k in range(300):  # 3 s at 100 Hz; which module looks better alternates every blink
        t = k * 0.01
        good, bad = (1e-4, 1.3e-4) if k % 2 else (1.3e-4, 1e-4)
        tr.update("a", est(t, 1.0, 1.0, good))
        tr.update("b", est(t + 0.001, 1.5, 1.0, bad))
    assert tr.switches == 0 and tr.reference == "a"
    # b clearly and lastingly better: it takes over after hold_s, once
    t0 = 3.0
    for k in range(100):
        t = t0 + k * 0.01
        tr.update("a", est(t, 1.0, 1.0, 1e-3))
        f = tr.update("b", est(t + 0.001, 1.5, 1.0, 1e-4))
        if f.source == "b" and tr.reference == "b":
            assert t - t0 >= 0.5 - 0.02
            break
    assert tr.reference == "b" and tr.switches == 1


def test_a_module_that_lost_the_tag_yields_to_one_that_tracks_it():
    tr = TagTrack()
    tr.update("a", est(0.0, 1.0, 1.0, 1e-5))
    f = tr.update("b", est(0.001, 1.0, 1.02, 1e-3))
    assert tr.reference == "a"
    tr.update("a", est(0.01, 3.0, 1.0, 1e-5, state="lost"))
    f = tr.update("b", est(0.011, 1.0, 1.02, 1e-3))
    assert f.modules == ("b",) and tr.reference == "b"
    tr.drop("b")
    assert set(tr.latest) == {"a"}


def test_a_still_tags_estimate_is_carried_forward_without_growing():
    moving = est(0.0, 1.0, 1.0, 1e-5)
    still = Estimate(0.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1e-5, 0.0, 1e-5, 1e-2, "tracking", 1.0)
    assert math.isclose(moving.at(0.02).pxx, 1e-5 + (0.3 * 0.02) ** 2)
    assert still.at(0.02).pxx == 1e-5
    half = Estimate(0.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1e-5, 0.0, 1e-5, 1e-2, "tracking", 0.5)
    assert math.isclose(half.at(0.02).pxx, 1e-5 + 0.5 * (0.3 * 0.02) ** 2)
