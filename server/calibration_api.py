"""REST routes of the live calibration workflow (``/v1/calibration``), an APIRouter for server.api.

    POST   /v1/calibration/sessions                       start a session            -> 201 session
    GET    /v1/calibration/sessions                       all sessions
    GET    /v1/calibration/sessions/{id}                  a session, its points' progress and result
    DELETE /v1/calibration/sessions/{id}                  discard it and its blinks  -> 204
    POST   /v1/calibration/sessions/{id}/points           capture N blinks of a tag at a point -> 202
    DELETE /v1/calibration/sessions/{id}/points/{name}    stop and discard a point   -> 204
    POST   /v1/calibration/sessions/{id}/solve            fit (422 with the solver's refusal)
    POST   /v1/calibration/sessions/{id}/apply            store as a new version and use it now
    GET    /v1/calibration                                running calibration and stored versions
    POST   /v1/calibration/versions                       store a calibration file's text -> 201
    GET    /v1/calibration/versions/{version}             one version, with its TOML text
    PUT    /v1/calibration/active                         {"version": n}: roll back (or forward)

Writes need the API's bearer token when one is configured. The routes see only the
:class:`~server.services.CalibrationApi` interface; its refusals (domain errors) become the API's
JSON errors in :mod:`server.api`. See docs/api.md and docs/calibration.md.
"""

from __future__ import annotations

import math
from typing import Annotated, Any

from fastapi import APIRouter, Body, Path
from pydantic import BaseModel, ConfigDict, Field, field_validator

from xrloc_core.calibration import MIN_BLINKS

from .calibration_service import DEFAULT_BLINKS, MAX_BLINKS
from .services import CalibrationApi

MAX_SESSION_NAME_LEN = 64
MAX_CALIBRATION_TEXT = 1 << 20
"""A calibration file is a few kB; a megabyte is a mistake (or an attack), not a calibration."""
MAX_SURVEY_SIGMA_MM = 100.0
"""A point known no better than 10 cm cannot calibrate phase (10 cm is more than a wavelength)."""

ROW_ID_MAX = 2**63 - 1
"""Session ids and version numbers are SQLite rowids: a larger number names nothing and cannot even be
bound as a query parameter (OverflowError), so it is refused as input."""

SessionId = Annotated[int, Path(ge=1, le=ROW_ID_MAX, description="calibration session id")]
VersionId = Annotated[int, Path(ge=1, le=ROW_ID_MAX, description="stored calibration version")]
Blinks = Annotated[int, Field(ge=MIN_BLINKS, le=MAX_BLINKS, description="blinks to capture at the point")]


