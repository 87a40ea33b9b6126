"""The HTTP layer: REST routes and the WebSocket endpoint (FastAPI; OpenAPI at /openapi.json, docs at /docs).

``/docs`` (Swagger UI) and ``/redoc`` work offline: their scripts and style sheets come from the
``fastapi-offline`` package, served under ``/docs-assets``, not from a CDN. The browser stream client
is served at ``/client/xrloc.js`` (``clients/web/xrloc.js``, an ES module the viewer imports).

All routes live under ``/v1`` except ``/metrics`` (Prometheus) and the viewer at ``/``. Reads are
open and change nothing; writes need ``Authorization: Bearer <token>`` when a token is configured.
Before any route, :class:`server.guard.RequestGuard` refuses writes and stream handshakes from
foreign browser origins, writes that are not JSON, and bodies over the size limit. Every error is a
JSON object ``{"error": <code>, "message": <what is wrong, what to do>}`` (validation errors add
``detail``, FastAPI's list of offending fields). See docs/api.md.

The routes reach the daemon only through the service interfaces of :mod:`server.services`; the
services raise the domain errors of :mod:`server.errors`, which this module alone turns into HTTP
status codes (:data:`ERROR_STATUS`).
"""

from __future__ import annotations

import logging
import os
import re
from typing import Annotated, Any

import fastapi_offline
from fastapi import Depends, FastAPI, HTTPException, Path, Request, WebSocket
from fastapi.exceptions import RequestValidationError
from fastapi.middleware.cors import CORSMiddleware
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html, get_swagger_ui_oauth2_redirect_html
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse, RedirectResponse, Response
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, ConfigDict, Field, field_validator
from starlette.exceptions import HTTPException as StarletteHTTPException

from xrloc_core import __version__

from .calibration_api import calibration_router
from .errors import CalibrationError, Conflict, Invalid, NotFound, ServiceError, XrlocError
from .guard import TOKEN_HINT, WRITE_METHODS, OriginPolicy, RequestGuard, bearer_ok
from .services import TRANSPORT_EXTENSION, Services

log = logging.getLogger(__name__)

STATIC_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "static")
DOCS_ASSETS_DIR = os.path.join(os.path.dirname(os.path.abspath(fastapi_offline.__file__)), "static")
"""Swagger UI, ReDoc and a favicon, shipped inside the fastapi-offline wheel."""
CLIENT_JS = os.path.join(STATIC_DIR, "client", "xrloc.js")
EUI_RE = re.compile(r"^[0-9a-f]{16}$")
MAX_RATE_HZ = 1000.0
"""The MAC has 1000 slots of 1 ms per second: one tag can at most own all of them."""
MIN_RATE_HZ = 0.01
"""One blink per 100 s: slower tags would miss every time sync and drift out of their slot."""
MAX_NAME_LEN = 64


TagId = Annotated[str, Path(description="EUI-64 of the tag (16 hex digits)")]


def normalise_eui(value: str) -> str:
    """``70:B3:D5:...``, ``70-b3-...`` or ``70b3d5...`` -> 16 lowercase hex digits; ``ValueError`` else."""
    s = value.strip().lower().replace(":", "").replace("-", "")
    if not EUI_RE.match(s):
        raise ValueError(f"tag id must be an EUI-64 (16 hex digits, ':' or '-' separators allowed), got {value!r}")
    return s


