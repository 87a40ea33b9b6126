"""The hub's configuration file (``xrloc hub --config HUB.toml``), validated into frozen records.

::

    [mqtt]                       # the broker (server/mqtt.py); module = the hub's own name there
    url = "mqtt://broker.local:1883"
    module = "hub"
    publish = true               # the hub's own hello, status, events, zones and fused locations

    [server]                     # as the daemon's: host, port, max_stream_clients, api_token, stream_token,
                                 # allowed_origins
    host = "0.0.0.0"
    port = 8100

    [stream]                     # as the daemon's: the site frame's placement for engines, limits
    tag_z_sigma_m = 0.1

    [hub]
    module_timeout_s = 3.0       # a module silent this long (status comes every second) is stale
    tag_timeout_s = 0.5          # a module's estimate of a tag older than this is not fused
    glide_s = 0.3                # handover glide time constant
    gate = 13.82                 # chi-square gate (2 dof) of two modules' estimates
    hold_s = 0.5                 # a better module becomes the reference after staying better this long

    [[modules]]                  # the modules to merge; a pose here overrides the module's [site]
    name = "living"
    x = 0.0
    y = 0.0
    yaw_deg = 0.0
    z = 0.0

    [[modules]]
    name = "bedroom"             # no pose: taken from the module's retained hello ([site] there)

    [[zones]]                    # in the site frame
    name = "doorway"
    polygon = [[2.6, 1.0], [3.4, 1.0], [3.4, 2.0], [2.6, 2.0]]

Every error is a :class:`~xrloc_core.errors.ConfigError` naming the file and the dotted key.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Any, Mapping

from xrloc_core import fusion
from xrloc_core.errors import ConfigError
from xrloc_core.fusion import Pose
from xrloc_core.geometry import load_toml
from xrloc_core.tables import reject_unknown, table
from xrloc_core.zones import Zone

from .config import (DEFAULT_MAX_STREAM_CLIENTS, MAX_STREAM_CLIENTS, TOKEN_ENV, StreamConfig, _bool, _float, _int,
                     _str, allowed_origins, stream_config)
from .mqtt import MqttSettings, mqtt_settings, topic_level
from .site import pose_from_table, zones_from_config

DEFAULT_HUB_PORT = 8100
DEFAULT_MODULE_TIMEOUT_S = 3.0
"""Three missed statuses (one a second): a module that lost power or its network is stale within
3 s; its retained status says ``offline`` after the broker's keep-alive (the last will)."""


@dataclass(frozen=True)
class ModuleEntry:
    """A module to merge: its name on the broker and, optionally, its pose in the site."""

    name: str
    pose: Pose | None = None


@dataclass(frozen=True)
class HubSettings:
    module_timeout_s: float = DEFAULT_MODULE_TIMEOUT_S
    tag_timeout_s: float = fusion.TIMEOUT_S
    glide_s: float = fusion.GLIDE_S
    gate: float = fusion.GATE_CHI2
    hold_s: float = fusion.HOLD_S


@dataclass(frozen=True)
class HubServer:
    host: str = "127.0.0.1"
    port: int = DEFAULT_HUB_PORT
    api_token: str = ""
    max_stream_clients: int = DEFAULT_MAX_STREAM_CLIENTS
    stream_token: bool = False
    allowed_origins: tuple[str, ...] = ()


@dataclass(frozen=True)
class HubConfig:
    mqtt: MqttSettings
    modules: tuple[ModuleEntry, ...]
    publish: bool = True
    server: HubServer = field(default_factory=HubServer)
    stream: StreamConfig = field(default_factory=StreamConfig)
    hub: HubSettings = field(default_factory=HubSettings)
    zones: tuple[Zone, ...] = ()
    path: str | None = None

    def redacted(self) -> dict[str, Any]:
        return {"path": self.path, "mqtt": {**self.mqtt.redacted(), "publish": self.publish},
                "server": {"host": self.server.host, "port": self.server.port,
                           "api_token": "***" if self.server.api_token else "",
                           "max_stream_clients": self.server.max_stream_clients,
                           "stream_token": self.server.stream_token,
                           "allowed_origins": list(self.server.allowed_origins)},
                "stream": {"origin": list(self.stream.origin), "yaw_deg": self.stream.yaw_deg,
                           "tag_z_sigma_m": self.stream.tag_z_sigma_m, "send_timeout_s": self.stream.send_timeout_s},
                "hub": {"module_timeout_s": self.hub.module_timeout_s, "tag_timeout_s": self.hub.tag_timeout_s,
                        "glide_s": self.hub.glide_s, "gate": self.hub.gate, "hold_s": self.hub.hold_s},
                "modules": [{"name": m.name, "pose": None if m.pose is None else m.pose.as_dict()} for m in self.modules],
                "zones": [z.describe() for z in self.zones]}


