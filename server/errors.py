"""Domain errors of the daemon's services, all under the one root :class:`XrlocError`.

Services raise these and never speak HTTP: the API layer (:mod:`server.api`) maps each class to a
status code and each ``code`` to the JSON error's ``error`` field. A leaf module: it imports nothing
of the daemon, so every layer can raise and catch the same errors.

    NotFound       the thing named does not exist                         (API: 404)
    Conflict       it exists, but its state forbids the request now      (API: 409)
    Invalid        the request asks for something that cannot be          (API: 422)
    CalibrationError  the solver or a calibration file refuses            (API: 422)
    StoreError     a database is unusable (corrupt, newer, unwritable)    (API: 503)
"""

from __future__ import annotations

from xrloc_core.errors import CalibrationError, ConfigError, FrameError, MeasurementError, XrlocError

__all__ = ["CalibrationError", "ConfigError", "Conflict", "FrameError", "Invalid", "MeasurementError", "NotFound",
           "ServiceError", "StoreError", "XrlocError"]


class ServiceError(XrlocError):
    """A request a service refuses. ``code`` names the reason for programs (``"busy"``,
    ``"capacity"``, ``"wrong_array"``); the message says what is wrong and what to do."""

    code = "refused"

    def __init__(self, message: str, code: str | None = None) -> None:
        super().__init__(message)
        self.message = message
        if code is not None:
            self.code = code


class NotFound(ServiceError):
    """No such tag, session, point or calibration version."""

    code = "not_found"


class Conflict(ServiceError):
    """The thing exists, but its state forbids the request now: a tag that exists already, no MAC
    capacity left, a point still capturing, a session not solved or already applied."""

    code = "conflict"


class Invalid(ServiceError):
    """The request asks for something that cannot be: a malformed tag id, a point outside the room,
    a calibration made for another array."""

    code = "invalid_request"


class StoreError(XrlocError):
    """An xrloc database is unusable (corrupt, newer schema, unwritable directory)."""