class TagCreate(BaseModel):
    """A tag to register: its EUI-64, a display name, the requested blink rate and whether it may run."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    id: str = Field(description="EUI-64 of the tag, 16 hex digits", examples=["70b3d5499a1c0001"])
    name: str = Field("", max_length=MAX_NAME_LEN)
    rate_hz: float = Field(50.0, gt=0, description="requested blink rate (Hz), at most 1000")
    enabled: bool = True

    @field_validator("id")
    @classmethod
    def _id(cls, v: str) -> str:
        return normalise_eui(v)

    @field_validator("rate_hz")
    @classmethod
    def _rate(cls, v: float) -> float:
        return check_rate(v)


class TagPatch(BaseModel):
    """Fields to change; omitted ones stay as they are."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    name: str | None = Field(None, max_length=MAX_NAME_LEN)
    rate_hz: float | None = Field(None, gt=0)
    enabled: bool | None = None

    @field_validator("rate_hz")
    @classmethod
    def _rate(cls, v: float | None) -> float | None:
        return None if v is None else check_rate(v)


def check_rate(v: float) -> float:
    if not (MIN_RATE_HZ <= v <= MAX_RATE_HZ):
        raise ValueError(f"rate_hz must be between {MIN_RATE_HZ} and {MAX_RATE_HZ:g} Hz, got {v:g}")
    return float(v)


class Slot(BaseModel):
    slot: int
    period_slots: int
    short_id: int
    rate_hz: float
    epoch: int


class TagOut(BaseModel):
    """A tag as the API shows it; ``slot`` and ``live`` are read-only (``slot`` null until assigned)."""

    id: str
    name: str
    rate_hz: float
    enabled: bool
    registered: bool
    slot: Slot | None
    live: dict[str, Any] | None
    zone: str | None = Field(None, description="the first zone ([[zones]] order) the tag is in now")
    zones: list[str] = Field(default_factory=list, description="every zone the tag is in now")


ERROR_STATUS: tuple[tuple[type[XrlocError], int, str], ...] = (
    (NotFound, 404, "not_found"),
    (Conflict, 409, "conflict"),
    (Invalid, 422, "invalid_request"),
    (CalibrationError, 422, "calibration_refused"),
    (XrlocError, 503, "unavailable"),
)
"""Domain error -> (HTTP status, default error code), first match wins. A :class:`ServiceError`
names its own code (``busy``, ``capacity``); any other xrloc error is the server being unable to
serve the request now (a database that cannot be opened or written): 503."""


def error_status(exc: XrlocError) -> tuple[int, str]:
    """The HTTP status and the JSON ``error`` code of a domain error."""
    for cls, status, code in ERROR_STATUS:
        if isinstance(exc, cls):
            return status, exc.code if isinstance(exc, ServiceError) else code
    raise AssertionError("XrlocError is the last entry")  # pragma: no cover


def _error(status: int, code: str, message: str, **extra: Any) -> JSONResponse:
    return JSONResponse({"error": code, "message": message, **extra}, status_code=status)


def _validation_message(errors: list[dict[str, Any]]) -> str:
    parts = []
    for e in errors[:5]:
        loc = ".".join(str(p) for p in e.get("loc", ()) if p != "body")
        if e.get("type") == "json_invalid":
            parts.append(f"request body is not valid JSON ({e.get('ctx', {}).get('error', 'parse error')})")
        else:
            parts.append(f"{loc or 'body'}: {e.get('msg', 'invalid')}")
    return "; ".join(parts)


