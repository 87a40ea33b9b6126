"""MQTT for xrloc: the ``[mqtt]`` settings, a client on the event loop, and its supervisor.

The client is Eclipse Paho (``paho-mqtt`` 2), run on the daemon's own event loop through Paho's
external-loop interface (the socket callbacks ``on_socket_open / close / register_write /
unregister_write`` and ``loop_read / loop_write / loop_misc``), as aiomqtt and Home Assistant run
it. Publishing is then a plain call that queues the packet and writes what the socket takes at once:
about 20 us per QoS-0 message, where aiomqtt's ``await publish()`` takes five loop iterations per
message (docs/hub.md compares the libraries). Only the blocking part, the TCP (and TLS) connect, runs
in a thread.

:class:`MqttClient` is one connection (connect, publish, subscribe, ``lost``); :class:`Supervisor`
keeps one up: connect -> run the session until the connection is lost -> back off
min(base * 2^n, 30 s) with jitter -> again, resetting the back-off once a session got going. It
counts connects, failed attempts and losses for ``/v1/status``.

``[mqtt]`` (daemon and hub)::

    [mqtt]
    url = "mqtt://broker.local:1883"   # mqtts:// for TLS (port 8883 by default)
    module = "living-room"             # this module's name in the topics (default: the host name)
    prefix = "xrloc"                   # topic prefix
    ca_file = "/etc/ssl/certs/my-ca.pem"   # mqtts: the CA to trust (default: the system's)
    username = "xrloc"
    password_file = "/etc/xrloc/mqtt-password"   # or XRLOC_MQTT_PASSWORD
    max_rate_hz = 0.0                  # per tag location messages at most this often (0: every fix)
    keepalive_s = 15
    home_assistant = false             # Home Assistant MQTT discovery: each tag a device_tracker
    discovery_prefix = "homeassistant"
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import os
import random
import re
import select
import socket
import ssl
import threading
import time
import urllib.parse
from dataclasses import dataclass
from typing import Any, Awaitable, Callable, Mapping

from xrloc_core.errors import ConfigError
from xrloc_core.tables import reject_unknown

log = logging.getLogger(__name__)

PASSWORD_ENV = "XRLOC_MQTT_PASSWORD"
DEFAULT_PORT = 1883
DEFAULT_TLS_PORT = 8883
DEFAULT_PREFIX = "xrloc"
DEFAULT_KEEPALIVE_S = 15
"""The broker declares the client dead after 1.5 keep-alives without a packet, and publishes its
last will: 22 s from a module's power cut to ``offline``. Status goes out every second anyway, so
the keep-alive ping costs nothing while the module runs."""
CONNECT_TIMEOUT_S = 10.0
"""TCP connect, TLS handshake and CONNACK: a broker on a LAN answers in milliseconds."""
BACKOFF_BASE_S = 0.5
BACKOFF_MAX_S = 30.0
"""Reconnect delays double from half a second to 30 s (with +-25 % jitter, so that the modules of a
site do not all knock at a restarted broker in the same millisecond)."""
SETTLED_S = 5.0
"""A session that lasted this long resets the back-off: a broker that accepts and drops at once
keeps being retried slowly."""
MISC_PERIOD_S = 1.0
"""Paho's housekeeping (keep-alive pings, timeouts) wants a call about once a second."""
SNDBUF_BYTES = 64 * 1024
"""Kernel send buffer of the broker connection: 200 fixes. With the broker slow the socket fills,
Paho holds what did not fit, and the publisher stops handing it more (its own buffer keeps only the
newest fix per tag), instead of megabytes of stale fixes in an autotuned buffer."""
READ_BURST = 256
"""Packets read per readable event at most (then other tasks get their turn)."""
_TOPIC_LEVEL_RE = re.compile(r"^[^+#/\x00]+$")


