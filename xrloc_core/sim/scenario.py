"""Ready-made rooms: N tags on a chosen kind of trajectory, for the emulator, the demo and tests.

Trajectory kinds: ``static`` (tags spread over the room), ``walk`` (random waypoints,
:func:`~xrloc_core.sim.trajectory.walk`), ``figure8`` (lemniscates of different sizes and periods) and
``script`` (waypoints from a file). A script file is JSON Lines or CSV, one waypoint per line::

    {"tag": "t1", "t": 0.0, "x": 1.0, "y": 1.5}          # JSON Lines; "tag" optional
    {"tag": "door", "eui": "70b3d59000000042", "t": 0.0, "x": 2.5, "y": 1.8}
    t1,0.0,1.0,1.5                                       # CSV: tag,t,x,y (or t,x,y)

Waypoints of one tag must be at strictly increasing times; every tag in the file becomes one tag.
A JSON line may give the tag's EUI-64 (``eui``, 16 hex digits): two emulated rooms then share a
tag (one walking through both), or keep theirs apart. Tags without one are numbered from
:data:`EUI_BASE` as usual, skipping the addresses (low 8 or 16 bits) already taken.
"""

from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import dataclass, field, replace

import numpy as np

from ..errors import ConfigError
from ..geometry import Room, Setup, paper_setup
from ..model import HardwareBias
from . import trajectory as tr
from .bias import random_bias
from .blinks import Impairments
from .channel import ChannelModel
from .engine import RoomConfig
from .tag import TagSpec

TRAJECTORIES = ("static", "walk", "figure8", "script")

EUI_BASE = 0x70B3D5_9000_000000
"""Tag EUI-64s: a fixed OUI-36 block, the tag number in the low bytes (the factory UWB address)."""

WALL_CLEARANCE_M = 0.4
"""Static and figure-eight tags stay this far from the walls and from the array."""


@dataclass(frozen=True)
class Scenario:
    """Options of a simulated room (the ``xrloc emulate`` flags). Times in s, rates in Hz."""

    n_tags: int = 1
    rate_hz: float = 100.0
    trajectory: str = "walk"
    script_path: str | None = None
    duration_s: float = 3600.0
    bias: bool = False
    noise_scale: float = 1.0
    nlos_prob: float = 0.0
    miss_prob: float = 0.0
    multipath_plane_m: float | None = None
    mac: bool = True
    capture_db: float | None = None
    lora_loss_prob: float = 0.0
    full_reports: bool = False
    rx_clock_start_s: float = 0.0
    tag_ppm_max: float = 10.0
    seed: int | None = 0
    address_bits: int = 8
    """Tag addresses in the receiver reports: 8 (13-byte compact reports, at most 254 tags) or 16
    (14-byte extended reports, up to the superframe's 1000 tags at 1 Hz)."""
    setup: Setup = field(default_factory=paper_setup)

    def __post_init__(self) -> None:
        if self.trajectory not in TRAJECTORIES:
            raise ValueError(f"trajectory must be one of {', '.join(TRAJECTORIES)}, got {self.trajectory!r}")
        if self.trajectory == "script" and not self.script_path:
            raise ValueError("a scripted trajectory needs a script file")
        if self.address_bits not in (8, 16):
            raise ValueError(f"address_bits must be 8 or 16, got {self.address_bits}")
        most = max_tags(self.address_bits)
        if self.trajectory != "script" and not 1 <= self.n_tags <= most:
            raise ValueError(f"n_tags must be 1..{most} with {self.address_bits}-bit tag addresses, got {self.n_tags}")


def max_tags(address_bits: int) -> int:
    """Most tags a room holds: 254 with 8-bit report addresses (1..254), 1000 with 16-bit ones (the
    superframe's 1000 slots at 1 Hz)."""
    return 254 if address_bits == 8 else 1000