def create_app(services: Services) -> FastAPI:
    """The ASGI app serving ``services``."""
    app = FastAPI(title="xrloc", version=__version__, docs_url=None, redoc_url=None,
                  description="Real-time UWB localization server (XRLoc): tags, status, calibration. "
                              "The location stream is the WebSocket `/v1/stream` (protocol xrloc/1, docs/stream.md).")
    tags, status_, stream = services.tags, services.status, services.stream

    @app.exception_handler(XrlocError)
    async def _domain_error(_: Request, exc: XrlocError) -> JSONResponse:
        status, code = error_status(exc)
        return _error(status, code, str(exc))

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(_: Request, exc: StarletteHTTPException) -> JSONResponse:
        code = {401: "unauthorized", 403: "forbidden", 404: "not_found", 405: "method_not_allowed",
                413: "payload_too_large", 415: "unsupported_media_type"}.get(exc.status_code, "http_error")
        resp = _error(exc.status_code, code, str(exc.detail))
        resp.headers.update(exc.headers or {})  # e.g. the Allow of a 405, WWW-Authenticate
        return resp

    @app.exception_handler(RequestValidationError)
    async def _invalid(_: Request, exc: RequestValidationError) -> JSONResponse:
        errors = list(exc.errors())
        detail = [{k: v for k, v in e.items() if k in ("loc", "msg", "type")} for e in errors]
        return _error(422, "invalid_request", _validation_message(errors), detail=detail)

    def require_token(request: Request) -> None:
        # RequestGuard checked it before the body was read; this states it in the OpenAPI document
        # and holds for a route mounted without the guard
        token = services.server.api_token
        if token and not bearer_ok(request.headers.get("authorization"), token):
            raise HTTPException(401, TOKEN_HINT, headers={"WWW-Authenticate": "Bearer"})

    Auth = Depends(require_token)

    def tag_id(value: str) -> str:
        try:
            return normalise_eui(value)
        except ValueError as exc:
            raise Invalid(str(exc)) from None

    @app.get("/v1/status", tags=["status"])
    async def status() -> dict[str, Any]:
        """Ports, rates, error counters, event-loop lag, MAC occupancy and filter counts."""
        return status_.report()

    @app.get("/v1/array", tags=["status"])
    async def array() -> dict[str, Any]:
        """The receiver array and room the daemon localizes in (metres, Hz)."""
        return status_.array()

    @app.get("/v1/config", tags=["status"])
    async def config() -> dict[str, Any]:
        """The running configuration with secrets redacted."""
        return status_.config()

    @app.get("/v1/tags", tags=["tags"], response_model=list[TagOut])
    async def list_tags() -> list[dict[str, Any]]:
        return await tags.list_tags()

    @app.post("/v1/tags", tags=["tags"], status_code=201, response_model=TagOut,
              dependencies=[Auth], responses={409: {"description": "exists, or no MAC capacity left"}})
    async def create_tag(body: TagCreate) -> dict[str, Any]:
        """Register a tag; with the MAC on, slots are reserved for its rate (409 when full)."""
        return await tags.create_tag(body.id, name=body.name, rate_hz=body.rate_hz, enabled=body.enabled)

    @app.get("/v1/tags/{eui}", tags=["tags"], response_model=TagOut)
    async def get_tag(eui: TagId) -> dict[str, Any]:
        return await tags.get_tag(tag_id(eui))

    @app.patch("/v1/tags/{eui}", tags=["tags"], response_model=TagOut, dependencies=[Auth],
               responses={409: {"description": "no MAC capacity for the new rate"}})
    async def patch_tag(eui: TagId, body: TagPatch) -> dict[str, Any]:
        """Rename, enable/disable, or change the rate (which re-slots the tag)."""
        return await tags.update_tag(tag_id(eui), **body.model_dump(exclude_none=True))

    @app.delete("/v1/tags/{eui}", tags=["tags"], status_code=204, dependencies=[Auth])
    async def delete_tag(eui: TagId) -> None:
        """Forget a tag: it is told to leave and its slots are freed."""
        await tags.delete_tag(tag_id(eui))

    @app.get("/metrics", tags=["status"], response_class=Response)
    async def metrics() -> Response:
        """Prometheus text exposition."""
        return Response(status_.metrics(), media_type=status_.content_type)

    @app.websocket("/v1/stream")
    async def stream_(ws: WebSocket) -> None:
        """Location stream, protocol xrloc/1 (docs/stream.md): query ``frame``, ``tags``, ``types``,
        ``max_rate_hz``, ``token``, ``truth``; subprotocol ``xrloc.msgpack`` for MessagePack."""
        await stream.connect(WsConnection(ws), query=dict(ws.query_params),
                             subprotocols=list(ws.scope.get("subprotocols", [])),
                             authorization=ws.headers.get("authorization", ""))

    app.include_router(calibration_router(services.calibration, Auth))

    _offline_docs(app)

    @app.get("/client/xrloc.js", include_in_schema=False)
    async def client_js() -> FileResponse:
        return FileResponse(CLIENT_JS, media_type="text/javascript")

    srv = services.server
    app.add_middleware(RequestGuard, token=srv.api_token, origins=OriginPolicy(srv.allowed_origins, srv.host),
                       max_body_bytes=srv.max_body_bytes)
    if srv.allowed_origins:  # pages of those origins may call the API: answer their preflights (outermost)
        app.add_middleware(CORSMiddleware, allow_origins=list(srv.allowed_origins),
                           allow_methods=["GET", *sorted(WRITE_METHODS)],
                           allow_headers=["Authorization", "Content-Type"])

    if os.path.isdir(STATIC_DIR):
        app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")

        @app.get("/", include_in_schema=False)
        async def index() -> FileResponse:
            return FileResponse(os.path.join(STATIC_DIR, "index.html"))
    else:
        @app.get("/", include_in_schema=False)
        async def index_missing() -> RedirectResponse:
            return RedirectResponse("/docs")

    return app


