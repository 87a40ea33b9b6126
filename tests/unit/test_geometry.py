import math

import numpy as np
import pytest

from xrloc_core.errors import ConfigError
from xrloc_core.geometry import (ArrayGeometry, load_setup, paper_setup, setup_from_mapping,
                                 setup_to_toml)

ANTS = [[1.0 + 0.2 * i, 0.0, 0.0] for i in range(6)]


def doc(**over):
    d = {"array": {"frequency_hz": 3494.4e6, "antennas": ANTS},
         "room": {"min": [0.0, 0.0], "max": [3.0, 3.0]}}
    for k, v in over.items():
        table, key = k.split("__")
        if v is None:
            d[table].pop(key, None)
        else:
            d.setdefault(table, {})[key] = v
    return d


def test_wavelength_channel_1_is_85_79_mm():
    s = setup_from_mapping(doc(array__frequency_hz=None, array__channel=1))
    assert s.array.wavelength_m == pytest.approx(0.0857916, abs=1e-6)
    assert setup_from_mapping(doc(array__frequency_hz=None, array__channel=5)).array.frequency_hz == 6489.6e6


def test_defaults_noise_and_tag_height():
    s = setup_from_mapping(doc())
    assert s.noise.sigma_tdoa_s == pytest.approx(150e-12)
    assert s.noise.sigma_pdoa_rad == pytest.approx(math.radians(5))
    assert s.noise.sigma_toa_s == pytest.approx(150e-12 / math.sqrt(2))
    assert s.room.tag_z == 0.0
    assert s.array.aperture_m == pytest.approx(1.0)


@pytest.mark.parametrize("over,key", [
    ({"array__antennas": [[0, 0, 0], [1, 0, 0]]}, "array.antennas"),
    ({"array__antennas": [[0, 0, 0], [1, 0], [2, 0, 0]]}, "array.antennas[1]"),
    ({"array__antennas": [[0, 0, 0], [0, 0, 0], [2, 0, 0]]}, "array.antennas"),
    ({"array__channel": 6, "array__frequency_hz": None}, "array.channel"),
    ({"array__channel": 1}, "array.channel"),
    ({"array__frequency_hz": -1.0}, "array.frequency_hz"),
    ({"array__frequency_hz": "3.5 GHz"}, "array.frequency_hz"),
    ({"array__gain": 3}, "array.gain"),
    ({"room__max": [0.0, 3.0]}, "room.max"),
    ({"room__min": None}, "room.min"),
    ({"noise__sigma_pdoa_deg": 0}, "noise.sigma_pdoa_deg"),
    ({"noise__sigma_tdoa": 150}, "noise.sigma_tdoa"),
])
def test_bad_config_names_the_key(over, key):
    with pytest.raises(ConfigError) as info:
        setup_from_mapping(doc(**over), "array.toml")
    assert info.value.key == key
    assert str(info.value).startswith(f"array.toml: {key}: ")


def test_missing_table_and_bad_toml(tmp_path):
    with pytest.raises(ConfigError) as info:
        setup_from_mapping({"room": {"min": [0, 0], "max": [1, 1]}}, "x.toml")
    assert info.value.key == "array"
    bad = tmp_path / "bad.toml"
    bad.write_text("[array\n", encoding="utf-8")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_setup(str(bad))
    with pytest.raises(ConfigError, match="file not found"):
        load_setup(str(tmp_path / "none.toml"))


def test_toml_round_trip(tmp_path):
    s = paper_setup((4.0, 3.0))
    f = tmp_path / "a.toml"
    f.write_text(setup_to_toml(s), encoding="utf-8")
    back = load_setup(str(f))
    np.testing.assert_allclose(back.array.antennas, s.array.antennas)
    assert back.room == s.room
    assert back.noise.sigma_pdoa_rad == pytest.approx(s.noise.sigma_pdoa_rad)
    assert back.array.fingerprint() == s.array.fingerprint()


def test_fingerprint_changes_with_geometry():
    a = ArrayGeometry(np.array(ANTS))
    moved = np.array(ANTS)
    moved[2, 0] += 0.001
    assert a.fingerprint() != ArrayGeometry(moved).fingerprint()
    assert a.fingerprint() != ArrayGeometry(np.array(ANTS), 3993.6e6).fingerprint()
