"""The daemon's configuration file (``/etc/xrloc/xrloc.toml``), validated into frozen records.

The ``[array]``, ``[room]`` and ``[noise]`` tables are those of ``xrloc replay``
(:func:`xrloc_core.geometry.setup_from_mapping`). The daemon adds::

    [[receivers]]                  # one per antenna, in [array] order
    port = "/dev/serial/by-id/usb-XRLoc_EVB1000_0001-if00"
    baudrate = 921600              # optional (USB CDC ignores it)

    [gateway]                      # optional: without it the MAC is off, tags blink unscheduled
    port = "/dev/serial/by-id/usb-XRLoc_LoRa_GW-if00"
    baudrate = 115200

    [server]
    host = "127.0.0.1"
    port = 8000
    state_dir = "/var/lib/xrloc"
    api_token = ""                 # prefer the credential file or XRLOC_API_TOKEN (below)
    allowed_origins = []           # browser origins besides the daemon's own that may write and stream
    max_body_bytes = 2097152       # larger request bodies are refused (413) before they are parsed
    dispatch = "inline"            # "inline" or "pool": where the particle filters run
    pool_workers = 2
    max_stream_clients = 64        # WebSocket stream clients at once
    stream_token = false           # true: the stream needs the API token too (?token=, or an auth message)

    [stream]                       # docs/stream.md
    origin = [0.0, 0.0, 0.0]       # where the array frame's origin is in the room frame (m)
    yaw_deg = 0.0                  # the array frame's turn about the vertical in the room frame
    tag_z_sigma_m = 0.1            # how far tags stray from [room] tag_z (1 sigma): the z variance
    send_timeout_s = 5.0           # a client whose send blocks this long is dropped

    [assembly]
    timeout_s = 0.02               # a blink is complete when all receivers reported or this passed

    [mac]
    join = "open"                  # or "registered": only tags created through the API may join
    sync_period_s = 100.0          # other keys go to the MAC controller's MacConfig

    [calibration]
    file = "/etc/xrloc/calibration.toml"   # optional

    [mqtt]                         # optional: publish to a broker (server/mqtt.py, docs/hub.md)
    url = "mqtt://broker.local:1883"

    [site]                         # optional: this module's pose in a site of modules (server/site.py)
    x = 0.0
    y = 0.0
    yaw_deg = 0.0

    [[zones]]                      # optional: named floor polygons, enter / leave events
    name = "sofa"
    polygon = [[0.5, 1.0], [2.0, 1.0], [2.0, 2.2], [0.5, 2.2]]

Every error is a :class:`~xrloc_core.errors.ConfigError` naming the file and the dotted key.
The API token, first found first: ``XRLOC_API_TOKEN`` in the environment, the systemd credential
``api-token`` (``$CREDENTIALS_DIRECTORY/api-token``, which the unit loads from the root-only
``/etc/xrloc/api-token``), ``server.api_token``.
"""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass, field
from typing import Any, Mapping

from xrloc_core.errors import ConfigError
from xrloc_core.geometry import Setup, load_toml, setup_from_mapping
from xrloc_core.tables import reject_unknown, table

from xrloc_core.fusion import Pose
from xrloc_core.zones import Zone

from .guard import DEFAULT_MAX_BODY_BYTES, normalise_origin
from .mac import config_from_options
from .mqtt import MqttSettings, mqtt_settings
from .site import pose_from_table, zones_from_config

DEFAULT_CONFIG_PATH = "/etc/xrloc/xrloc.toml"
TOKEN_ENV = "XRLOC_API_TOKEN"
TOKEN_CREDENTIAL = "api-token"
"""The token's name among the service's credentials (``LoadCredential=api-token:...`` in the unit)."""
MIN_BODY_BYTES = 4096
"""Below this even a tag or a calibration point would not fit."""
MAX_BODY_BYTES = 64 << 20
DEFAULT_RECEIVER_BAUD = 921600
"""The EVB1000 firmware's USB CDC port; the rate is nominal on USB but a real UART bridge needs it."""
DEFAULT_GATEWAY_BAUD = 115200
"""Typical USB-UART bridge rate of an SX1272 host board; the MAC traffic is a few hundred B/s."""
DEFAULT_ASSEMBLY_TIMEOUT_S = 0.02
"""All six reports of one blink reach the host within ~2 ms over USB, but a busy host can leave a
reader unscheduled for tens of ms. Only blinks that really miss a receiver wait this long (complete
ones go out at once), so the wait is sized for a loaded host rather than for the wire."""
MAX_POOL_WORKERS = 16
"""More filter threads than this only contend on a small machine; the GIL-free kernels scale to cores."""
DEFAULT_MAX_STREAM_CLIENTS = 64
"""A room of headsets, viewers and tools; each costs a few microseconds per fix (docs/stream.md)."""
MAX_STREAM_CLIENTS = 4096
DEFAULT_TAG_Z_SIGMA_M = 0.1
"""A tag worn on a wrist or held in a hand strays about 10 cm (1 sigma) from the room's tag height."""
DEFAULT_SEND_TIMEOUT_S = 5.0
"""A client that has not taken a frame for 5 s has stopped reading (an engine reads every frame)."""
SECRET_KEYS = frozenset({"server.api_token"})


