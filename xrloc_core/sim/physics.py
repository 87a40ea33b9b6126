"""One blink's physics, from the tag's position to the receivers' raw reports, as the engine runs it.

Two implementations of one computation behind the same two methods (``observe`` at the blink's
start, ``receive`` at its end):

* :class:`ReferencePhysics` calls the documented numpy functions, :func:`~xrloc_core.sim.channel.observe`
  and :func:`~xrloc_core.sim.receiver.reports`, on (N,) arrays: the physics as written down.
* :class:`BlinkPhysics` (the engine's default) does the same operations on Python floats, one
  receiver after the other, with everything that depends only on the room (antenna coordinates,
  bias terms, noise sigmas) taken apart once. On six-element arrays numpy's per-call cost is most of
  the work (some 80 calls a blink); the scalar version is several times cheaper.

Both draw the same random numbers from the same generators in the same order (the draws stay numpy
calls on arrays, which is what fixes the streams) and evaluate every expression in the same order
of IEEE operations, so a seed gives the same reports bit for bit; ``tests/unit/test_sim_physics.py``
runs whole rooms through both and compares every output. The one exception is the merged multipath
reflection (an option): its complex arithmetic is left to numpy in both.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..constants import C_M_S, DW_STAMP_BITS, DW_TICK_S
from ..model import TWO_PI, wrap_pi
from .channel import LOS_FP_GAP_DB, NLOS_ATTENUATION_DB, RX_LEVEL_1M_DBM, _multipath, observe
from .receiver import (FP_INDEX_TYPICAL, FREQ_OFFSET_MULTIPLIER_HZ, IQ_MAX, PRF64_POWER_CONSTANT_DB,
                       RCPHASE_STEPS, RXPACC_TYPICAL, STD_NOISE_TYPICAL, RawReport, _cir, _NO_CIR, reports)
from .trajectory import Path

_STAMP_MOD = 1 << DW_STAMP_BITS
_PI = math.pi
_CIR_SCALE = 2.0 ** 17
_FP_SPLIT = (0.30, 0.45, 0.25)


@dataclass(eq=False)
class BlinkObservation:
    """What the receivers physically get from one blink (lists of N floats / bools): the fields of
    :class:`~xrloc_core.sim.channel.Observation`."""

    flight_s: list
    phase_rad: list
    rx_level_dbm: list
    fp_level_dbm: list
    nlos: list
    missed: list


class PathCursor:
    """A tag's position at a time, as :meth:`Path.position` gives it (``np.interp`` per axis),
    on Python floats. Any other path object (the calibration demo's :class:`HeldPath`, which an
    operator can redirect) is asked through its ``position`` method."""

    def __init__(self, path: Any) -> None:
        self.path = path
        self._plain = type(path) is Path
        if self._plain:
            self._t = path.times.tolist()
            self._x = path.points[:, 0].tolist()
            self._y = path.points[:, 1].tolist()

    def position(self, t: float) -> tuple[float, float]:
        if not self._plain:
            p = self.path.position(t)[0]
            return float(p[0]), float(p[1])
        return _interp(t, self._t, self._x), _interp(t, self._t, self._y)


def _interp(x: float, xp: list, fp: list) -> float:
    """``np.interp(x, xp, fp)`` for one finite ``x``, operation for operation (numpy's C loop)."""
    if x > xp[-1]:
        return fp[-1]
    if x < xp[0]:
        return fp[0]
    j = bisect.bisect_right(xp, x) - 1
    if j == len(xp) - 1 or xp[j] == x:
        return fp[j]
    slope = (fp[j + 1] - fp[j]) / (xp[j + 1] - xp[j])
    v = slope * (x - xp[j]) + fp[j]
    if v != v:  # numpy's second try for a non-finite slope
        v = slope * (x - xp[j + 1]) + fp[j + 1]
        if v != v and fp[j] == fp[j + 1]:
            v = fp[j]
    return v


class BlinkPhysics:
    """The scalar implementation. ``config`` is the :class:`~xrloc_core.sim.engine.RoomConfig`."""

    def __init__(self, config: Any) -> None:
        setup = config.setup
        ch = config.channel
        ants = setup.array.antennas
        self.n = n = setup.array.n
        self._ants = [tuple(a) for a in ants.tolist()]
        self._ants_np = ants
        self._lam = setup.array.wavelength_m
        self._tag_z = setup.room.tag_z
        b = config.bias
        self._bias = None if b is None else list(zip(b.alpha.tolist(), b.beta.tolist(), b.gamma.tolist(),
                                                     b.delta.tolist()))
        self._s_toa = setup.noise.sigma_toa_s * ch.noise_scale
        self._s_ph = setup.noise.sigma_phase_rad * ch.noise_scale
        self._shadow = ch.shadowing_db
        self._nlos_p = ch.impair.nlos_prob
        self._nlos_mean = ch.impair.nlos_excess_mean_m
        self._miss_p = ch.impair.miss_prob
        self._channel = ch if ch.multipath_plane_m is not None and ch.multipath_reflectivity != 0 else None
        self._carrier_hz = setup.array.frequency_hz
        self._cir = config.full_reports
        self._range = range(n)

    def _ranges(self, x: float, y: float, z: float) -> list:
        out = []
        for ax, ay, az in self._ants:
            dx = x - ax
            dy = y - ay
            dz = z - az
            out.append(math.sqrt(dx * dx + dy * dy + dz * dz))
        return out

    def position(self, x: float, y: float) -> np.ndarray:
        return np.array([x, y, self._tag_z])

    def levels(self, x: float, y: float) -> list:
        """Received levels (dBm) without noise: all the truth-only collision rule needs."""
        log10 = math.log10
        return [RX_LEVEL_1M_DBM - 20.0 * log10(max(d, 0.05)) for d in self._ranges(x, y, self._tag_z)]

    def observe(self, x: float, y: float, rng: np.random.Generator) -> BlinkObservation:
        """:func:`~xrloc_core.sim.channel.observe` for a tag at (x, y, tag_z)."""
        n = self.n
        d = self._ranges(x, y, self._tag_z)
        lam = self._lam
        bias = self._bias
        if bias is None:
            flight = [v / C_M_S for v in d]
            phase = [TWO_PI * v / lam for v in d]
        else:
            flight = [v / C_M_S + bi[3] for v, bi in zip(d, bias)]
            phase = [TWO_PI * v / lam + (bi[0] + bi[1] * max(v, 1e-6) ** bi[2]) for v, bi in zip(d, bias)]
        if self._channel is not None:
            mp_phase, mp_delay = _multipath(np.array(d), self._channel, lam)
            flight = [f + m for f, m in zip(flight, mp_delay.tolist())]
            phase = [p + m for p, m in zip(phase, mp_phase.tolist())]
        noise = rng.normal(0.0, self._s_toa, n).tolist()
        flight = [f + e for f, e in zip(flight, noise)]
        noise = rng.normal(0.0, self._s_ph, n).tolist()
        phase = [p + e for p, e in zip(phase, noise)]
        log10 = math.log10
        shadow = rng.normal(0.0, self._shadow, n).tolist()
        rx = [RX_LEVEL_1M_DBM - 20.0 * log10(max(v, 0.05)) + s for v, s in zip(d, shadow)]
        gap = rng.uniform(*LOS_FP_GAP_DB, n).tolist()
        fp = [r - g for r, g in zip(rx, gap)]
        p = self._nlos_p
        nlos = [u < p for u in rng.random(n).tolist()]
        if any(nlos):
            excess = rng.exponential(self._nlos_mean, n).tolist()
            flight = [f + e / C_M_S if k else f for f, e, k in zip(flight, excess, nlos)]
            rand_phase = rng.uniform(0.0, TWO_PI, n).tolist()
            phase = [r if k else ph for ph, r, k in zip(phase, rand_phase, nlos)]
            fp = [f - NLOS_ATTENUATION_DB if k else f for f, k in zip(fp, nlos)]
        p = self._miss_p
        missed = [u < p for u in rng.random(n).tolist()]
        return BlinkObservation(flight, phase, rx, fp, nlos, missed)

    def receive(self, obs: BlinkObservation, start: float, got: list, rx0_local: float, rx_rate: float,
                offset_ppm: float, address: int, seq: int, rng: np.random.Generator,
                usb_latency_s: tuple[float, float], processing_s: float) -> tuple[list, float]:
        """The reports of the receivers ``got`` (indices) of a blink sent at true time ``start``:
        ``[(t_out, RawReport), ...]`` and the arrival on the receivers' clock at receiver 0.
        ``rx0_local`` is the receivers' clock at ``start``, ``rx_rate`` its rate (1 + ppm 1e-6)."""
        rx_true = [start + f for f in obs.flight_s]
        rx_local = [rx0_local + (t - start) * rx_rate for t in rx_true]
        u = rng.uniform(0.0, 2 * _PI)
        phase = [(v + u + _PI) % TWO_PI - _PI for v in obs.phase_rad]  # wrap_pi: the unknown transmit phase
        out: list = []
        if got:
            k = len(got)
            reps = self._reports(address, seq, [rx_local[i] for i in got], [phase[i] for i in got],
                                 [obs.rx_level_dbm[i] for i in got], [obs.fp_level_dbm[i] for i in got],
                                 offset_ppm, rng, got)
            lat = rng.uniform(usb_latency_s[0], usb_latency_s[1], k).tolist()
            out = [(rx_true[i] + processing_s + la, rep) for i, la, rep in zip(got, lat, reps)]
        return out, rx_local[0]

    def _reports(self, address: int, seq: int, rx_time: list, phase: list, rx_level: list, fp_level: list,
                 offset_ppm: float, rng: np.random.Generator, receivers: list) -> list:
        """:func:`~xrloc_core.sim.receiver.reports` on lists (same draws, same operations)."""
        k = len(rx_time)
        n = RXPACC_TYPICAL
        a_db = PRF64_POWER_CONSTANT_DB
        theta = rng.uniform(0.0, 2.0 * _PI, k).tolist()
        std = rng.normal(STD_NOISE_TYPICAL, 3.0, k).tolist()
        car = int(round(-offset_ppm * 1e-6 * self._carrier_hz / FREQ_OFFSET_MULTIPLIER_HZ))
        car = max(-(1 << 20), min((1 << 20) - 1, car))
        sqrt, cos, sin = math.sqrt, math.cos, math.sin
        addr = address & 0xFFFF  # 8 or 16 bits: the tag masks it to its address width
        sq = seq & 0xFF
        out = []
        for j in range(k):
            cir_pwr = min(round(10.0 ** ((rx_level[j] + a_db) / 10.0) * n * n / _CIR_SCALE), 0xFFFF)
            fp_sum = 10.0 ** ((fp_level[j] + a_db) / 10.0) * n * n
            f1 = min(round(sqrt(fp_sum * _FP_SPLIT[0])), 0xFFFF)
            f2 = min(round(sqrt(fp_sum * _FP_SPLIT[1])), 0xFFFF)
            f3 = min(round(sqrt(fp_sum * _FP_SPLIT[2])), 0xFFFF)
            amplitude = min(max(f2 / 2.0, 1.0), IQ_MAX)
            th = theta[j]
            rcphase = round(th * RCPHASE_STEPS / (2.0 * _PI)) % RCPHASE_STEPS
            x = th - phase[j]
            fp_i = round(amplitude * cos(x))
            fp_q = round(amplitude * sin(x))
            t = rx_time[j]
            fp_index = round((FP_INDEX_TYPICAL + (t / 1.0016e-9) % 1.0) * 64)
            std_noise = max(1, round(std[j]))
            taps = _cir(fp_i, fp_q, amplitude, std_noise, rng) if self._cir else _NO_CIR
            out.append(RawReport(receivers[j], addr, sq, round(t / DW_TICK_S) % _STAMP_MOD, rcphase, fp_i, fp_q,
                                 fp_index, f1, f2, f3, cir_pwr, n, std_noise, car, taps))
        return out


class ReferencePhysics(BlinkPhysics):
    """The same physics through the numpy functions of :mod:`.channel` and :mod:`.receiver`
    (what the tests and ``xrloc bench emulator`` compare :class:`BlinkPhysics` with)."""

    def __init__(self, config: Any) -> None:
        super().__init__(config)
        self._config = config

    def levels(self, x: float, y: float) -> list:
        pos = self.position(x, y)
        d = np.sqrt(np.sum((self._ants_np - pos) ** 2, axis=1))
        return (RX_LEVEL_1M_DBM - 20.0 * np.log10(np.maximum(d, 0.05))).tolist()

    def observe(self, x: float, y: float, rng: np.random.Generator) -> Any:
        cfg = self._config
        return observe(cfg.setup, self.position(x, y), rng, cfg.channel, cfg.bias)

    def receive(self, obs: Any, start: float, got: list, rx0_local: float, rx_rate: float,
                offset_ppm: float, address: int, seq: int, rng: np.random.Generator,
                usb_latency_s: tuple[float, float], processing_s: float) -> tuple[list, float]:
        rx_true = start + obs.flight_s
        rx_local = rx0_local + (rx_true - start) * rx_rate
        phase = wrap_pi(obs.phase_rad + rng.uniform(0.0, 2 * math.pi))
        g = np.asarray(got, dtype=np.int64)
        out: list = []
        if len(g):
            reps = reports(address, seq, rx_local[g], phase[g], obs.rx_level_dbm[g], obs.fp_level_dbm[g],
                           offset_ppm, rng, carrier_hz=self._carrier_hz, cir=self._cir, receivers=g)
            t_out = rx_true[g] + processing_s + rng.uniform(usb_latency_s[0], usb_latency_s[1], len(g))
            out = [(float(t), rep) for t, rep in zip(t_out, reps)]
        return out, float(rx_local[0])