@dataclass(frozen=True)
class MqttSettings:
    """``[mqtt]`` validated (module docstring)."""

    url: str
    host: str
    port: int
    tls: bool
    module: str
    prefix: str = DEFAULT_PREFIX
    ca_file: str | None = None
    username: str | None = None
    password: str | None = None
    max_rate_hz: float = 0.0
    keepalive_s: int = DEFAULT_KEEPALIVE_S
    home_assistant: bool = False
    discovery_prefix: str = "homeassistant"

    def topic(self, *levels: str) -> str:
        """``{prefix}/{module}/...``"""
        return "/".join((self.prefix, self.module) + levels)

    def redacted(self) -> dict[str, Any]:
        return {"url": self.url, "module": self.module, "prefix": self.prefix, "ca_file": self.ca_file,
                "username": self.username, "password": "***" if self.password else None,
                "max_rate_hz": self.max_rate_hz, "keepalive_s": self.keepalive_s,
                "home_assistant": self.home_assistant, "discovery_prefix": self.discovery_prefix}


def topic_level(value: Any, path: str | None, key: str) -> str:
    """A name that can stand as one topic level: no ``/``, ``+``, ``#``."""
    if not isinstance(value, str) or not _TOPIC_LEVEL_RE.match(value) or value != value.strip():
        raise ConfigError(path, key, f"must be a non-empty name without '/', '+', '#' or surrounding spaces, "
                                     f"got {value!r}")
    return value


def parse_url(url: Any, path: str | None = None, key: str = "mqtt.url") -> tuple[str, int, bool]:
    """``mqtt://host[:port]`` or ``mqtts://host[:port]`` -> (host, port, tls)."""
    if not isinstance(url, str):
        raise ConfigError(path, key, f"expected a URL such as 'mqtt://broker.local:1883', got {url!r}")
    parts = urllib.parse.urlsplit(url.strip())
    if parts.scheme not in ("mqtt", "mqtts") or not parts.hostname:
        raise ConfigError(path, key, f"expected mqtt://HOST[:PORT] or mqtts://HOST[:PORT], got {url!r}")
    if parts.path not in ("", "/") or parts.query or parts.username or parts.password:
        raise ConfigError(path, key, f"the URL names only the broker (credentials go in username and "
                                     f"password_file), got {url!r}")
    tls = parts.scheme == "mqtts"
    try:
        port = parts.port or (DEFAULT_TLS_PORT if tls else DEFAULT_PORT)
    except ValueError:
        raise ConfigError(path, key, f"bad port in {url!r}") from None
    return parts.hostname, port, tls


