"""The embedded web server: uvicorn serving the API app on a socket the daemon binds itself.

uvicorn's ``serve()`` would install its own SIGINT/SIGTERM handlers (the daemon owns the signals) and
answers a bind failure with ``sys.exit()``; :class:`WebServer` binds first, so a port in use is an
:class:`~xrloc_core.errors.XrlocError` saying what to do, and disables uvicorn's signal capture.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import socket
import time
from typing import Any, Iterator

import uvicorn

from .errors import XrlocError
from .tasks import TaskSet

WEB_STOP_TIMEOUT_S = 3.0
"""uvicorn closes idle connections at once and tells WebSocket clients to go; this bounds a stuck one."""
LISTEN_BACKLOG = 128
"""Pending connections: a few viewers and engine clients reconnecting at once after a restart."""
STARTUP_TIMEOUT_S = 10.0
"""The web server binds in milliseconds; a port already in use fails fast rather than hanging."""


class _Server(uvicorn.Server):
    @contextlib.contextmanager
    def capture_signals(self) -> Iterator[None]:  # the daemon owns SIGINT/SIGTERM
        yield


class WebServer:
    """Serves ``app`` on ``host:port`` (port 0: any free one) as a task of ``tasks``."""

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
                              lifespan="off", ws="websockets-sansio", access_log=False)
        server = self._server = _Server(ucfg)
        task = self._task = tasks.spawn("web", server.serve(sockets=[sock]))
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

    @property
    def exited(self) -> bool:
        """uvicorn decided to stop on its own (it failed); the daemon then stops too."""
        return self._server is not None and self._server.should_exit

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
        sock.bind(addr)
        sock.listen(LISTEN_BACKLOG)
    except OSError as exc:
        sock.close()
        hint = " (another xrloc running? choose another server.port or --port)" \
            if exc.errno == errno.EADDRINUSE else ""
        raise XrlocError(f"cannot listen on {host}:{port}: {exc.strerror}{hint}") from None
    sock.set_inheritable(True)
    return sock