def _offline_docs(app: FastAPI) -> None:
    """``/docs`` (Swagger UI) and ``/redoc`` from assets the daemon serves itself."""
    app.mount("/docs-assets", StaticFiles(directory=DOCS_ASSETS_DIR), name="docs-assets")
    openapi_url = app.openapi_url or "/openapi.json"
    redirect = app.swagger_ui_oauth2_redirect_url or "/docs/oauth2-redirect"

    @app.get("/docs", include_in_schema=False)
    async def docs() -> HTMLResponse:
        return get_swagger_ui_html(openapi_url=openapi_url, title="xrloc API", oauth2_redirect_url=redirect,
                                   swagger_js_url="/docs-assets/swagger-ui-bundle.js",
                                   swagger_css_url="/docs-assets/swagger-ui.css",
                                   swagger_favicon_url="/docs-assets/favicon.png")

    @app.get(redirect, include_in_schema=False)
    async def docs_redirect() -> HTMLResponse:
        return get_swagger_ui_oauth2_redirect_html()

    @app.get("/redoc", include_in_schema=False)
    async def redoc() -> HTMLResponse:
        return get_redoc_html(openapi_url=openapi_url, title="xrloc API", redoc_js_url="/docs-assets/redoc.standalone.js",
                              redoc_favicon_url="/docs-assets/favicon.png", with_google_fonts=False)


class WsConnection:
    """A Starlette WebSocket as the stream's :class:`~server.stream.Connection`."""

    def __init__(self, ws: WebSocket) -> None:
        self.ws = ws
        self.peer = f"{ws.client.host}:{ws.client.port}" if ws.client else "?"
        self._ext = ws.scope.get("extensions", {}).get(TRANSPORT_EXTENSION) or {}

    async def accept(self, subprotocol: str | None) -> None:
        await self.ws.accept(subprotocol=subprotocol)

    async def send(self, data: str | bytes) -> None:
        if isinstance(data, str):
            await self.ws.send({"type": "websocket.send", "text": data})
        else:
            await self.ws.send({"type": "websocket.send", "bytes": data})

    async def receive(self) -> str | bytes | None:
        try:
            msg = await self.ws.receive()
        except RuntimeError:  # receive after the disconnect was seen
            return None
        if msg["type"] == "websocket.disconnect":
            return None
        text = msg.get("text")
        return text if text is not None else msg.get("bytes") or b""

    async def close(self, code: int, reason: str) -> None:
        await self.ws.close(code, reason)

    def abort(self) -> None:
        fn = self._ext.get("abort")
        if fn is not None:
            fn()

    def buffered(self) -> int:
        fn = self._ext.get("buffered")
        return int(fn()) if fn is not None else 0