def mqtt_settings(tbl: Any, path: str | None, env: Mapping[str, str], *, default_module: str | None = None) -> MqttSettings:
    """Validate an ``[mqtt]`` table; every error names its key."""
    if not isinstance(tbl, Mapping):
        raise ConfigError(path, "mqtt", "must be a table")
    reject_unknown(tbl, {"url", "module", "prefix", "ca_file", "username", "password_file", "max_rate_hz",
                         "keepalive_s", "home_assistant", "discovery_prefix"}, "mqtt", path)
    if "url" not in tbl:
        raise ConfigError(path, "mqtt.url", "missing: the broker, e.g. 'mqtt://broker.local:1883'")
    host, port, tls = parse_url(tbl["url"], path)
    module = topic_level(tbl.get("module", default_module or socket.gethostname().split(".")[0] or "xrloc"),
                         path, "mqtt.module")
    prefix = tbl.get("prefix", DEFAULT_PREFIX)
    if not isinstance(prefix, str) or not prefix or any(not _TOPIC_LEVEL_RE.match(p) for p in prefix.split("/")):
        raise ConfigError(path, "mqtt.prefix", f"must be topic levels without '+', '#' or empty levels, got {prefix!r}")
    ca_file = tbl.get("ca_file")
    if ca_file is not None:
        if not isinstance(ca_file, str) or not ca_file:
            raise ConfigError(path, "mqtt.ca_file", f"expected a file path, got {ca_file!r}")
        if not tls:
            raise ConfigError(path, "mqtt.ca_file", "a CA file is for mqtts:// URLs")
        ca_file = _relative(ca_file, path)
        if not os.path.isfile(ca_file):
            raise ConfigError(path, "mqtt.ca_file", f"no such file: {ca_file}")
    username = tbl.get("username")
    if username is not None and (not isinstance(username, str) or not username):
        raise ConfigError(path, "mqtt.username", f"expected a non-empty string, got {username!r}")
    password = None
    if "password_file" in tbl:
        pf = tbl["password_file"]
        if not isinstance(pf, str) or not pf:
            raise ConfigError(path, "mqtt.password_file", f"expected a file path, got {pf!r}")
        try:
            with open(_relative(pf, path), encoding="utf-8") as fh:
                password = fh.read().strip("\r\n")
        except OSError as exc:
            raise ConfigError(path, "mqtt.password_file", f"cannot read {pf}: {exc.strerror}") from None
    if env.get(PASSWORD_ENV):
        password = env[PASSWORD_ENV]
    if password is not None and username is None:
        raise ConfigError(path, "mqtt.username", "a password needs a username")
    rate = tbl.get("max_rate_hz", 0.0)
    if isinstance(rate, bool) or not isinstance(rate, (int, float)) or not math.isfinite(rate) or not 0 <= rate <= 1000:
        raise ConfigError(path, "mqtt.max_rate_hz", f"must be 0 (every fix) to 1000 Hz, got {rate!r}")
    keep = tbl.get("keepalive_s", DEFAULT_KEEPALIVE_S)
    if isinstance(keep, bool) or not isinstance(keep, int) or not 5 <= keep <= 3600:
        raise ConfigError(path, "mqtt.keepalive_s", f"must be an integer from 5 to 3600 s, got {keep!r}")
    ha = tbl.get("home_assistant", False)
    if not isinstance(ha, bool):
        raise ConfigError(path, "mqtt.home_assistant", f"expected true or false, got {ha!r}")
    disc = topic_level(tbl.get("discovery_prefix", "homeassistant"), path, "mqtt.discovery_prefix")
    return MqttSettings(url=tbl["url"].strip(), host=host, port=port, tls=tls, module=module, prefix=prefix,
                        ca_file=ca_file, username=username, password=password, max_rate_hz=float(rate),
                        keepalive_s=keep, home_assistant=ha, discovery_prefix=disc)


def _relative(p: str, config_path: str | None) -> str:
    if config_path is not None and not os.path.isabs(p):
        return os.path.join(os.path.dirname(os.path.abspath(config_path)), p)
    return p


class _TrackingContext(ssl.SSLContext):
    """An SSL context that remembers the sockets it wrapped, so a failed handshake's can be closed."""

    made: list

    def wrap_socket(self, *args: Any, **kw: Any) -> Any:  # type: ignore[override]
        sock = super().wrap_socket(*args, **kw)
        if not hasattr(self, "made"):
            self.made = []
        self.made.append(sock)
        return sock


class MqttLost(Exception):
    """The broker connection failed or went away (the message says how)."""


# -- one connection ----------------------------------------------------------------------------------

