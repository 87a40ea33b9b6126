"""The service interfaces the API layer depends on, and the bundle it is built from.

The REST routes and the stream endpoint (:mod:`server.api`, :mod:`server.calibration_api`) see the
daemon only through these protocols: they never import the daemon, and a test or another front end
(MQTT, a second transport) can serve them with other implementations. The daemon's implementations:

    TagsApi         server.tags.TagService                   /v1/tags
    CalibrationApi  server.calibration_service.CalibrationService   /v1/calibration
    StatusApi       server.status.StatusService              /v1/status, /v1/array, /v1/config, /metrics
    StreamApi       server.stream.StreamService              /v1/stream

Methods raise the domain errors of :mod:`server.errors`; the API maps them to HTTP status codes.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping, Protocol

from .config import ServerConfig
from .stream import Connection

TRANSPORT_EXTENSION = "xrloc.transport"
"""ASGI scope extension the web server gives each WebSocket: ``{"abort": () -> None, "buffered":
() -> int}`` (drop the connection now; bytes waiting in its send buffer). The stream's watchdog uses
it to drop a client that stopped reading; without it a stalled client keeps its socket until TCP
gives up."""


class TagsApi(Protocol):
    async def list_tags(self) -> list[dict[str, Any]]: ...
    async def get_tag(self, eui: str) -> dict[str, Any]: ...
    async def create_tag(self, eui: str, *, name: str, rate_hz: float, enabled: bool) -> dict[str, Any]: ...
    async def update_tag(self, eui: str, **changes: Any) -> dict[str, Any]: ...
    async def delete_tag(self, eui: str) -> None: ...


class CalibrationApi(Protocol):
    async def overview(self) -> dict[str, Any]: ...
    async def upload(self, text: str, name: str, activate: bool) -> dict[str, Any]: ...
    async def version(self, version: int) -> dict[str, Any]: ...
    async def activate(self, version: int) -> dict[str, Any]: ...
    async def create_session(self, name: str, blinks: int) -> dict[str, Any]: ...
    async def list_sessions(self) -> list[dict[str, Any]]: ...
    async def get_session(self, sid: int) -> dict[str, Any]: ...
    async def delete_session(self, sid: int) -> None: ...
    async def capture_point(self, sid: int, name: str, position: list[float], tag: str,
                            blinks: int | None) -> dict[str, Any]: ...
    async def delete_point(self, sid: int, name: str) -> None: ...
    async def solve(self, sid: int, *, reference: int | None = None,
                    survey_sigma_m: float | None = None) -> dict[str, Any]: ...
    async def apply(self, sid: int) -> dict[str, Any]: ...


class StatusApi(Protocol):
    content_type: str
    """Of :meth:`metrics`."""

    def report(self) -> dict[str, Any]: ...
    def array(self) -> dict[str, Any]: ...
    def config(self) -> dict[str, Any]: ...
    def metrics(self) -> bytes: ...


class StreamApi(Protocol):
    async def connect(self, conn: Connection, *, query: Mapping[str, str], subprotocols: list[str],
                      authorization: str = "") -> None: ...


@dataclass(frozen=True)
class Services:
    """Everything the API serves: the four services and the ``[server]`` settings (the token)."""

    tags: TagsApi
    calibration: CalibrationApi
    status: StatusApi
    stream: StreamApi
    server: ServerConfig
