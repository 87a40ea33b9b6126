"""The exception hierarchy. Every error xrloc raises on purpose derives from :class:`XrlocError`."""

from __future__ import annotations


class XrlocError(Exception):
    """Root of all xrloc errors; the message tells the user what to do."""


class ConfigError(XrlocError):
    """A configuration file is unreadable or a key in it is wrong.

    ``path`` is the file, ``key`` the dotted key (``"array.antennas"``) or ``None`` for the whole file.
    """

    def __init__(self, path: str | None, key: str | None, message: str) -> None:
        self.path = path
        self.key = key
        self.reason = message
        where = path or "<config>"
        if key:
            where = f"{where}: {key}"
        super().__init__(f"{where}: {message}")


class MeasurementError(XrlocError):
    """A measurement record (one JSONL line) is malformed. ``line`` is 1-based, or ``None``."""

    def __init__(self, message: str, line: int | None = None) -> None:
        self.line = line
        self.reason = message
        super().__init__(f"line {line}: {message}" if line is not None else message)


class FrameError(XrlocError):
    """A wire frame could not be decoded; ``raw`` holds the offending bytes."""

    def __init__(self, message: str, raw: bytes = b"") -> None:
        self.raw = bytes(raw)
        super().__init__(message)


class CalibrationError(XrlocError):
    """A calibration cannot be solved, validated or loaded for this array."""
