"""Zones: polygon tests against a plain reference, hysteresis, and the [[zones]] / [site] / [mqtt] config."""

import math

import numpy as np
import pytest

from server.mqtt import mqtt_settings, parse_url
from server.site import pose_from_table, zones_from_config
from xrloc_core.errors import ConfigError
from xrloc_core.fusion import Pose
from xrloc_core.zones import Zone, ZoneTracker

L_SHAPE = ((0.0, 0.0), (2.0, 0.0), (2.0, 1.0), (1.0, 1.0), (1.0, 2.0), (0.0, 2.0))


def in_l_shape(x, y):
    return (0 < x < 2 and 0 < y < 1) or (0 < x < 1 and 0 < y < 2)


def test_contains_and_depth_of_a_concave_polygon():
    z = Zone("l", L_SHAPE)
    assert math.isclose(z.area, 3.0) and math.isclose(Zone("r", L_SHAPE[::-1]).area, -3.0)
    rng = np.random.default_rng(1)
    for x, y in rng.uniform(-0.5, 2.5, size=(300, 2)):
        assert z.contains(x, y) == in_l_shape(x, y)
        # distance to the border: brute force over points on the edges
        d = z.depth(x, y)
        edge = [(a[0] + s * (b[0] - a[0]), a[1] + s * (b[1] - a[1]))
                for a, b in zip(L_SHAPE, L_SHAPE[1:] + L_SHAPE[:1]) for s in np.linspace(0, 1, 201)]
        ref = min(math.hypot(x - ex, y - ey) for ex, ey in edge)
        assert (d > 0) == in_l_shape(x, y) and abs(abs(d) - ref) < 6e-3


@pytest.mark.parametrize("poly, msg", [(((0, 0), (1, 0)), "3 to"), (((0, 0), (1, 1), (2, 2)), "no area"),
                                       (((0, 0), (2, 0), (0, 1), (1, 1)), "cross")])
def test_bad_polygons_are_refused(poly, msg):
    with pytest.raises(ValueError, match=msg):
        Zone("z", poly)


def border_walk(seed, inside_m, n=2000, dt=0.01, sigma=0.01):
    """A tag standing ``inside_m`` inside a border, 100 fixes a second with 1 cm noise."""
    rng = np.random.default_rng(seed)
    return [(1.0 - inside_m + rng.normal(0, sigma), 0.5 + rng.normal(0, sigma), k * dt) for k in range(n)]


def test_hysteresis_stops_flicker_at_a_border():
    square = Zone("sq", ((0.0, 0.0), (1.0, 0.0), (1.0, 1.0), (0.0, 1.0)))
    for seed in range(4):
        fixes = border_walk(seed, 0.0)  # on the border: half the fixes on either side
        bare = ZoneTracker([square], margin_m=0.0, dwell_s=0.0)
        flicker = sum(len(bare.update("t", x, y, t)) for x, y, t in fixes)
        assert flicker > 500  # without hysteresis every crossing of the noise is an event
        hyst = ZoneTracker([square])  # 10 cm margin, 1 s dwell
        assert [e for x, y, t in fixes for e in hyst.update("t", x, y, t)] == []
        # 3 cm inside (3 sigma): it enters once, about a dwell after it arrived, and stays
        hyst = ZoneTracker([square])
        events = [e for x, y, t in border_walk(seed, 0.03) for e in hyst.update("t", x, y, t)]
        assert [e.event for e in events] == ["enter"] and 1.0 <= events[0].t_s <= 3.0


