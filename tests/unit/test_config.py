"""The daemon config file: a good file loads, each kind of mistake names its key."""

import pytest

from server.config import TOKEN_ENV, config_from_mapping, load_config
from xrloc_core.errors import ConfigError
from xrloc_core.geometry import paper_setup, setup_to_toml

RECEIVERS = "".join(f'[[receivers]]\nport = "/dev/ttyRX{i}"\n' for i in range(6))


def write(tmp_path, text):
    p = tmp_path / "xrloc.toml"
    p.write_text(setup_to_toml(paper_setup()) + text, encoding="utf-8")
    return str(p)


def test_full_file_loads_with_defaults(tmp_path):
    path = write(tmp_path, RECEIVERS + '[gateway]\nport = "/dev/ttyGW"\n[server]\nport = 8123\n'
                 '[mac]\njoin = "registered"\nsync_period_s = 50.0\n[calibration]\nfile = "cal.toml"\n')
    cfg = load_config(path, env={})
    assert [r.port for r in cfg.receivers] == [f"/dev/ttyRX{i}" for i in range(6)]
    assert cfg.receivers[0].baudrate == 921600
    assert cfg.gateway is not None and cfg.gateway.port == "/dev/ttyGW"
    assert cfg.server.port == 8123 and cfg.server.host == "127.0.0.1"
    assert cfg.mac.join == "registered" and cfg.mac.options["sync_period_s"] == 50.0
    assert cfg.calibration_file == str(tmp_path / "cal.toml")  # relative to the config file
    assert cfg.setup.array.n == 6


def test_gateway_is_optional(tmp_path):
    cfg = load_config(write(tmp_path, RECEIVERS), env={})
    assert cfg.gateway is None and cfg.calibration_file is None


def test_config_is_frozen(tmp_path):
    cfg = load_config(write(tmp_path, RECEIVERS), env={})
    with pytest.raises(AttributeError):
        cfg.server.port = 1  # type: ignore[misc]


@pytest.mark.parametrize("extra, key", [
    ('[server]\nport = "80"\n', "server.port"),
    ("[server]\nport = 70000\n", "server.port"),
    ('[server]\ndispatch = "gpu"\n', "server.dispatch"),
    ("[server]\nbogus = 1\n", "server.bogus"),
    ('[mac]\njoin = "closed"\n', "mac.join"),
    ("[mac]\nsync_period_s = -1.0\n", "mac.sync_period_s"),
    ("[mac]\nbogus_s = 1.0\n", "mac.bogus_s"),
    ("[mac]\nconfirm_blinks = 0\n", "mac.confirm_blinks"),
    ("[assembly]\ntimeout_s = 0\n", "assembly.timeout_s"),
    ("[gateway]\nbaudrate = 9600\n", "gateway.port"),
    ('[gateway]\nport = "/dev/ttyRX2"\n', "gateway.port"),
    ("[wat]\nx = 1\n", "wat"),
    ("[server]\nmax_stream_clients = 0\n", "server.max_stream_clients"),
    ('[server]\nstream_token = "yes"\n', "server.stream_token"),
    ("[server]\nstream_token = true\n", "server.stream_token"),  # no token to check
    ("[stream]\norigin = [1.0, 2.0]\n", "stream.origin"),
    ("[stream]\norigin = [1.0, 2.0, nan]\n", "stream.origin[2]"),
    ("[stream]\nyaw_deg = 720.0\n", "stream.yaw_deg"),
    ("[stream]\nsend_timeout_s = 0.0\n", "stream.send_timeout_s"),
    ("[stream]\nframe = \"unity\"\n", "stream.frame"),
])
def test_bad_values_name_the_key(tmp_path, extra, key):
    path = write(tmp_path, RECEIVERS + extra)
    with pytest.raises(ConfigError) as ei:
        load_config(path, env={})
    assert ei.value.key == key
    assert ei.value.path == path
    assert key in str(ei.value) and path in str(ei.value)