@dataclass(frozen=True)
class PortConfig:
    """One serial device: ``port`` is a path or a pyserial URL, ``baudrate`` in bit/s."""

    port: str
    baudrate: int


@dataclass(frozen=True)
class ServerConfig:
    host: str = "127.0.0.1"
    port: int = 8000
    state_dir: str = "/var/lib/xrloc"
    api_token: str = ""
    dispatch: str = "inline"
    pool_workers: int = 2
    max_stream_clients: int = DEFAULT_MAX_STREAM_CLIENTS
    stream_token: bool = False
    allowed_origins: tuple[str, ...] = ()
    max_body_bytes: int = DEFAULT_MAX_BODY_BYTES


@dataclass(frozen=True)
class StreamConfig:
    """``[stream]``: the array's placement in the room frame (metres, degrees) and stream limits."""

    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw_deg: float = 0.0
    tag_z_sigma_m: float = DEFAULT_TAG_Z_SIGMA_M
    send_timeout_s: float = DEFAULT_SEND_TIMEOUT_S


@dataclass(frozen=True)
class MacSettings:
    """``join`` is the daemon's admission policy; ``options`` are handed to ``MacConfig`` as is."""

    join: str = "open"
    options: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class DaemonConfig:
    """The whole validated file. ``path`` is where it came from (``None`` when built in memory)."""

    setup: Setup
    receivers: tuple[PortConfig, ...]
    gateway: PortConfig | None
    server: ServerConfig
    mac: MacSettings
    assembly_timeout_s: float = DEFAULT_ASSEMBLY_TIMEOUT_S
    calibration_file: str | None = None
    path: str | None = None
    stream: StreamConfig = field(default_factory=StreamConfig)
    mqtt: MqttSettings | None = None
    site: Pose | None = None
    zones: tuple[Zone, ...] = ()

    @property
    def token_required(self) -> bool:
        return bool(self.server.api_token)

    def redacted(self) -> dict[str, Any]:
        """A JSON-able view for GET /v1/config, with secrets replaced by ``"***"``."""
        arr = self.setup.array
        room = self.setup.room
        return {
            "path": self.path,
            "array": {"frequency_hz": arr.frequency_hz, "antennas": arr.antennas.tolist(),
                      "fingerprint": arr.fingerprint()},
            "room": {"min": list(room.min), "max": list(room.max), "tag_z": room.tag_z},
            "noise": {"sigma_tdoa_ps": self.setup.noise.sigma_tdoa_s * 1e12,
                      "sigma_pdoa_deg": math.degrees(self.setup.noise.sigma_pdoa_rad)},
            "receivers": [dataclasses.asdict(r) for r in self.receivers],
            "gateway": None if self.gateway is None else dataclasses.asdict(self.gateway),
            "server": {**dataclasses.asdict(self.server),
                       "api_token": "***" if self.server.api_token else ""},
            "assembly": {"timeout_s": self.assembly_timeout_s},
            "mac": {"join": self.mac.join, **dict(self.mac.options)},
            "calibration": {"file": self.calibration_file},
            "stream": {"origin": list(self.stream.origin), "yaw_deg": self.stream.yaw_deg,
                       "tag_z_sigma_m": self.stream.tag_z_sigma_m, "send_timeout_s": self.stream.send_timeout_s},
            "mqtt": None if self.mqtt is None else self.mqtt.redacted(),
            "site": None if self.site is None else self.site.as_dict(),
            "zones": [z.describe() for z in self.zones],
        }


# -- validation helpers ----------------------------------------------------------------------------

def _str(value: Any, path: str | None, key: str, *, empty: bool = False) -> str:
    if not isinstance(value, str) or (not empty and not value.strip()):
        raise ConfigError(path, key, f"expected a {'string' if empty else 'non-empty string'}, got {value!r}")
    return value