class MqttClient:
    """One MQTT connection on the running event loop (Paho 2 underneath, MQTT 3.1.1).

    ``will``: ``(topic, payload, qos, retain)`` the broker publishes if this client vanishes.
    ``on_message(topic, payload)`` is called on the loop for every message of a subscription.
    After :meth:`connect`, :attr:`lost` completes (with an :class:`MqttLost`) when the connection
    ends other than by :meth:`disconnect`.
    """

    def __init__(self, settings: MqttSettings, client_id: str, *, will: tuple[str, bytes, int, bool] | None = None,
                 on_message: Callable[[str, bytes], None] | None = None) -> None:
        import paho.mqtt.client as paho  # only a daemon that talks MQTT loads Paho

        self._paho = paho
        self.settings = settings
        self._loop = asyncio.get_running_loop()
        self._loop_thread = threading.get_ident()
        c = self._client = paho.Client(paho.CallbackAPIVersion.VERSION2, client_id=client_id,
                                       protocol=paho.MQTTv311, clean_session=True, reconnect_on_failure=False)
        c.connect_timeout = CONNECT_TIMEOUT_S
        c.enable_logger(log)
        if will is not None:
            c.will_set(*will)
        if settings.username is not None:
            c.username_pw_set(settings.username, settings.password)
        self._tls = settings.tls
        self._ssl: _TrackingContext | None = None
        self._on_message = on_message
        self._connack: asyncio.Future[None] = self._loop.create_future()
        self.lost: asyncio.Future[None] = self._loop.create_future()
        self._drained = asyncio.Event()
        self._drained.set()
        self._fd: int | None = None
        self._misc: asyncio.TimerHandle | None = None
        self._closing = False
        c.on_connect = self._connected
        c.on_disconnect = self._disconnected
        c.on_message = self._message
        c.on_socket_open = self._socket_open
        c.on_socket_close = self._socket_close
        c.on_socket_register_write = self._register_write
        c.on_socket_unregister_write = self._unregister_write

    # -- lifecycle ---------------------------------------------------------------------------------

    async def connect(self) -> None:
        """Connect and wait for the broker's CONNACK; raises :class:`MqttLost`."""
        s = self.settings
        try:
            await asyncio.wait_for(asyncio.to_thread(self._blocking_connect), CONNECT_TIMEOUT_S)
            await asyncio.wait_for(asyncio.shield(self._connack), CONNECT_TIMEOUT_S)
        except asyncio.TimeoutError:
            self._abort()
            raise MqttLost(f"broker {s.host}:{s.port} did not answer within {CONNECT_TIMEOUT_S:g} s") from None
        except (OSError, ssl.SSLError, ValueError) as exc:
            self._abort()
            raise MqttLost(f"cannot connect to broker {s.host}:{s.port}: {exc}") from None
        except MqttLost:
            self._abort()
            raise
        sock = self._client.socket()
        if isinstance(sock, socket.socket):
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SNDBUF_BYTES)
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

    def _blocking_connect(self) -> None:
        s = self.settings
        if self._tls:
            ctx = self._ssl = _TrackingContext(ssl.PROTOCOL_TLS_CLIENT)  # verifies the chain and the host name
            if s.ca_file:
                ctx.load_verify_locations(cafile=s.ca_file)
            else:
                ctx.load_default_certs()
            self._client.tls_set_context(ctx)
        self._client.connect(s.host, s.port, s.keepalive_s)

    async def disconnect(self) -> None:
        """Say goodbye to the broker (no last will) and close; never raises."""
        if self._fd is None:
            return
        self._closing = True
        with contextlib.suppress(Exception):
            self._client.disconnect()
            self._client.loop_write()
        with contextlib.suppress(Exception):
            await asyncio.wait_for(asyncio.shield(self.lost), 1.0)
        self._abort()

    def _abort(self) -> None:
        """Close the socket now (paho's socket callbacks unregister it from the loop)."""
        self._closing = True
        if self._ssl is not None:  # a TLS handshake that failed inside Paho leaves its socket open
            made = getattr(self._ssl, "made", [])
            for sock in made:
                if sock is not self._client.socket():
                    with contextlib.suppress(OSError):
                        sock.close()
            made.clear()
        if self._misc is not None:
            self._misc.cancel()
            self._misc = None
        sock = self._client.socket()
        if self._fd is not None:
            self._remove(self._fd)
        if sock is not None:  # the client is dropped after this: closing its socket under it is fine
            with contextlib.suppress(OSError):
                sock.close()
        self._fail(MqttLost("closed"))

    def _fail(self, exc: BaseException) -> None:
        if not self._connack.done():
            self._connack.set_exception(exc)
            self._connack.exception()  # retrieved: a refused connect is reported through connect()
        if not self.lost.done():
            if self._closing:
                self.lost.set_result(None)
            else:
                self.lost.set_exception(exc)
                self.lost.exception()
        self._drained.set()

    # -- publishing --------------------------------------------------------------------------------

    def publish(self, topic: str, payload: bytes | str, qos: int = 0, retain: bool = False) -> bool:
        """Queue one message; ``False`` when the connection is gone. Writes at once what the socket
        takes (the rest when it is writable again)."""
        info = self._client.publish(topic, payload, qos, retain)
        return info.rc == self._paho.MQTT_ERR_SUCCESS

    def flush(self) -> None:
        """Write what Paho holds now, rather than on the next loop iteration."""
        if self._fd is not None and self._client.want_write():
            rc = self._client.loop_write()
            if rc != self._paho.MQTT_ERR_SUCCESS:
                self._fail(MqttLost(f"write failed: {self._paho.error_string(rc)}"))

    @property
    def backlogged(self) -> bool:
        """Paho holds packets the socket did not take yet (the broker or the network is slow)."""
        return self._client.want_write()

    async def drained(self) -> None:
        """Return once Paho has handed every queued packet to the socket (or the connection is gone)."""
        await self._drained.wait()

    async def subscribe(self, topics: list[tuple[str, int]]) -> None:
        """Subscribe (QoS per topic filter); the SUBACK is not awaited: messages follow it."""
        rc, _ = self._client.subscribe(topics)
        if rc != self._paho.MQTT_ERR_SUCCESS:
            raise MqttLost(f"subscribe failed: {self._paho.error_string(rc)}")
        self.flush()

    # -- paho callbacks (on the loop, except socket_open and register_write during connect) ------

    def _connected(self, client: Any, userdata: Any, flags: Any, reason: Any, properties: Any = None) -> None:
        if self._connack.done():
            return
        if reason.is_failure:
            self._connack.set_exception(MqttLost(f"broker refused the connection: {reason}"))
        else:
            self._connack.set_result(None)

    def _disconnected(self, client: Any, userdata: Any, flags: Any, reason: Any, properties: Any = None) -> None:
        self._call(self._fail, MqttLost(f"connection lost: {reason}"))

    def _message(self, client: Any, userdata: Any, msg: Any) -> None:
        if self._on_message is not None:
            try:
                self._on_message(msg.topic, msg.payload)
            except Exception as exc:  # a handler must never take the connection down
                log.error("MQTT message handler failed on %s: %s", msg.topic, exc, exc_info=exc)

    def _socket_open(self, client: Any, userdata: Any, sock: Any) -> None:
        self._call(self._add_reader, sock.fileno())

    def _socket_close(self, client: Any, userdata: Any, sock: Any) -> None:
        fd = sock.fileno()
        self._call(self._remove, fd if fd >= 0 else self._fd)

    def _register_write(self, client: Any, userdata: Any, sock: Any) -> None:
        self._call(self._add_writer, sock.fileno())

    def _unregister_write(self, client: Any, userdata: Any, sock: Any) -> None:
        self._call(self._remove_writer, sock.fileno())

    def _call(self, fn: Callable[..., None], *args: Any) -> None:
        if threading.get_ident() == self._loop_thread:
            fn(*args)
        else:
            self._loop.call_soon_threadsafe(fn, *args)

    def _add_reader(self, fd: int) -> None:
        self._fd = fd
        self._loop.add_reader(fd, self._readable)
        if self._misc is None:
            self._misc = self._loop.call_later(MISC_PERIOD_S, self._housekeeping)

    def _add_writer(self, fd: int) -> None:
        if fd >= 0 and self._fd is not None:
            self._drained.clear()
            self._loop.add_writer(fd, self._writable)

    def _remove_writer(self, fd: int) -> None:
        if fd >= 0:
            self._loop.remove_writer(fd)
        self._drained.set()

    def _remove(self, fd: int | None) -> None:
        if fd is not None and fd >= 0:
            self._loop.remove_reader(fd)
            self._loop.remove_writer(fd)
        self._fd = None
        self._drained.set()

    def _readable(self) -> None:
        # Paho's loop_read takes one packet a call (when no QoS 1/2 flow is open): a subscriber
        # getting 1000 messages a second would wait a loop turn per message. Read on while the
        # socket (or the TLS layer) holds more, up to a bound that keeps the loop fair.
        client, ok = self._client, self._paho.MQTT_ERR_SUCCESS
        for _ in range(READ_BURST):
            rc = client.loop_read()
            if rc != ok:
                self._fail(MqttLost(f"connection lost: {self._paho.error_string(rc)}"))
                return
            sock = client.socket()
            if sock is None:
                return
            if isinstance(sock, ssl.SSLSocket) and sock.pending():
                continue
            try:
                if not select.select((sock,), (), (), 0)[0]:
                    return
            except (OSError, ValueError):  # closed under us: the next read reports it
                return

    def _writable(self) -> None:
        rc = self._client.loop_write()
        if rc != self._paho.MQTT_ERR_SUCCESS:
            self._fail(MqttLost(f"connection lost: {self._paho.error_string(rc)}"))

    def _housekeeping(self) -> None:
        self._misc = None
        if self._fd is None:
            return
        rc = self._client.loop_misc()
        if rc != self._paho.MQTT_ERR_SUCCESS:
            self._fail(MqttLost(f"connection lost: {self._paho.error_string(rc)}"))
            return
        self._misc = self._loop.call_later(MISC_PERIOD_S, self._housekeeping)