def test_receiver_count_must_match_the_array(tmp_path):
    five = "".join(f'[[receivers]]\nport = "/dev/ttyRX{i}"\n' for i in range(5))
    with pytest.raises(ConfigError) as ei:
        load_config(write(tmp_path, five), env={})
    assert ei.value.key == "receivers" and "6 antennas" in str(ei.value)


def test_duplicate_receiver_port_is_named(tmp_path):
    dup = RECEIVERS.replace("/dev/ttyRX3", "/dev/ttyRX1")
    with pytest.raises(ConfigError) as ei:
        load_config(write(tmp_path, dup), env={})
    assert ei.value.key == "receivers[3].port"


def test_receiver_without_port(tmp_path):
    bad = RECEIVERS.replace('port = "/dev/ttyRX4"', "baudrate = 115200")
    with pytest.raises(ConfigError) as ei:
        load_config(write(tmp_path, bad), env={})
    assert ei.value.key == "receivers[4].port"


def test_array_errors_come_from_the_shared_tables(tmp_path):
    p = tmp_path / "x.toml"
    p.write_text('[array]\nantennas = [[0,0,0]]\n[room]\nmin=[0,0]\nmax=[1,1]\n' + RECEIVERS, encoding="utf-8")
    with pytest.raises(ConfigError) as ei:
        load_config(str(p), env={})
    assert ei.value.key == "array.antennas"


def test_syntax_error_and_missing_file(tmp_path):
    p = tmp_path / "x.toml"
    p.write_text("[server\n", encoding="utf-8")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(str(p), env={})
    with pytest.raises(ConfigError, match="file not found"):
        load_config(str(tmp_path / "nope.toml"), env={})


def test_token_from_environment_wins_and_is_redacted(tmp_path):
    path = write(tmp_path, RECEIVERS + '[server]\napi_token = "from-file"\n')
    assert load_config(path, env={}).server.api_token == "from-file"
    cfg = load_config(path, env={TOKEN_ENV: "s3cret"})
    assert cfg.server.api_token == "s3cret" and cfg.token_required
    shown = cfg.redacted()
    assert shown["server"]["api_token"] == "***"
    assert "s3cret" not in repr(shown) and "from-file" not in repr(shown)


def test_mapping_api_without_a_file():
    doc = {"array": {"antennas": [[0, 0, 0], [0.2, 0, 0], [0.4, 0, 0]]},
           "room": {"min": [0, 0], "max": [2, 2]},
           "receivers": [{"port": f"/dev/r{i}", "baudrate": 115200} for i in range(3)]}
    cfg = config_from_mapping(doc, None, env={})
    assert cfg.path is None and cfg.receivers[2].baudrate == 115200
    doc["receivers"][1]["baudrate"] = True
    with pytest.raises(ConfigError) as ei:
        config_from_mapping(doc, None, env={})
    assert ei.value.key == "receivers[1].baudrate"


def test_shipped_example_config_is_valid():
    import os

    here = os.path.dirname(os.path.abspath(__file__))
    cfg = load_config(os.path.join(here, "..", "..", "deploy", "xrloc.toml"), env={})
    assert len(cfg.receivers) == 6 and cfg.gateway is not None
    assert cfg.server.state_dir == "/var/lib/xrloc"


def test_stream_placement_and_token(tmp_path):
    path = write(tmp_path, RECEIVERS + '[server]\napi_token = "t"\nstream_token = true\nmax_stream_clients = 8\n'
                 "[stream]\norigin = [1.0, 2.0, 0.5]\nyaw_deg = -90.0\ntag_z_sigma_m = 0.05\n")
    cfg = load_config(path, env={})
    assert cfg.stream.origin == (1.0, 2.0, 0.5) and cfg.stream.yaw_deg == -90.0 and cfg.stream.tag_z_sigma_m == 0.05
    assert cfg.server.stream_token and cfg.server.max_stream_clients == 8
    assert cfg.redacted()["stream"]["origin"] == [1.0, 2.0, 0.5] and cfg.redacted()["server"]["api_token"] == "***"
