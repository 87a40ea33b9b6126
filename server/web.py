"""The embedded web server: uvicorn serving the API app on a socket the daemon binds itself.

uvicorn's ``serve()`` would install its own SIGINT/SIGTERM handlers (the daemon owns the signals) and
answers a bind failure with ``sys.exit()``; :class:`WebServer` binds first, so a port in use is an
:class:`~xrloc_core.errors.XrlocError` saying what to do, and disables uvicorn's signal capture.

WebSocket connections use :class:`StreamProtocol`, uvicorn's sans-I/O WebSocket protocol with small
send buffers (so a slow stream client holds kilobytes of stale fixes, not megabytes) and an ASGI
scope extension, :data:`~server.services.TRANSPORT_EXTENSION`, through which the stream can abort a
client that stopped reading and see how much waits in its buffer. Per-message compression is off:
it would compress every fix once per client, where the stream encodes it once for all.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import socket
import time
from typing import Any, Iterator

import uvicorn
from uvicorn.protocols.websockets.websockets_sansio_impl import WebSocketsSansIOProtocol

from .errors import XrlocError
from .services import TRANSPORT_EXTENSION
from .tasks import TaskSet

WEB_STOP_TIMEOUT_S = 3.0
"""uvicorn closes idle connections at once and tells WebSocket clients to go; this bounds a stuck one."""
LISTEN_BACKLOG = 128
"""Pending connections: a few viewers and engine clients reconnecting at once after a restart."""
SEND_BUFFER_BYTES = 32 * 1024
"""Kernel send buffer of every connection (the kernel doubles it). Autotuned, it grows to 4 MB in
front of a stream client that reads slowly or not at all: seconds of stale fixes queued where the
stream's latest-value slots cannot skip them, and kernel memory per stuck client. 64 KiB is a quarter
second of the full stream (1000 fixes/s) and still some hundred round trips of a LAN client."""
STARTUP_TIMEOUT_S = 10.0
"""The web server binds in milliseconds; a port already in use fails fast rather than hanging."""
WS_HIGH_WATER_BYTES = 16 * 1024
"""A stream client's transport buffer before sends wait: about 50 fixes, a few ms of the full rate."""
WS_SNDBUF_BYTES = 32 * 1024
"""Kernel send buffer of a WebSocket (Linux doubles it): loopback and LAN clients drain it in
microseconds; a stalled one holds this much stale data instead of megabytes of autotuned buffer."""
WS_MAX_MESSAGE_BYTES = 64 * 1024
"""Largest client message uvicorn takes (it closes with 1009 beyond); the stream itself refuses
anything above 4 KiB with an error message, so this is a memory bound, not the protocol's limit."""


class StreamProtocol(WebSocketsSansIOProtocol):
    """uvicorn's WebSocket protocol with small buffers and the transport extension in the scope."""

    def connection_made(self, transport: Any) -> None:
        super().connection_made(transport)
        transport.set_write_buffer_limits(high=WS_HIGH_WATER_BYTES)
        sock = transport.get_extra_info("socket")
        if sock is not None:
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, WS_SNDBUF_BYTES)

    def handle_connect(self, event: Any) -> None:
        super().handle_connect(event)
        scope = getattr(self, "scope", None)  # absent when the handshake was refused
        if scope is not None:
            transport = self.transport
            scope["extensions"][TRANSPORT_EXTENSION] = {
                "abort": transport.abort, "buffered": transport.get_write_buffer_size}


class _Server(uvicorn.Server):
    @contextlib.contextmanager
    def capture_signals(self) -> Iterator[None]:  # the daemon owns SIGINT/SIGTERM
        yield


class WebServer:
    """Serves ``app`` on ``host:port`` (port 0: any free one) as an essential task of ``tasks``: if
    uvicorn stops on its own (it failed), the daemon stops with a failure status."""

    def __init__(self, app: Any, host: str, port: int) -> None:
        self.app = app
        self.host = host
        self.port = port
        self.url = ""
        self._server: _Server | None = None
        self._task: asyncio.Task | None = None

    async def start(self, tasks: TaskSet) -> None:
        """Bind, serve, and return once uvicorn accepts connections (:attr:`url` tells where)."""
        sock = listen(self.host, self.port)
        ucfg = uvicorn.Config(self.app, host=self.host, port=self.port, log_level="warning",
                              lifespan="off", ws=StreamProtocol, ws_per_message_deflate=False,
                              ws_max_size=WS_MAX_MESSAGE_BYTES, access_log=False)
        server = self._server = _Server(ucfg)
        task = self._task = tasks.spawn("web", server.serve(sockets=[sock]), essential=True)
        t0 = time.monotonic()
        while not server.started:
            if task.done():
                exc = task.exception() if not task.cancelled() else None
                raise XrlocError(f"web server on {self.host}:{self.port} did not start"
                                 f"{': ' + str(exc) if exc else ''}")
            if time.monotonic() - t0 > STARTUP_TIMEOUT_S:
                raise XrlocError(f"web server on {self.host}:{self.port} did not start in "
                                 f"{STARTUP_TIMEOUT_S:g} s")
            await asyncio.sleep(0.01)
        host, port = sock.getsockname()[:2]
        self.port = port
        shown = "127.0.0.1" if host in ("0.0.0.0", "::") else host
        if ":" in shown:
            shown = f"[{shown}]"
        self.url = f"http://{shown}:{port}/"

    async def stop(self) -> None:
        """Let uvicorn close its listener and connections itself (before anything is cancelled)."""
        if self._server is None:
            return
        self._server.should_exit = True
        if self._task is not None:
            await asyncio.wait([self._task], timeout=WEB_STOP_TIMEOUT_S)
        self._server = None


def listen(host: str, port: int) -> socket.socket:
    """A listening TCP socket on ``host:port``; :class:`XrlocError` saying what to do when it fails."""
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except socket.gaierror as exc:
        raise XrlocError(f"cannot listen on {host!r}: {exc.strerror} (check server.host)") from None
    family, stype, proto, _, addr = infos[0]
    sock = socket.socket(family, stype, proto)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SEND_BUFFER_BYTES)  # accepted sockets inherit it
        sock.bind(addr)
        sock.listen(LISTEN_BACKLOG)
    except OSError as exc:
        sock.close()
        hint = " (another xrloc running? choose another server.port or --port)" \
            if exc.errno == errno.EADDRINUSE else ""
        raise XrlocError(f"cannot listen on {host}:{port}: {exc.strerror}{hint}") from None
    sock.set_inheritable(True)
    return sock
