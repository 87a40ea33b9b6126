"""Array geometry, radio wavelength, room bounds and the design noise model.

Frame: x east along the wall that carries the array, y into the room, z up; metres throughout.
A linear array cannot tell heights apart (every point on a circle around its axis has the same
ranges), so tags are estimated in the horizontal plane ``z = room.tag_z``.

The ``[array]``, ``[room]`` and ``[noise]`` tables of ``ARRAY.toml`` (``xrloc replay``) and of the
daemon's config share :func:`setup_from_mapping`::

    [array]
    frequency_hz = 3494400000.0          # or: channel = 1
    antennas = [[1.0, 0.0, 0.0], [1.2, 0.0, 0.0], ...]   # N >= 3 receivers, metres
    [room]
    min = [0.0, 0.0]
    max = [3.0, 3.0]
    tag_z = 0.0                          # optional, default: the antennas' mean height
    [noise]                              # optional; sigmas of a receiver-pair difference
    sigma_tdoa_ps = 150
    sigma_pdoa_deg = 5
"""

from __future__ import annotations

import hashlib
import math
import tomllib
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from .constants import C_M_S, UWB_CHANNEL_CENTRE_HZ
from .errors import ConfigError
from .tables import reject_unknown, table

DEFAULT_SIGMA_TDOA_PS = 150.0
"""Paper, section 4.1: the TDoA noise (pair difference) that the design assumes."""
DEFAULT_SIGMA_PDOA_DEG = 5.0
"""Paper, section 4.1: the PDoA noise (pair difference) below which few-cm accuracy holds."""