def test_margin_enters_at_once_and_dwell_enters_a_tag_that_stops_just_inside():
    sq = Zone("sq", ((0.0, 0.0), (1.0, 0.0), (1.0, 1.0), (0.0, 1.0)))
    tr = ZoneTracker([sq], margin_m=0.1, dwell_s=1.0)
    assert tr.update("a", 1.5, 0.5, 0.0) == []
    assert tr.update("a", 0.95, 0.5, 0.1) == []  # 5 cm inside: not yet
    ev = tr.update("a", 0.85, 0.5, 0.2)  # 15 cm inside: at once
    assert [(e.event, e.zone, e.t_s) for e in ev] == [("enter", "sq", 0.2)] and tr.zones_of("a") == ["sq"]
    # leaving: 5 cm outside for 0.9 s is not enough, a second is
    assert tr.update("a", 1.05, 0.5, 1.0) == [] and tr.update("a", 1.05, 0.5, 1.9) == []
    assert [e.event for e in tr.update("a", 1.05, 0.5, 2.0)] == ["leave"]
    # a fix back inside restarts the clock
    tr.update("b", 0.95, 0.5, 0.0)
    tr.update("b", 1.02, 0.5, 0.9)
    assert tr.update("b", 0.95, 0.5, 1.5) == [] and tr.zones_of("b") == []
    assert [e.event for e in tr.update("b", 0.95, 0.5, 2.6)] == ["enter"]
    assert tr.occupancy() == {"sq": ["b"]}
    assert [(e.event, e.tag) for e in tr.remove("b", 3.0)] == [("leave", "b")] and tr.zones_of("b") == []


def test_per_zone_hysteresis_overrides_the_trackers():
    tight = Zone("tight", ((0.0, 0.0), (1.0, 0.0), (1.0, 1.0), (0.0, 1.0)), margin_m=0.0, dwell_s=0.0)
    tr = ZoneTracker([tight])
    assert [e.event for e in tr.update("a", 0.999, 0.5, 0.0)] == ["enter"]


def test_zones_config_names_keys_and_maps_site_zones_into_the_array_frame():
    site = Pose(4.0, 1.0, 90.0)
    zones = zones_from_config([{"name": "door", "polygon": [[4, 2], [5, 2], [5, 3], [4, 3]], "frame": "site"},
                               {"name": "desk", "polygon": [[0, 0], [1, 0], [1, 1]], "dwell_s": 0.5}],
                              "x.toml", site=site, frames=("array", "site"))
    door = zones[0]
    # the array point (1.5, -0.5) is the site point (4.5, 2.5): inside the door zone
    fm = site.frame_map()
    assert fm.point(1.5, -0.5, 0.0)[:2] == pytest.approx((4.5, 2.5))
    assert door.contains(1.5, -0.5) and not door.contains(0.5, 0.5) and zones[1].dwell_s == 0.5
    for items, key in [([{"name": "a", "polygon": [[0, 0], [1, 0], [1, 1]], "frame": "site"}], "zones[0].frame"),
                       ([{"name": "a", "polygon": [[0, 0], [1, 0]]}], "zones[0].polygon"),
                       ([{"name": "a/b", "polygon": [[0, 0], [1, 0], [1, 1]]}], "zones[0].name"),
                       ([{"name": "a", "polygon": [[0, 0], [1, 0], [1, "x"]]}], "zones[0].polygon[2][1]"),
                       ([{"name": "a", "polygon": [[0, 0], [1, 0], [1, 1]], "colour": 1}], "zones[0].colour"),
                       ([{"name": "a", "polygon": [[0, 0], [1, 0], [1, 1]]}] * 2, "zones[1].name")]:
        with pytest.raises(ConfigError, match=key.replace("[", r"\[").replace("]", r"\]")):
            zones_from_config(items, "x.toml", site=None, frames=("array", "site"))
    with pytest.raises(ConfigError, match=r"site\.yaw_deg"):
        pose_from_table({"yaw_deg": 1000}, "x.toml", "site")


