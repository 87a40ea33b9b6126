"""What a request must satisfy before any route, and its body parser, sees it (the HTTP layer).

:class:`RequestGuard` is an ASGI middleware in front of the API app:

* **Origin** (cross-site request forgery, and pages reading the stream): a write or a WebSocket
  handshake that carries an ``Origin`` header (browsers send one on every POST and every handshake)
  must come from the daemon's own origin or from ``[server] allowed_origins``; else 403
  ``forbidden_origin`` (a handshake is refused with HTTP 403). Programs that send no Origin (curl,
  engines, the Python client) are not concerned. :class:`OriginPolicy` is the rule, usable at any
  handshake.
* **Writes** (``POST``, ``PUT``, ``PATCH``, ``DELETE``) need the bearer token when one is configured
  (401, checked before the body is read), and ``POST``/``PUT``/``PATCH`` need ``Content-Type:
  application/json`` (415): the bodies a page may send to another site without a CORS preflight
  (forms, ``text/plain``, no body at all) are refused.
* **Body limit**: a ``Content-Length`` over ``[server] max_body_bytes`` is refused at once (413); a
  body without one (chunked) is counted as it arrives and refused at the first chunk over the limit.
  Nothing is parsed before the whole body is known to be within it, and nothing over the limit is
  kept: the rest of a refused body is read and dropped (up to :data:`DRAIN_MAX_BYTES`) so that the
  client, still sending, reads the 413.

The daemon's own origin is ``http://<the address the request came in on>:<port>``; on loopback also
``localhost``, ``127.0.0.1`` and ``[::1]``, and the host's own name (``tv``, ``tv.local``) and
``[server] host`` when it names one. The address is that of the accepted connection, so a page on
another name that resolves here (DNS rebinding) is still foreign.
"""

from __future__ import annotations

import hmac
import ipaddress
import json
import socket
from typing import Any, Awaitable, Callable, Iterable
from urllib.parse import urlsplit

Scope = dict[str, Any]
Receive = Callable[[], Awaitable[dict[str, Any]]]
Send = Callable[[dict[str, Any]], Awaitable[None]]

WRITE_METHODS = frozenset({"POST", "PUT", "PATCH", "DELETE"})
BODY_METHODS = frozenset({"POST", "PUT", "PATCH"})
DEFAULT_MAX_BODY_BYTES = 2 << 20
"""The largest request is a calibration file upload (a few kB; at most 1 MiB of text, JSON-escaped)."""
DRAIN_MAX_BYTES = 16 << 20
"""A refused body is read and dropped up to this much before the 413 goes out, so that a client
still sending sees the answer instead of a reset connection; a larger one is simply cut off."""
WILDCARD_HOSTS = frozenset({"", "0.0.0.0", "::"})
DEFAULT_PORTS = {"http": 80, "https": 443}


def normalise_origin(value: str) -> str | None:
    """``scheme://host:port`` in lower case with the port always written (``http://TV:80/`` ->
    ``http://tv:80``), ``"null"`` as is; ``None`` for anything that is not an http(s) origin."""
    value = value.strip()
    if value == "null":
        return value
    try:
        parts = urlsplit(value)
        port = parts.port
    except ValueError:
        return None
    scheme = parts.scheme.lower()
    host = parts.hostname
    if scheme not in DEFAULT_PORTS or not host or parts.path not in ("", "/") or parts.query or parts.username:
        return None
    return _origin(scheme, host, port or DEFAULT_PORTS[scheme])


def _origin(scheme: str, host: str, port: int) -> str:
    host = host.lower().strip("[]")
    return f"{scheme}://{f'[{host}]' if ':' in host else host}:{port}"


def _is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(host.strip("[]").split("%")[0]).is_loopback
    except ValueError:
        return host.lower() == "localhost"


class OriginPolicy:
    """Which browser origins may write and open the stream: ``allowed`` (normalised origins, or
    ``"*"`` for any) and the daemon's own (see the module's docstring). ``host`` is ``[server] host``."""

    def __init__(self, allowed: Iterable[str] = (), host: str = "") -> None:
        allowed = tuple(allowed)
        self.any = "*" in allowed
        self.allowed = frozenset(o for a in allowed if a != "*" and (o := normalise_origin(a)) is not None)
        name = socket.gethostname().lower()
        self.names = {n for n in (name, f"{name}.local") if n}
        if host.lower() not in WILDCARD_HOSTS:
            self.names.add(host.lower().strip("[]"))

    def own(self, server: tuple[Any, ...] | None) -> set[str]:
        """The daemon's own origins for a connection accepted on ``server`` = (address, port)."""
        if not server:
            return set()
        addr, port = str(server[0]), int(server[1])
        hosts = {addr, *self.names}
        if _is_loopback(addr):
            hosts |= {"localhost", "127.0.0.1", "::1"}
        return {_origin("http", h, port) for h in hosts}

    def allows(self, origin: str | None, server: tuple[Any, ...] | None) -> bool:
        """May a request with this ``Origin`` header (``None``: it had none) go on?"""
        if origin is None or self.any:
            return True
        o = normalise_origin(origin)
        return o is not None and (o in self.allowed or o in self.own(server))

    def allows_scope(self, scope: Scope) -> bool:
        """:meth:`allows` for an ASGI ``http`` or ``websocket`` scope (a handshake, say)."""
        return self.allows(header(scope, b"origin"), scope.get("server"))