def hub_config_from_mapping(doc: Mapping[str, Any], path: str | None = None,
                            env: Mapping[str, str] | None = None) -> HubConfig:
    env = os.environ if env is None else env
    known = {"mqtt", "server", "stream", "hub", "modules", "zones"}
    for k in doc:
        if k not in known:
            raise ConfigError(path, k, f"unknown table (allowed: {', '.join(sorted(known))})")
    mq = table(doc, "mqtt", path, required=True)
    publish = _bool(mq.get("publish", True), path, "mqtt.publish")
    mqtt = mqtt_settings({k: v for k, v in mq.items() if k != "publish"}, path, env, default_module="hub")

    mods = doc.get("modules")
    if not isinstance(mods, list) or not mods:
        raise ConfigError(path, "modules", "missing [[modules]] entries: the modules to merge, each with a name")
    modules = []
    seen: set[str] = set()
    for i, m in enumerate(mods):
        key = f"modules[{i}]"
        if not isinstance(m, Mapping):
            raise ConfigError(path, key, "must be a table with a name")
        reject_unknown(m, {"name", "x", "y", "yaw_deg", "z"}, key, path)
        if "name" not in m:
            raise ConfigError(path, f"{key}.name", "missing: the module's name on the broker ([mqtt] module there)")
        name = topic_level(m["name"], path, f"{key}.name")
        if name in seen:
            raise ConfigError(path, f"{key}.name", f"module {name!r} listed twice")
        if name == mqtt.module and publish:
            raise ConfigError(path, f"{key}.name", f"{name!r} is the hub's own name ([mqtt] module)")
        seen.add(name)
        pose_keys = {k: v for k, v in m.items() if k != "name"}
        modules.append(ModuleEntry(name, pose_from_table(pose_keys, path, key) if pose_keys else None))

    srv = table(doc, "server", path)
    reject_unknown(srv, {"host", "port", "api_token", "max_stream_clients", "stream_token", "allowed_origins"},
                   "server", path)
    d = HubServer()
    token = _str(srv.get("api_token", d.api_token), path, "server.api_token", empty=True)
    if env.get(TOKEN_ENV):
        token = env[TOKEN_ENV]
    server = HubServer(host=_str(srv.get("host", d.host), path, "server.host"),
                       port=_int(srv.get("port", d.port), path, "server.port", 0, 65535), api_token=token,
                       max_stream_clients=_int(srv.get("max_stream_clients", d.max_stream_clients), path,
                                               "server.max_stream_clients", 1, MAX_STREAM_CLIENTS),
                       stream_token=_bool(srv.get("stream_token", d.stream_token), path, "server.stream_token"),
                       allowed_origins=tuple(allowed_origins(srv, path)))
    if server.stream_token and not server.api_token:
        raise ConfigError(path, "server.stream_token", f"needs a token to check: set {TOKEN_ENV} or server.api_token")

    stream = stream_config(doc, path)

    h = table(doc, "hub", path)
    reject_unknown(h, {"module_timeout_s", "tag_timeout_s", "glide_s", "gate", "hold_s"}, "hub", path)
    dh = HubSettings()
    hub = HubSettings(
        module_timeout_s=_float(h.get("module_timeout_s", dh.module_timeout_s), path, "hub.module_timeout_s", 0.1, 3600.0),
        tag_timeout_s=_float(h.get("tag_timeout_s", dh.tag_timeout_s), path, "hub.tag_timeout_s", 0.01, 60.0),
        glide_s=_float(h.get("glide_s", dh.glide_s), path, "hub.glide_s", 0.0, 60.0),
        gate=_float(h.get("gate", dh.gate), path, "hub.gate", 0.1, 1e6),
        hold_s=_float(h.get("hold_s", dh.hold_s), path, "hub.hold_s", 0.0, 60.0))

    zones = zones_from_config(doc.get("zones"), path, site=None, frames=("site",))
    return HubConfig(mqtt, tuple(modules), publish, server, stream, hub, zones, path)


def load_hub_config(path: str, env: Mapping[str, str] | None = None) -> HubConfig:
    return hub_config_from_mapping(load_toml(path), path, env)
