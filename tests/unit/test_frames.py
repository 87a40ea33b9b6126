"""Engine frames: each mapping as documented, handedness, units, placement, and covariances."""

import math

import numpy as np
import pytest

from xrloc_core.frames import FRAMES, FrameMap, Placement, frame_maps, handedness

P = (1.0, 2.0, 0.5)  # x along the wall, y into the room, z up (metres)

EXPECTED = {  # docs/stream.md: (x', y', z') from the array frame
    "array": (1.0, 2.0, 0.5),
    "unity": (1.0, 0.5, 2.0),
    "godot": (1.0, 0.5, -2.0),
    "webxr": (1.0, 0.5, -2.0),
    "unreal": (200.0, 100.0, 50.0),
}


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_each_frame_maps_points_as_documented(name):
    fm = frame_maps()[name]
    assert fm.point(*P) == pytest.approx(EXPECTED[name])
    # velocities turn the same way, without the placement's shift
    assert fm.vector(*P) == pytest.approx(EXPECTED[name])


def test_handedness_units_and_up_axis_match_the_engines():
    maps = frame_maps()
    for name, f in FRAMES.items():
        assert handedness(f.axes) == f.handedness, name
        up = maps[name].vector(0.0, 0.0, 1.0)  # array z is up
        axis = "xyz"[int(np.argmax(np.abs(up)))]
        assert f.up == ("+" if max(up, key=abs) > 0 else "-") + axis, name
        into = maps[name].vector(0.0, 1.0, 0.0)  # array y is into the room
        axis = "xyz"[int(np.argmax(np.abs(into)))]
        assert f.forward == ("+" if max(into, key=abs) > 0 else "-") + axis, name
    assert (FRAMES["unity"].handedness, FRAMES["unreal"].handedness) == ("left", "left")
    assert (FRAMES["godot"].handedness, FRAMES["webxr"].handedness) == ("right", "right")
    assert FRAMES["unreal"].unit == "cm" and maps["unreal"].point(1.0, 0.0, 0.0) == (0.0, 100.0, 0.0)


def test_placement_turns_then_shifts():
    # the array turned 90 degrees counter-clockwise and standing at (3, 1, 0.8) in the room
    fm = FrameMap(FRAMES["array"], Placement((3.0, 1.0, 0.8), 90.0))
    assert fm.point(1.0, 0.0, 0.0) == pytest.approx((3.0, 2.0, 0.8))  # along the wall -> room +y
    assert fm.point(0.0, 1.0, 0.0) == pytest.approx((2.0, 1.0, 0.8))  # into the room -> room -x
    assert fm.vector(1.0, 0.0, 0.0) == pytest.approx((0.0, 1.0, 0.0))
    unity = FrameMap(FRAMES["unity"], Placement((3.0, 1.0, 0.8), 90.0))
    assert unity.point(1.0, 0.0, 0.0) == pytest.approx((3.0, 0.8, 2.0))
    assert unity.A[0] == (0.0, -1.0, 0.0)  # exact zeros survive cos(90 deg)


@pytest.mark.parametrize("name", sorted(EXPECTED))
@pytest.mark.parametrize("yaw", [0.0, 30.0, -135.0])
def test_covariance_is_a_c_at(name, yaw):
    fm = FrameMap(FRAMES[name], Placement((0.5, -1.0, 0.2), yaw))
    rng = np.random.default_rng(3)
    L = rng.normal(size=(3, 3))
    c = L @ L.T
    got = np.array(fm.covariance(tuple(map(tuple, c))))
    A = np.array(fm.A)
    assert got == pytest.approx(A @ c @ A.T, rel=1e-12, abs=1e-12)
    assert np.allclose(got, got.T)
    # and it is the covariance of the mapped points (a sampling check, independent of the formula)
    pts = rng.multivariate_normal(np.zeros(3), c, size=20000)
    mapped = np.array([fm.point(*p) for p in pts])
    assert np.cov(mapped.T) == pytest.approx(got, rel=0.08, abs=0.08 * np.abs(got).max())


def test_placement_is_checked():
    with pytest.raises(ValueError, match="origin"):
        Placement((0.0, math.nan, 0.0))
    with pytest.raises(ValueError, match="yaw"):
        Placement((0.0, 0.0, 0.0), math.inf)


def test_describe_gives_the_full_map():
    d = FrameMap(FRAMES["unreal"], Placement((1.0, 0.0, 0.0), 0.0)).describe()
    assert d["name"] == "unreal" and d["unit"] == "cm" and d["handedness"] == "left" and d["up"] == "+z"
    assert d["from_array"]["matrix"] == [[0.0, 100.0, 0.0], [100.0, 0.0, 0.0], [0.0, 0.0, 100.0]]
    assert d["from_array"]["offset"] == [0.0, 100.0, 0.0]