class SessionCreate(BaseModel):
    """A new session: an optional label and the default number of blinks per point."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    name: str = Field("", max_length=MAX_SESSION_NAME_LEN)
    blinks: Blinks = DEFAULT_BLINKS


class PointCapture(BaseModel):
    """A surveyed point to capture: ``position`` [x, y] or [x, y, z] metres in the array frame
    (z defaults to the room's tag height), the tag held there, and optionally how many blinks."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    name: str = Field(min_length=1, max_length=32, examples=["p1"])
    position: list[float] = Field(min_length=2, max_length=3, examples=[[0.7, 1.0, 0.0]])
    tag: str = Field(min_length=1, max_length=32, examples=["70b3d59000000001"])
    blinks: Blinks | None = None

    @field_validator("position")
    @classmethod
    def _finite(cls, v: list[float]) -> list[float]:
        if not all(math.isfinite(x) for x in v):
            raise ValueError("position must be finite numbers (metres)")
        return v


class SolveOptions(BaseModel):
    """Solver options: the reference receiver (default: nearest the array centre) and the survey
    uncertainty of the points in millimetres (default 1 mm)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    reference: int | None = Field(None, ge=0)
    survey_sigma_mm: float | None = Field(None, ge=0.0, le=MAX_SURVEY_SIGMA_MM)


class VersionUpload(BaseModel):
    """A calibration file's text as ``xrloc calibrate`` wrote it, a label, and whether to use it now."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    toml: str = Field(min_length=1, max_length=MAX_CALIBRATION_TEXT)
    name: str = Field("", max_length=MAX_SESSION_NAME_LEN)
    activate: bool = False


class ActiveVersion(BaseModel):
    """Which stored calibration version to use."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    version: int = Field(ge=1, le=ROW_ID_MAX)


def calibration_router(service: CalibrationApi, auth: Any) -> APIRouter:
    """The routes, bound to ``service``; ``auth`` is the API's bearer-token dependency for writes."""
    router = APIRouter(prefix="/v1/calibration", tags=["calibration"])

    @router.get("")
    async def overview() -> dict[str, Any]:
        """The running calibration (``source`` file, store or none; ``active`` version) and every
        stored version with its predicted accuracy and whether it fits this array."""
        return await service.overview()

    @router.post("/versions", status_code=201, dependencies=[auth],
                 responses={422: {"description": "not a calibration of this array (message says why)"}})
    async def upload(body: VersionUpload) -> dict[str, Any]:
        """Store a calibration file (``xrloc calibrate`` output) as a new version; ``activate`` uses it now."""
        return await service.upload(body.toml, body.name, body.activate)

    @router.get("/versions/{version}")
    async def version(version: VersionId) -> dict[str, Any]:
        return await service.version(version)

    @router.put("/active", dependencies=[auth],
                responses={404: {"description": "no such version"},
                           422: {"description": "made for another array, or unreadable"}})
    async def set_active(body: ActiveVersion) -> dict[str, Any]:
        """Use a stored version from now on (rollback); the running filters switch at their next blink."""
        return await service.activate(body.version)

    @router.post("/sessions", status_code=201, dependencies=[auth])
    async def create_session(body: Annotated[SessionCreate | None, Body()] = None) -> dict[str, Any]:
        """Start a session (persisted); returns it with its ``id``."""
        b = body or SessionCreate()
        return await service.create_session(b.name, b.blinks)

    @router.get("/sessions")
    async def list_sessions() -> list[dict[str, Any]]:
        return await service.list_sessions()

    @router.get("/sessions/{sid}")
    async def get_session(sid: SessionId) -> dict[str, Any]:
        """A session: each point's ``captured`` / ``required`` blinks and ``state``, and the result once solved."""
        return await service.get_session(sid)

    @router.delete("/sessions/{sid}", status_code=204, dependencies=[auth])
    async def delete_session(sid: SessionId) -> None:
        await service.delete_session(sid)

    @router.post("/sessions/{sid}/points", status_code=202, dependencies=[auth],
                 responses={409: {"description": "the tag is busy at another point, or the point exists elsewhere"}})
    async def capture_point(sid: SessionId, body: PointCapture) -> dict[str, Any]:
        """Capture ``blinks`` blinks of ``tag`` held still at ``position``. Answers at once; watch the
        progress with GET. Posting an incomplete point again resumes it."""
        return await service.capture_point(sid, body.name, body.position, body.tag, body.blinks)

    @router.delete("/sessions/{sid}/points/{name}", status_code=204, dependencies=[auth])
    async def delete_point(sid: SessionId, name: Annotated[str, Path(max_length=32)]) -> None:
        await service.delete_point(sid, name)

    @router.post("/sessions/{sid}/solve", dependencies=[auth],
                 responses={409: {"description": "a point is still capturing"},
                            422: {"description": "the solver refused the points (message says why)"}})
    async def solve(sid: SessionId, body: Annotated[SolveOptions | None, Body()] = None) -> dict[str, Any]:
        """Fit the receivers' biases: per-point and per-receiver residuals, predicted accuracy, warnings."""
        o = body or SolveOptions()
        sigma = None if o.survey_sigma_mm is None else o.survey_sigma_mm * 1e-3
        return await service.solve(sid, reference=o.reference, survey_sigma_m=sigma)

    @router.post("/sessions/{sid}/apply", dependencies=[auth],
                 responses={409: {"description": "not solved, or applied already"},
                            422: {"description": "made for another array"}})
    async def apply(sid: SessionId) -> dict[str, Any]:
        """Store the solved calibration as a new version and make it active now."""
        return await service.apply(sid)

    return router
