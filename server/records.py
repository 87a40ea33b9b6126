"""The daemon's records: frozen values as the stores keep them and the services pass them around.

A leaf module (dataclasses only), so the MAC, the stores and the services share one definition of
each record without importing one another.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class TagRecord:
    """A tag as stored: ``eui`` 16 hex digits, requested ``rate_hz``, API-``registered`` or joined."""

    eui: str
    name: str
    rate_hz: float
    enabled: bool
    registered: bool
    created_s: float
    updated_s: float


@dataclass(frozen=True)
class TagAssignment:
    """A tag's place in the schedule: ``slot`` in [0, period_slots), ``rate_hz`` as granted, ``epoch``
    the superframe from which it holds. What the MAC hands out and the state store keeps."""

    eui: str
    short_id: int
    slot: int
    period_slots: int
    rate_hz: float
    epoch: int


@dataclass(frozen=True)
class CalibrationRecord:
    """A stored calibration: the TOML text as uploaded, for the array with ``fingerprint``."""

    id: int
    created_s: float
    name: str
    fingerprint: str
    toml: str
    active: bool


@dataclass(frozen=True)
class PointRecord:
    """A surveyed point of a calibration session: ``position`` (x, y, z) metres, the ``tag`` captured
    there, ``required`` blinks and ``captured`` (committed) blinks."""

    session_id: int
    name: str
    position: tuple[float, float, float]
    tag: str
    required: int
    captured: int
    created_s: float


@dataclass(frozen=True)
class SessionRecord:
    """A stored calibration session; ``result_toml`` is the last successful solve (``None`` until solved)."""

    id: int
    created_s: float
    name: str
    fingerprint: str
    blinks_default: int
    state: str
    result_toml: str | None
    error: str
    calibration_id: int | None
    updated_s: float
    points: tuple[PointRecord, ...] = ()


@dataclass(frozen=True)
class CapturedBlink:
    """One captured blink: ``toa`` (N,) s and ``phase`` (N,) rad as the pipeline assembled them."""

    seq: int
    t: float
    toa: np.ndarray
    phase: np.ndarray