# -- keeping one up --------------------------------------------------------------------------------

class Supervisor:
    """Keeps a broker connection up: ``session(client)`` runs while connected (it returns or raises
    when done; :class:`MqttLost` or the connection's :attr:`MqttClient.lost` end it), then back off
    and connect again. ``make_client()`` builds a fresh :class:`MqttClient` per attempt."""

    def __init__(self, name: str, make_client: Callable[[], MqttClient],
                 session: Callable[[MqttClient], Awaitable[None]], *, base_s: float = BACKOFF_BASE_S,
                 max_s: float = BACKOFF_MAX_S, seed: int | None = None) -> None:
        self.name = name
        self._make = make_client
        self._session = session
        self.base_s = base_s
        self.max_s = max_s
        self._rng = random.Random(seed)
        self.state = "connecting"
        self.connects = 0
        self.failures = 0
        self.losses = 0
        self.last_error = ""
        self.connected_since: float | None = None
        self.client: MqttClient | None = None
        self._warned = False

    def delay_s(self, attempt: int) -> float:
        """The back-off before attempt ``attempt`` (1 = the first retry): doubling, capped, jittered."""
        d = min(self.base_s * 2 ** max(0, attempt - 1), self.max_s)
        return d * self._rng.uniform(0.75, 1.25)

    async def run(self) -> None:
        attempt = 0
        while True:
            self.state = "connecting"
            client = self.client = self._make()
            started = time.monotonic()
            try:
                await client.connect()
                self.connects += 1
                self.state = "connected"
                self.connected_since = time.time()
                if self._warned:
                    log.warning("%s: connected to the broker again", self.name)
                    self._warned = False
                session = asyncio.get_running_loop().create_task(self._session(client), name=f"{self.name}:session")
                try:
                    await asyncio.wait({session, client.lost}, return_when=asyncio.FIRST_COMPLETED)
                finally:
                    if not session.done():
                        session.cancel()
                    with contextlib.suppress(asyncio.CancelledError):
                        await session
                if client.lost.done() and client.lost.exception() is not None:
                    raise client.lost.exception()  # type: ignore[misc]
                raise MqttLost("session ended")
            except MqttLost as exc:
                self.last_error = str(exc)
                if self.state == "connected":
                    self.losses += 1
                else:
                    self.failures += 1
                if not self._warned:
                    log.warning("%s: %s (retrying with back-off, see /v1/status)", self.name, exc)
                    self._warned = True
                else:
                    log.debug("%s: %s", self.name, exc)
            except asyncio.CancelledError:
                await client.disconnect()
                raise
            finally:
                self.connected_since = None
                self.client = None
            self.state = "backoff"
            await client.disconnect()
            attempt = 1 if time.monotonic() - started > SETTLED_S else attempt + 1
            await asyncio.sleep(self.delay_s(attempt))

    def status(self) -> dict[str, Any]:
        return {"state": self.state, "connects": self.connects, "failed_attempts": self.failures,
                "losses": self.losses, "last_error": self.last_error or None,
                "connected_s": None if self.connected_since is None else round(time.time() - self.connected_since, 1)}