def _spread(setup: Setup, n: int) -> np.ndarray:
    """n points (n, 2) on a grid over the room, away from the walls and the array."""
    lo = np.array(setup.room.min) + WALL_CLEARANCE_M
    hi = np.array(setup.room.max) - WALL_CLEARANCE_M
    cols = math.ceil(math.sqrt(n))
    rows = math.ceil(n / cols)
    xs = np.linspace(lo[0], hi[0], cols + 2)[1:-1]
    ys = np.linspace(lo[1] + 0.2, hi[1], rows + 2)[1:-1]
    return np.array([(xs[k % cols], ys[k // cols]) for k in range(n)])


def load_script(path: str, room: Room | None = None) -> dict[str, tr.Path]:
    """Read a waypoint file (see the module docstring); raises :class:`ConfigError` naming the line.

    With ``room``, a waypoint outside it is refused too (naming the tag, the waypoint and the bounds):
    the emulator would otherwise place a tag where no daemon could ever find it.
    """
    return _read_script(path, room)[0]


def _read_script(path: str, room: Room | None = None) -> tuple[dict[str, tr.Path], dict[str, int]]:
    """The paths of a waypoint file and the EUI-64s its JSON lines give (by tag)."""
    euis: dict[str, int] = {}
    try:
        with open(path, encoding="utf-8") as fh:
            text = fh.read()
    except OSError as exc:
        raise ConfigError(path, None, f"cannot read the trajectory script: {exc.strerror}") from None
    points: dict[str, list[tuple[float, float, float]]] = {}
    for lineno, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        try:
            if line.startswith("{"):
                doc = json.loads(line)
                tag, t, x, y = str(doc.get("tag", "t1")), doc["t"], doc["x"], doc["y"]
                if "eui" in doc:
                    eui = doc["eui"]
                    if not isinstance(eui, str) or len(eui) != 16:
                        raise ValueError(f"eui must be 16 hex digits, got {eui!r}")
                    value = int(eui, 16)
                    if euis.setdefault(tag, value) != value:
                        raise ValueError(f"tag {tag} has two EUIs")
            else:
                row = next(csv.reader(io.StringIO(line)))
                if len(row) == 3:
                    row = ["t1", *row]
                if len(row) != 4:
                    raise ValueError("expected tag,t,x,y or t,x,y")
                tag, t, x, y = row[0].strip(), *row[1:]
            t, x, y = float(t), float(x), float(y)
            if not all(map(math.isfinite, (t, x, y))):
                raise ValueError("t, x and y must be finite")
        except (ValueError, KeyError, TypeError) as exc:
            raise ConfigError(path, f"line {lineno}", f"bad waypoint: {exc}") from None
        if room is not None and not room.contains(x, y):
            raise ConfigError(path, f"line {lineno}",
                              f"waypoint of tag {tag} at t={t:g} s, (x, y) = ({x:g}, {y:g}) m lies outside the "
                              f"room x {room.min[0]:g}..{room.max[0]:g} m, y {room.min[1]:g}..{room.max[1]:g} m")
        points.setdefault(tag, []).append((t, x, y))
    if not points:
        raise ConfigError(path, None, "no waypoints in the trajectory script")
    paths = {}
    for tag, pts in points.items():
        arr = np.array(pts)
        try:
            paths[tag] = tr.scripted(arr[:, 0] - arr[0, 0], arr[:, 1:])
        except ValueError as exc:
            raise ConfigError(path, f"tag {tag}", str(exc)) from None
    return paths, euis


def tag_specs(sc: Scenario, rng: np.random.Generator) -> tuple[TagSpec, ...]:
    """The scenario's tags, named t1..tN (or as in the script), EUIs from :data:`EUI_BASE`."""
    setup = sc.setup
    euis: dict[str, int] = {}
    if sc.trajectory == "script":
        paths, euis = _read_script(sc.script_path, setup.room)
        named = list(paths.items())
    else:
        spots = _spread(setup, sc.n_tags)
        named = []
        for k in range(sc.n_tags):
            if sc.trajectory == "static":
                path = tr.static(tuple(spots[k]), sc.duration_s)
            elif sc.trajectory == "walk":
                path = tr.walk(setup.room, rng, sc.duration_s)
            else:
                room_w = setup.room.max[0] - setup.room.min[0]
                centre = ((setup.room.min[0] + setup.room.max[0]) / 2, float(spots[k][1]))
                size = (max(0.4, room_w - 2 * WALL_CLEARANCE_M) * (0.5 + 0.5 * rng.random()), 0.6)
                path = tr.figure_eight(centre, size, float(rng.uniform(6.0, 12.0)), sc.duration_s)
            named.append((f"t{k + 1}", path))
    most = max_tags(sc.address_bits)
    if len(named) > most:
        raise ValueError(f"at most {most} tags with {sc.address_bits}-bit UWB addresses")
    mask = (1 << sc.address_bits) - 1
    taken = {e & mask for e in euis.values()}
    numbers = (n for n in range(1, mask + 1) if (EUI_BASE + n) & mask not in taken)
    return tuple(TagSpec(name, euis[name] if name in euis else EUI_BASE + next(numbers), path, sc.rate_hz)
                 for name, path in named)


def room_config(sc: Scenario, **overrides) -> RoomConfig:
    """A :class:`RoomConfig` for the scenario; ``overrides`` replace any RoomConfig field."""
    rng = np.random.default_rng(np.random.SeedSequence(sc.seed).spawn(2)[1])
    bias: HardwareBias | None = random_bias(sc.setup.array.n, rng) if sc.bias else None
    channel = ChannelModel(noise_scale=sc.noise_scale,
                           impair=Impairments(miss_prob=sc.miss_prob, nlos_prob=sc.nlos_prob),
                           multipath_plane_m=sc.multipath_plane_m)
    cfg = RoomConfig(sc.setup, tag_specs(sc, rng), bias=bias, channel=channel, mac=sc.mac,
                     capture_db=sc.capture_db, tag_ppm_max=sc.tag_ppm_max, rx_clock_start_s=sc.rx_clock_start_s,
                     lora_loss_prob=sc.lora_loss_prob, full_reports=sc.full_reports, address_bits=sc.address_bits)
    return replace(cfg, **overrides) if overrides else cfg