def test_mqtt_settings(tmp_path):
    assert parse_url("mqtt://broker.local") == ("broker.local", 1883, False)
    assert parse_url("mqtts://b:9999") == ("b", 9999, True)
    pw = tmp_path / "pw"
    pw.write_text("s3cret\n")
    s = mqtt_settings({"url": "mqtt://b:1884", "module": "living", "username": "u", "password_file": "pw",
                       "max_rate_hz": 10}, str(tmp_path / "x.toml"), {})
    assert (s.host, s.port, s.password, s.topic("tags", "t1", "location")) == \
        ("b", 1884, "s3cret", "xrloc/living/tags/t1/location")
    assert "s3cret" not in repr(s.redacted())
    assert mqtt_settings({"url": "mqtt://b", "username": "u"}, None, {"XRLOC_MQTT_PASSWORD": "e"}).password == "e"
    for tbl, key in [({}, "mqtt.url"), ({"url": "http://b"}, "mqtt.url"), ({"url": "mqtt://u:p@b"}, "mqtt.url"),
                     ({"url": "mqtt://b", "module": "a/b"}, "mqtt.module"),
                     ({"url": "mqtt://b", "prefix": "x/#"}, "mqtt.prefix"),
                     ({"url": "mqtt://b", "ca_file": "ca.pem"}, "mqtt.ca_file"),
                     ({"url": "mqtt://b", "password_file": "nope"}, "mqtt.password_file"),
                     ({"url": "mqtt://b", "max_rate_hz": -1}, "mqtt.max_rate_hz"),
                     ({"url": "mqtt://b", "keepalive_s": 1}, "mqtt.keepalive_s"),
                     ({"url": "mqtt://b", "home_assistant": "yes"}, "mqtt.home_assistant"),
                     ({"url": "mqtt://b", "qos": 1}, "mqtt.qos")]:
        with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
            mqtt_settings(tbl, str(tmp_path / "x.toml"), {})


def test_hub_config_names_the_bad_key():
    from server.hub_config import hub_config_from_mapping

    good = {"mqtt": {"url": "mqtt://b"}, "modules": [{"name": "living", "x": 1.0, "yaw_deg": 90.0}, {"name": "bed"}],
            "zones": [{"name": "door", "polygon": [[0, 0], [1, 0], [1, 1]]}], "hub": {"hold_s": 0.2}}
    cfg = hub_config_from_mapping(good, "hub.toml", {})
    assert cfg.modules[0].pose == Pose(1.0, 0.0, 90.0) and cfg.modules[1].pose is None
    assert cfg.mqtt.module == "hub" and cfg.publish and cfg.hub.hold_s == 0.2 and cfg.zones[0].name == "door"
    bad = [({"modules": [{"name": "a"}]}, "mqtt"),
           ({"mqtt": {"url": "mqtt://b"}}, "modules"),
           ({**good, "modules": [{"name": "a"}, {"name": "a"}]}, r"modules\[1\]\.name"),
           ({**good, "modules": [{"name": "hub"}]}, r"modules\[0\]\.name"),
           ({**good, "modules": [{"name": "a", "yaw": 1}]}, r"modules\[0\]\.yaw"),
           ({**good, "hub": {"gate": -1}}, r"hub\.gate"),
           ({**good, "zones": [{"name": "z", "polygon": [[0, 0], [1, 0], [1, 1]], "frame": "array"}]}, r"zones\[0\]\.frame"),
           ({**good, "server": {"stream_token": True}}, r"server\.stream_token"),
           ({**good, "daemon": {}}, "daemon")]
    for doc, key in bad:
        with pytest.raises(ConfigError, match=key):
            hub_config_from_mapping(doc, "hub.toml", {})


def test_demo_config_takes_only_the_site_tables(tmp_path):
    import argparse

    from server.demo import demo_config

    base = tmp_path / "emu.toml"
    base.write_text('[array]\nantennas = [[1.0, 0.0, 0.0], [1.2, 0.0, 0.0], [1.4, 0.0, 0.0]]\n')
    extra = tmp_path / "extra.toml"
    extra.write_text("[receivers]\nports = []\n")
    args = argparse.Namespace(config=str(extra), mqtt=None, module=None)
    with pytest.raises(ConfigError, match="receivers"):
        demo_config(str(base), args)
