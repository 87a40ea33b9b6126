"""Ready-made rooms: trajectory kinds, waypoint scripts, validation."""

import numpy as np
import pytest

from xrloc_core.errors import ConfigError
from xrloc_core.sim.scenario import Scenario, load_script, room_config


@pytest.mark.parametrize("kind", ["static", "walk", "figure8"])
def test_every_kind_keeps_tags_in_the_room_with_distinct_addresses(kind):
    cfg = room_config(Scenario(n_tags=6, trajectory=kind, seed=3))
    assert len({t.address for t in cfg.tags}) == 6
    t = np.linspace(0.0, 60.0, 601)
    for spec in cfg.tags:
        p = spec.path.position(t)
        assert np.all(p[:, 0] >= 0) and np.all(p[:, 0] <= 3) and np.all(p[:, 1] > 0.2) and np.all(p[:, 1] <= 3)
    moving = [np.ptp(s.path.position(t), axis=0).max() for s in cfg.tags]
    assert (max(moving) == 0.0) == (kind == "static")


def test_bias_switch_and_seed_reproducibility():
    assert room_config(Scenario(bias=False)).bias is None
    a = room_config(Scenario(bias=True, seed=1)).bias
    b = room_config(Scenario(bias=True, seed=1)).bias
    c = room_config(Scenario(bias=True, seed=2)).bias
    assert np.array_equal(a.beta, b.beta) and not np.array_equal(a.beta, c.beta)
    alpha_deg, beta, gamma, delta = a.to_deg_mm()
    assert np.all((gamma >= 0.74) & (gamma <= 1.0)) and np.all((beta >= 0.09) & (beta <= 1.0))


def test_scripts_in_jsonl_and_csv(tmp_path):
    p = tmp_path / "walk.txt"
    p.write_text('# two tags\n{"tag": "cup", "t": 10, "x": 1.0, "y": 1.0}\n{"tag": "cup", "t": 12, "x": 2.0, "y": 1.0}\n'
                 "pen,0,0.5,2.0\npen,4,0.5,1.0\n", encoding="utf-8")
    paths = load_script(str(p))
    assert set(paths) == {"cup", "pen"}
    assert paths["cup"].position(1.0)[0] == pytest.approx([1.5, 1.0])  # times start at the first waypoint
    assert paths["pen"].position(2.0)[0] == pytest.approx([0.5, 1.5])
    cfg = room_config(Scenario(trajectory="script", script_path=str(p)))
    assert [t.name for t in cfg.tags] == ["cup", "pen"]


@pytest.mark.parametrize("text,where", [
    ("1,2\n", "line 1"), ('{"t": 0, "x": 1}\n', "line 1"), ("0,1,1\n0,2,2\n", "tag t1"), ("\n", None),
    ("0,nan,1\n", "line 1"),
])
def test_bad_scripts_name_the_line(tmp_path, text, where):
    p = tmp_path / "bad.csv"
    p.write_text(text, encoding="utf-8")
    with pytest.raises(ConfigError) as exc:
        load_script(str(p))
    assert exc.value.key == where


@pytest.mark.parametrize("line", ["t1,2,5.0,1.0", "t1,2,1.0,-0.01", "t1,2,3.0001,3.0"])
def test_waypoints_outside_the_room_are_refused_naming_tag_waypoint_and_bounds(tmp_path, line):
    p = tmp_path / "out.csv"
    p.write_text(f"t1,0,1.0,1.0\n{line}\nt2,0,2.0,2.0\nt2,1,2.0,1.0\n", encoding="utf-8")
    assert set(load_script(str(p))) == {"t1", "t2"}  # without a room nothing is checked
    with pytest.raises(ConfigError) as exc:
        room_config(Scenario(trajectory="script", script_path=str(p)))  # the paper's 3 x 3 m room
    x, y = line.split(",")[2:]
    msg = str(exc.value)
    assert exc.value.key == "line 2" and "tag t1 at t=2 s" in msg and "x 0..3 m, y 0..3 m" in msg
    assert f"({float(x):g}, {float(y):g}) m" in msg
    p.write_text("t1,0,0.0,0.0\nt1,2,3.0,3.0\n", encoding="utf-8")  # the corners are inside
    assert [t.name for t in room_config(Scenario(trajectory="script", script_path=str(p))).tags] == ["t1"]


def test_scenario_validation():
    with pytest.raises(ValueError):
        Scenario(trajectory="spiral")
    with pytest.raises(ValueError):
        Scenario(n_tags=0)
    with pytest.raises(ValueError):
        Scenario(trajectory="script")
    with pytest.raises(ConfigError):
        load_script("/nonexistent/path.csv")