@dataclass(frozen=True)
class ArrayGeometry:
    """Receiver antenna positions ``antennas`` (N, 3) in metres and the carrier ``frequency_hz``."""

    antennas: np.ndarray
    frequency_hz: float = UWB_CHANNEL_CENTRE_HZ[1]

    def __post_init__(self) -> None:
        a = np.ascontiguousarray(np.asarray(self.antennas, dtype=np.float64))
        if a.ndim != 2 or a.shape[1] != 3 or a.shape[0] < 3:
            raise ValueError(f"antennas must have shape (N >= 3, 3), got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError("antenna positions must be finite")
        a.setflags(write=False)
        object.__setattr__(self, "antennas", a)
        if not (math.isfinite(self.frequency_hz) and self.frequency_hz > 0):
            raise ValueError("frequency_hz must be a positive number")

    @property
    def n(self) -> int:
        return int(self.antennas.shape[0])

    @property
    def wavelength_m(self) -> float:
        return C_M_S / self.frequency_hz

    @property
    def aperture_m(self) -> float:
        return float(np.max(np.linalg.norm(self.antennas[:, None] - self.antennas[None], axis=-1)))

    def fingerprint(self) -> str:
        """A short hash of the geometry (positions to 0.1 mm, frequency to 1 kHz).

        Calibrations carry it so that one made for another array is refused.
        """
        key = ";".join(f"{v:.4f}" for v in self.antennas.ravel()) + f"|{self.frequency_hz / 1e3:.0f}"
        return hashlib.sha256(key.encode("utf-8")).hexdigest()[:16]


@dataclass(frozen=True)
class Room:
    """Rectangular search area: ``min`` and ``max`` corners (x, y) in metres, tags at height ``tag_z``."""

    min: tuple[float, float] = (0.0, 0.0)
    max: tuple[float, float] = (3.0, 3.0)
    tag_z: float = 0.0

    def __post_init__(self) -> None:
        if not (self.max[0] > self.min[0] and self.max[1] > self.min[1]):
            raise ValueError(f"room max {self.max} must exceed min {self.min} on both axes")

    @property
    def area_m2(self) -> float:
        return (self.max[0] - self.min[0]) * (self.max[1] - self.min[1])

    def contains(self, x: float, y: float, margin: float = 0.0) -> bool:
        return (self.min[0] - margin <= x <= self.max[0] + margin
                and self.min[1] - margin <= y <= self.max[1] + margin)


@dataclass(frozen=True)
class NoiseModel:
    """Measurement noise of a receiver *pair* difference, SI units.

    A single receiver's noise is the pair figure divided by sqrt(2).
    """

    sigma_tdoa_s: float = DEFAULT_SIGMA_TDOA_PS * 1e-12
    sigma_pdoa_rad: float = math.radians(DEFAULT_SIGMA_PDOA_DEG)

    @property
    def sigma_toa_s(self) -> float:
        return self.sigma_tdoa_s / math.sqrt(2.0)

    @property
    def sigma_phase_rad(self) -> float:
        return self.sigma_pdoa_rad / math.sqrt(2.0)


@dataclass(frozen=True)
class Setup:
    """Everything geometric a localizer needs: the array, the room and the noise."""

    array: ArrayGeometry
    room: Room
    noise: NoiseModel = field(default_factory=NoiseModel)


def paper_setup(room_size: tuple[float, float] = (3.0, 3.0), n_antennas: int = 6,
                aperture_m: float = 1.0) -> Setup:
    """The paper's module: ``n_antennas`` in a line of ``aperture_m`` centred on the wall y = 0."""
    x0 = room_size[0] / 2 - aperture_m / 2
    xs = x0 + np.linspace(0.0, aperture_m, n_antennas)
    ants = np.column_stack([xs, np.zeros(n_antennas), np.zeros(n_antennas)])
    return Setup(ArrayGeometry(ants), Room((0.0, 0.0), tuple(map(float, room_size)), 0.0))


# -- config tables ---------------------------------------------------------------------------------

def _number(value: Any, path: str | None, key: str, *, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConfigError(path, key, f"expected a number, got {value!r}")
    if positive and value <= 0:
        raise ConfigError(path, key, f"must be positive, got {value!r}")
    return float(value)


def _vector(value: Any, n: int, path: str | None, key: str) -> tuple[float, ...]:
    if not isinstance(value, (list, tuple)) or len(value) != n:
        raise ConfigError(path, key, f"expected a list of {n} numbers, got {value!r}")
    return tuple(_number(v, path, f"{key}[{i}]") for i, v in enumerate(value))


def setup_from_mapping(doc: Mapping[str, Any], path: str | None = None) -> Setup:
    """Validate the ``[array]``, ``[room]`` and ``[noise]`` tables of a parsed TOML document.

    Other top-level tables are left to their owners; unknown keys inside these three are errors.
    Raises :class:`ConfigError` naming the file and key.
    """
    arr = table(doc, "array", path, True)
    reject_unknown(arr, {"frequency_hz", "channel", "antennas"}, "array", path)
    if "frequency_hz" in arr and "channel" in arr:
        raise ConfigError(path, "array.channel", "give either frequency_hz or channel, not both")
    if "channel" in arr:
        ch = arr["channel"]
        if isinstance(ch, bool) or ch not in UWB_CHANNEL_CENTRE_HZ:
            raise ConfigError(path, "array.channel",
                              f"unknown UWB channel {ch!r} (one of {sorted(UWB_CHANNEL_CENTRE_HZ)})")
        freq = UWB_CHANNEL_CENTRE_HZ[ch]
    elif "frequency_hz" in arr:
        freq = _number(arr["frequency_hz"], path, "array.frequency_hz", positive=True)
    else:
        freq = UWB_CHANNEL_CENTRE_HZ[1]
    ants_raw = arr.get("antennas")
    if not isinstance(ants_raw, list) or len(ants_raw) < 3:
        raise ConfigError(path, "array.antennas", "expected a list of at least 3 [x, y, z] positions")
    ants = np.array([_vector(a, 3, path, f"array.antennas[{i}]") for i, a in enumerate(ants_raw)])
    d = np.linalg.norm(ants[:, None] - ants[None], axis=-1) + np.eye(len(ants))
    if np.min(d) < 1e-3:
        raise ConfigError(path, "array.antennas", "two antennas are at the same position")
    array = ArrayGeometry(ants, freq)

    rm = table(doc, "room", path, True)
    reject_unknown(rm, {"min", "max", "tag_z"}, "room", path)
    if "min" not in rm or "max" not in rm:
        raise ConfigError(path, "room.min" if "min" not in rm else "room.max", "missing room corner")
    lo = _vector(rm["min"], 2, path, "room.min")
    hi = _vector(rm["max"], 2, path, "room.max")
    if not (hi[0] > lo[0] and hi[1] > lo[1]):
        raise ConfigError(path, "room.max", f"must exceed room.min on both axes ({hi} vs {lo})")
    tag_z = _number(rm["tag_z"], path, "room.tag_z") if "tag_z" in rm else float(np.mean(ants[:, 2]))
    room = Room(lo, hi, tag_z)

    nz = table(doc, "noise", path, False)
    reject_unknown(nz, {"sigma_tdoa_ps", "sigma_pdoa_deg"}, "noise", path)
    st = _number(nz.get("sigma_tdoa_ps", DEFAULT_SIGMA_TDOA_PS), path, "noise.sigma_tdoa_ps", positive=True)
    sp = _number(nz.get("sigma_pdoa_deg", DEFAULT_SIGMA_PDOA_DEG), path, "noise.sigma_pdoa_deg", positive=True)
    return Setup(array, room, NoiseModel(st * 1e-12, math.radians(sp)))


def load_toml(path: str) -> dict[str, Any]:
    """Read a TOML file; syntax errors become :class:`ConfigError` with the parser's position."""
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(path, None, "file not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(path, None, f"not valid TOML: {exc}") from None


def load_setup(path: str) -> Setup:
    """Load ``ARRAY.toml`` (or any file with the same three tables)."""
    return setup_from_mapping(load_toml(path), path)


def setup_to_toml(setup: Setup) -> str:
    """Render a :class:`Setup` back as the three TOML tables (for generated configs)."""
    ants = ", ".join("[" + ", ".join(f"{v:.6g}" for v in a) + "]" for a in setup.array.antennas)
    n = setup.noise
    return (
        "[array]\n"
        f"frequency_hz = {setup.array.frequency_hz!r}\n"
        f"antennas = [{ants}]\n\n"
        "[room]\n"
        f"min = [{setup.room.min[0]!r}, {setup.room.min[1]!r}]\n"
        f"max = [{setup.room.max[0]!r}, {setup.room.max[1]!r}]\n"
        f"tag_z = {setup.room.tag_z!r}\n\n"
        "[noise]\n"
        f"sigma_tdoa_ps = {n.sigma_tdoa_s * 1e12:.6g}\n"
        f"sigma_pdoa_deg = {math.degrees(n.sigma_pdoa_rad):.6g}\n"
    )