def _int(value: Any, path: str | None, key: str, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ConfigError(path, key, f"expected an integer, got {value!r}")
    if not lo <= value <= hi:
        raise ConfigError(path, key, f"must be between {lo} and {hi}, got {value}")
    return value


def _float(value: Any, path: str | None, key: str, lo: float, hi: float) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConfigError(path, key, f"expected a number, got {value!r}")
    if not lo <= value <= hi:
        raise ConfigError(path, key, f"must be between {lo:g} and {hi:g}, got {value:g}")
    return float(value)


def _bool(value: Any, path: str | None, key: str) -> bool:
    if not isinstance(value, bool):
        raise ConfigError(path, key, f"expected true or false, got {value!r}")
    return value


def _choice(value: Any, path: str | None, key: str, choices: tuple[str, ...]) -> str:
    if value not in choices:
        raise ConfigError(path, key, f"must be one of {', '.join(repr(c) for c in choices)}, got {value!r}")
    return value


def _port(tbl: Any, path: str | None, prefix: str, default_baud: int) -> PortConfig:
    if not isinstance(tbl, Mapping):
        raise ConfigError(path, prefix, "must be a table with a 'port' key")
    reject_unknown(tbl, {"port", "baudrate"}, prefix, path)
    if "port" not in tbl:
        raise ConfigError(path, f"{prefix}.port", "missing serial device path")
    port = _str(tbl["port"], path, f"{prefix}.port")
    baud = _int(tbl.get("baudrate", default_baud), path, f"{prefix}.baudrate", 1200, 16_000_000)
    return PortConfig(port, baud)


def _check_mac(options: Mapping[str, Any], join: str, path: str | None) -> None:
    """Let the MAC controller validate its own keys; its errors get this file's path."""
    try:
        config_from_options(dict(options), join)
    except ConfigError as exc:
        raise ConfigError(path, exc.key, exc.reason) from None
    except TypeError as exc:
        raise ConfigError(path, "mac", f"invalid value: {exc}") from None


def config_from_mapping(doc: Mapping[str, Any], path: str | None = None,
                        env: Mapping[str, str] | None = None) -> DaemonConfig:
    """Validate a parsed TOML document; ``env`` (default ``os.environ``) supplies overrides."""
    env = os.environ if env is None else env
    known = {"array", "room", "noise", "receivers", "gateway", "server", "assembly", "mac", "calibration", "stream",
             "mqtt", "site", "zones"}
    for k in doc:
        if k not in known:
            raise ConfigError(path, k, f"unknown table (allowed: {', '.join(sorted(known))})")
    setup = setup_from_mapping(doc, path)

    recs = doc.get("receivers")
    if not isinstance(recs, list) or not recs:
        raise ConfigError(path, "receivers", "missing [[receivers]] entries (one per antenna, in array order)")
    receivers = tuple(_port(r, path, f"receivers[{i}]", DEFAULT_RECEIVER_BAUD) for i, r in enumerate(recs))
    if len(receivers) != setup.array.n:
        raise ConfigError(path, "receivers",
                          f"{len(receivers)} receivers configured but [array] has {setup.array.n} antennas")
    seen: dict[str, int] = {}
    for i, r in enumerate(receivers):
        if r.port in seen:
            raise ConfigError(path, f"receivers[{i}].port", f"same device as receivers[{seen[r.port]}]")
        seen[r.port] = i

    gateway = None
    if "gateway" in doc:
        gateway = _port(doc["gateway"], path, "gateway", DEFAULT_GATEWAY_BAUD)
        if gateway.port in seen:
            raise ConfigError(path, "gateway.port", f"same device as receivers[{seen[gateway.port]}]")

    srv = table(doc, "server", path)
    reject_unknown(srv, {"host", "port", "state_dir", "api_token", "dispatch", "pool_workers", "max_stream_clients",
                         "stream_token", "allowed_origins", "max_body_bytes"}, "server", path)
    d = ServerConfig()
    token = _str(srv.get("api_token", d.api_token), path, "server.api_token", empty=True)
    credential = _credential(env, TOKEN_CREDENTIAL)
    if credential is not None:
        token = credential
    if env.get(TOKEN_ENV):
        token = env[TOKEN_ENV]
    origins = allowed_origins(srv, path)
    server = ServerConfig(
        host=_str(srv.get("host", d.host), path, "server.host"),
        port=_int(srv.get("port", d.port), path, "server.port", 0, 65535),
        state_dir=_str(srv.get("state_dir", d.state_dir), path, "server.state_dir"),
        api_token=token,
        dispatch=_choice(srv.get("dispatch", d.dispatch), path, "server.dispatch", ("inline", "pool")),
        pool_workers=_int(srv.get("pool_workers", d.pool_workers), path, "server.pool_workers", 1,
                          MAX_POOL_WORKERS),
        max_stream_clients=_int(srv.get("max_stream_clients", d.max_stream_clients), path,
                                "server.max_stream_clients", 1, MAX_STREAM_CLIENTS),
        stream_token=_bool(srv.get("stream_token", d.stream_token), path, "server.stream_token"),
        allowed_origins=tuple(origins),
        max_body_bytes=_int(srv.get("max_body_bytes", d.max_body_bytes), path, "server.max_body_bytes",
                            MIN_BODY_BYTES, MAX_BODY_BYTES),
    )
    if server.stream_token and not server.api_token:
        raise ConfigError(path, "server.stream_token",
                          f"needs a token to check: set {TOKEN_ENV} or server.api_token, or stream_token = false")

    asm = table(doc, "assembly", path)
    reject_unknown(asm, {"timeout_s"}, "assembly", path)
    timeout = _float(asm.get("timeout_s", DEFAULT_ASSEMBLY_TIMEOUT_S), path, "assembly.timeout_s", 1e-4, 1.0)

    mac_t = table(doc, "mac", path)
    join = _choice(mac_t.get("join", "open"), path, "mac.join", ("open", "registered"))
    options = {k: v for k, v in mac_t.items() if k != "join"}
    if "sync_period_s" in options:
        _float(options["sync_period_s"], path, "mac.sync_period_s", 1.0, 3600.0)
    _check_mac(options, join, path)

    cal = table(doc, "calibration", path)
    reject_unknown(cal, {"file"}, "calibration", path)
    cal_file = _str(cal["file"], path, "calibration.file") if "file" in cal else None
    if cal_file is not None and path is not None and not os.path.isabs(cal_file):
        cal_file = os.path.join(os.path.dirname(os.path.abspath(path)), cal_file)

    stream = stream_config(doc, path)

    mqtt = mqtt_settings(doc["mqtt"], path, env) if "mqtt" in doc else None
    site = pose_from_table(doc["site"], path, "site") if "site" in doc else None
    zones = zones_from_config(doc.get("zones"), path, site=site, frames=("array", "site"))

    return DaemonConfig(setup, receivers, gateway, server, MacSettings(join, options), timeout, cal_file, path,
                        stream, mqtt, site, zones)


def _credential(env: Mapping[str, str], name: str) -> str | None:
    """A systemd credential's text (``$CREDENTIALS_DIRECTORY/name``, stripped), ``None`` without one;
    an empty or unreadable one is an error rather than a silently open API."""
    folder = env.get("CREDENTIALS_DIRECTORY")
    if not folder:
        return None
    file = os.path.join(folder, name)
    if not os.path.exists(file):
        return None
    try:
        with open(file, encoding="utf-8") as f:
            text = f.read().strip()
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(file, "api_token", f"cannot read the credential: {exc}") from None
    if not text:
        raise ConfigError(file, "api_token", "the credential is empty (deploy/install.sh writes one; remove "
                          "LoadCredential= from the unit to run without a token)")
    return text


def allowed_origins(srv: Mapping[str, Any], path: str | None) -> list[str]:
    """``[server] allowed_origins`` (the daemon's and the hub's)."""
    origins = srv.get("allowed_origins", [])
    if not isinstance(origins, list):
        raise ConfigError(path, "server.allowed_origins", f"expected a list of origins, got {origins!r}")
    for i, o in enumerate(origins):
        if not isinstance(o, str) or (o != "*" and normalise_origin(o) is None):
            raise ConfigError(path, f"server.allowed_origins[{i}]",
                              f"expected an origin like \"https://xr.example\" or \"http://tv.local:8000\" "
                              f"(or \"*\" for any), got {o!r}")
    return origins


def stream_config(doc: Mapping[str, Any], path: str | None) -> StreamConfig:
    """The ``[stream]`` table (the daemon's and the hub's)."""
    st = table(doc, "stream", path)
    reject_unknown(st, {"origin", "yaw_deg", "tag_z_sigma_m", "send_timeout_s"}, "stream", path)
    ds = StreamConfig()
    origin = st.get("origin", list(ds.origin))
    if not isinstance(origin, list) or len(origin) != 3:
        raise ConfigError(path, "stream.origin", f"expected [x, y, z] in metres, got {origin!r}")
    return StreamConfig(
        origin=tuple(_float(v, path, f"stream.origin[{i}]", -1e4, 1e4) for i, v in enumerate(origin)),  # type: ignore[arg-type]
        yaw_deg=_float(st.get("yaw_deg", ds.yaw_deg), path, "stream.yaw_deg", -360.0, 360.0),
        tag_z_sigma_m=_float(st.get("tag_z_sigma_m", ds.tag_z_sigma_m), path, "stream.tag_z_sigma_m", 0.0, 10.0),
        send_timeout_s=_float(st.get("send_timeout_s", ds.send_timeout_s), path, "stream.send_timeout_s", 0.05, 600.0),
    )


def load_config(path: str = DEFAULT_CONFIG_PATH, env: Mapping[str, str] | None = None) -> DaemonConfig:
    """Read and validate the daemon config file; raises :class:`ConfigError`."""
    return config_from_mapping(load_toml(path), path, env)