def header(scope: Scope, name: bytes) -> str | None:
    """The first value of header ``name`` (lower case) in an ASGI scope, decoded as Latin-1."""
    for k, v in scope.get("headers", ()):
        if k == name:
            return v.decode("latin-1")
    return None


def bearer_ok(authorization: str | None, token: str) -> bool:
    """``Authorization: Bearer <token>`` names ``token`` (compared in constant time)."""
    scheme, _, given = (authorization or "").partition(" ")
    return scheme.lower() == "bearer" and hmac.compare_digest(given.strip().encode(), token.encode())


TOKEN_HINT = ("this server needs 'Authorization: Bearer <token>' for changes (the token is in "
              "/etc/xrloc/api-token on an installed host, else XRLOC_API_TOKEN or server.api_token)")


class RequestGuard:
    """ASGI middleware applying the origin, token, media-type and body-size rules to ``app``."""

    def __init__(self, app: Any, *, token: str, origins: OriginPolicy,
                 max_body_bytes: int = DEFAULT_MAX_BODY_BYTES) -> None:
        self.app = app
        self.token = token
        self.origins = origins
        self.max_body_bytes = max_body_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "websocket":
            if not self.origins.allows_scope(scope):
                await receive()  # websocket.connect
                await send({"type": "websocket.close", "code": 1008})  # before accept: HTTP 403
                return
        elif scope["type"] == "http" and scope["method"] in WRITE_METHODS:
            refusal = self._refusal(scope)
            if refusal is not None:
                await _drain(receive)
                await self._refuse(send, *refusal)
                return
            body = await self._read_body(receive)
            if body is None:
                await _drain(receive)
                await self._refuse(send, 413, "payload_too_large", self._too_large())
                return
            receive = _replay(body, receive)
        await self.app(scope, receive, send)

    def _refusal(self, scope: Scope) -> tuple[int, str, str] | None:
        origin = header(scope, b"origin")
        if not self.origins.allows(origin, scope.get("server")):
            return 403, "forbidden_origin", (f"requests from {origin} may not change this server; add it "
                                             f"to [server] allowed_origins to allow it")
        if self.token and not bearer_ok(header(scope, b"authorization"), self.token):
            return 401, "unauthorized", TOKEN_HINT
        if scope["method"] in BODY_METHODS:
            ctype = (header(scope, b"content-type") or "").split(";")[0].strip().lower()
            if ctype != "application/json":
                return 415, "unsupported_media_type", (f"{scope['method']} needs 'Content-Type: application/json' "
                                                       f"(got {ctype or 'none'}); send {{}} for no fields")
        length = header(scope, b"content-length")
        if length is not None:
            try:
                n = int(length)
            except ValueError:
                return 400, "bad_request", f"Content-Length {length!r} is not a number"
            if n > self.max_body_bytes:
                return 413, "payload_too_large", self._too_large()
        return None

    def _too_large(self) -> str:
        return f"request body over {self.max_body_bytes} bytes ([server] max_body_bytes)"

    async def _read_body(self, receive: Receive) -> list[dict[str, Any]] | None:
        """The request's body messages, or ``None`` once they exceed the limit (nothing more read)."""
        messages: list[dict[str, Any]] = []
        size = 0
        while True:
            msg = await receive()
            messages.append(msg)
            if msg["type"] != "http.request":
                return messages  # the client went away: let the app see it
            size += len(msg.get("body", b""))
            if size > self.max_body_bytes:
                return None
            if not msg.get("more_body", False):
                return messages

    async def _refuse(self, send: Send, status: int, code: str, message: str) -> None:
        body = json.dumps({"error": code, "message": message}).encode("utf-8")
        headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
        if status == 401:
            headers.append((b"www-authenticate", b"Bearer"))
        if status == 413:
            headers.append((b"connection", b"close"))  # the rest of the body is not read
        await send({"type": "http.response.start", "status": status, "headers": headers})
        await send({"type": "http.response.body", "body": body})


async def _drain(receive: Receive) -> None:
    """Read and drop what is left of a request body, up to :data:`DRAIN_MAX_BYTES`."""
    dropped = 0
    while dropped <= DRAIN_MAX_BYTES:
        msg = await receive()
        if msg["type"] != "http.request" or not msg.get("more_body", False):
            return
        dropped += len(msg.get("body", b""))


def _replay(messages: list[dict[str, Any]], receive: Receive) -> Receive:
    """A ``receive`` that hands out the buffered body first, then the client's later messages."""
    pending = list(messages)

    async def replay() -> dict[str, Any]:
        if pending:
            return pending.pop(0)
        return await receive()

    return replay
