"""The hub's HTTP layer: the daemon's reads and stream, served from a hub (docs/hub.md).

``/v1/stream`` is the daemon's endpoint on the hub's :class:`~server.stream.StreamService` (the
same protocol ``xrloc/1``); ``/v1/status`` lists the modules and their state, ``/v1/tags`` the
fused tags with their modules and zones, ``/v1/array`` the site (every module's antennas and a room
spanning theirs, as the daemon's array), ``/v1/config`` the configuration without secrets. The
hub changes nothing on the modules: there are no writes.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from fastapi import FastAPI, Request, WebSocket
from fastapi.responses import FileResponse, JSONResponse, RedirectResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from xrloc_core import __version__

from .api import CLIENT_JS, WsConnection, _offline_docs
from .guard import OriginPolicy, RequestGuard

if TYPE_CHECKING:
    from .hub import Hub


def create_hub_app(hub: "Hub") -> FastAPI:
    app = FastAPI(title="xrloc hub", version=__version__, docs_url=None, redoc_url=None,
                  description="Several xrloc modules merged into one site: the same location stream "
                              "`/v1/stream` (protocol xrloc/1) and reads as a module's daemon (docs/hub.md).")

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(_: Request, exc: StarletteHTTPException) -> JSONResponse:
        code = {404: "not_found", 405: "method_not_allowed"}.get(exc.status_code, "http_error")
        return JSONResponse({"error": code, "message": str(exc.detail)}, status_code=exc.status_code,
                            headers=exc.headers)

    @app.get("/v1/status", tags=["status"])
    async def status() -> dict[str, Any]:
        """Modules and their state, fusion and MQTT counters, stream clients."""
        return hub.report()

    @app.get("/v1/tags", tags=["tags"])
    async def tags() -> list[dict[str, Any]]:
        """Every fused tag: its modules, position (site frame), zone."""
        return hub.tag_views()

    @app.get("/v1/tags/{tag}", tags=["tags"])
    async def tag(tag: str) -> dict[str, Any]:
        key = tag.strip().lower().replace(":", "").replace("-", "")
        for t in hub.tag_views():
            if t["id"] in (key, tag):
                return t
        raise StarletteHTTPException(404, f"no tag {tag!r} at this hub; GET /v1/tags lists them")

    @app.get("/v1/array", tags=["status"])
    async def array() -> dict[str, Any]:
        """The site: the modules' antennas and rooms in the site frame (metres)."""
        return hub.site_array()

    @app.get("/v1/config", tags=["status"])
    async def config() -> dict[str, Any]:
        return hub.config.redacted()

    @app.websocket("/v1/stream")
    async def stream_(ws: WebSocket) -> None:
        """Location stream, protocol xrloc/1 (docs/stream.md), in the site frame."""
        await hub.stream.connect(WsConnection(ws), query=dict(ws.query_params),
                                 subprotocols=list(ws.scope.get("subprotocols", [])),
                                 authorization=ws.headers.get("authorization", ""))

    _offline_docs(app)
    # the daemon's guard: a browser page of another origin opens no stream (there are no writes)
    srv = hub.config.server
    app.add_middleware(RequestGuard, token=srv.api_token, origins=OriginPolicy(srv.allowed_origins, srv.host))

    @app.get("/client/xrloc.js", include_in_schema=False)
    async def client_js() -> FileResponse:
        return FileResponse(CLIENT_JS, media_type="text/javascript")

    @app.get("/", include_in_schema=False)
    async def index() -> RedirectResponse:
        return RedirectResponse("/docs")

    return app
