"""DW1000 receiver reports (MIN payloads from the XRLoc receiver firmware) and what they measure.

Three reports share payload type 0 and are told apart by their length (docs/protocols.md):

* compact, 13 B: ``type u8 | tag u8 | seq u8 | RCPHASE u8 | RX_STAMP 5 B LE | FP I int16 LE |
  FP Q int16 LE`` - what the receivers stream at full rate;
* extended compact, 14 B: the same with a 16-bit tag address (``tag u16 LE``), for more than 254
  tags (the MAC's short ids are 16 bits; an 8-bit report carries only their low byte);
* full diagnostic, 183 B: ``type u8 | seq u8 | SYS_STATUS 5 | RX_FINFO 4 | RX_FQUAL 8 | RX_TTCKI 4 |
  RX_TTCKO 5 | RX_TIME 14 | DRX_CAR_INT 3 | RXPACC_NOSAT 2 | LDE_THRESH 2 | LDE_PPINDX 2 | LDE_PPAMPL 2 |
  TC_SARL 2`` (55 B) then 32 CIR taps ``int16 I, int16 Q`` (128 B).

The full report carries no tag address: the firmware sends it only in diagnostic mode, where one tag
at a time is examined, so the host supplies the address (``diag_tag``, a setting of the daemon, by
default :data:`DIAG_TAG_DEFAULT`). Its CIR window starts :data:`CIR_FP_TAP_IN_WINDOW` taps before
``floor(FP_INDEX)``, so the first-path sample is window tap :data:`CIR_FP_TAP_IN_WINDOW`.

Carrier phase (the XRLoc host formula): ``arg(conj(IQ * exp(-j 2 pi RCPHASE / 128)))`` in
(-pi, pi], NaN for a zero sample. Time of arrival: RX_STAMP ticks of 15.65 ps, unwrapped across its
40-bit wrap (17.2 s) by one :class:`StampUnwrapper` per module (its receivers share a time base).
"""

from __future__ import annotations

import cmath
import math
import struct
from dataclasses import dataclass

import numpy as np

from ..constants import DW_STAMP_BITS, DW_TICK_S
from ..errors import FrameError

REPORT_TYPE = 0
REPORT_MIN_ID = 0x00
"""MIN application id of receiver reports (xrloc convention; ids 1..63 are free for commands)."""

COMPACT_REPORT_B = 13
EXTENDED_REPORT_B = 14
"""The compact report with a 16-bit tag address; one byte more, so 1000 tags can be told apart."""
FULL_REPORT_B = 183
FULL_HEADER_B = 55
CIR_TAPS = 32
CIR_FP_TAP_IN_WINDOW = 8
"""First-path tap inside the 32-tap window: 8 taps of pre-cursor noise, 23 of multipath after it."""

DIAG_TAG_DEFAULT = 0
"""Tag address given to full reports when the host has not set the tag under diagnosis."""

RCPHASE_STEPS = 128
STAMP_MASK = (1 << DW_STAMP_BITS) - 1
_HALF_WRAP = 1 << (DW_STAMP_BITS - 1)

PRF_A_DB = {16: 113.77, 64: 121.74}
"""The constant A of the DW1000 power formulas (user manual 4.7), by PRF in MHz."""
RX_TTCKI_BY_PRF = {16: 0x01F00000, 64: 0x01FC0000}
"""RX_TTCKI reads one of two values, which reveals the PRF of the received frame."""

RXPACC_SFD_CORRECTION = {
    (110_000, True): 64, (850_000, True): 5, (6_800_000, True): 5,
    (110_000, False): 82, (850_000, False): 18, (6_800_000, False): 10,
}
"""Symbols to subtract from RXPACC when RXPACC == RXPACC_NOSAT (user manual, RXPACC_NOSAT table),
keyed by (data rate bps, standard SFD)."""
_RXBR_BPS = (110_000, 850_000, 6_800_000)

LOS_MAX_DB = 6.0
"""RX - FP below this: line of sight (user manual 4.7 heuristic)."""
NLOS_MIN_DB = 10.0
"""RX - FP above this: likely non line of sight; between the two: uncertain."""

_ROT = tuple(cmath.exp(-2j * math.pi * k / RCPHASE_STEPS) for k in range(RCPHASE_STEPS))
_COMPACT = struct.Struct("<BBBBIBhh")
_EXTENDED = struct.Struct("<BHBBIBhh")
_FULL = struct.Struct("<BB IB I HHHH I IB IBHHIB HB HHHHH 64h")
_unpack_compact = _COMPACT.unpack
_unpack_extended = _EXTENDED.unpack
assert _COMPACT.size == COMPACT_REPORT_B and _FULL.size == FULL_REPORT_B
assert _EXTENDED.size == EXTENDED_REPORT_B


def carrier_phase(i: int, q: int, rcphase: int) -> float:
    """Carrier phase (rad, (-pi, pi]) of a first-path sample ``I + jQ`` corrected by RCPHASE (0..127)."""
    if i == 0 and q == 0:
        return math.nan
    z = complex(i, q) * _ROT[rcphase & 0x7F]
    return math.atan2(-z.imag, z.real) if z.imag != 0.0 else (math.pi if z.real < 0 else 0.0)


def carrier_phase_array(i: np.ndarray, q: np.ndarray, rcphase: np.ndarray) -> np.ndarray:
    """Vector form of :func:`carrier_phase`: arrays of equal shape in, float64 radians out."""
    z = (np.asarray(i, np.float64) + 1j * np.asarray(q, np.float64)) * np.exp(
        -2j * np.pi * (np.asarray(rcphase) & 0x7F) / RCPHASE_STEPS)
    out = np.angle(np.conj(z))
    out = np.where(out == -np.pi, np.pi, out)
    return np.where((np.asarray(i) == 0) & (np.asarray(q) == 0), np.nan, out)


def rxpacc_corrected(rxpacc: int, rxpacc_nosat: int, data_rate_bps: int = 6_800_000,
                     standard_sfd: bool = True) -> int:
    """Preamble accumulation count N for the power formulas (SFD symbols removed when saturated)."""
    if rxpacc == rxpacc_nosat:
        return rxpacc - RXPACC_SFD_CORRECTION[(data_rate_bps, standard_sfd)]
    return rxpacc


def first_path_power_dbm(f1: int, f2: int, f3: int, n: int, prf_mhz: int = 64) -> float:
    """First-path power (dBm): 10 log10((F1^2 + F2^2 + F3^2) / N^2) - A; -inf when it is zero."""
    if n <= 0:
        return math.nan
    p = (f1 * f1 + f2 * f2 + f3 * f3) / (n * n)
    return 10.0 * math.log10(p) - PRF_A_DB[prf_mhz] if p > 0 else -math.inf


def rx_power_dbm(cir_pwr: int, n: int, prf_mhz: int = 64) -> float:
    """Receive power (dBm): 10 log10(C * 2^17 / N^2) - A; -inf when C is zero."""
    if n <= 0:
        return math.nan
    p = cir_pwr * 131072.0 / (n * n)
    return 10.0 * math.log10(p) - PRF_A_DB[prf_mhz] if p > 0 else -math.inf


def los_indicator(rx_dbm: float, fp_dbm: float) -> str:
    """``"los"``, ``"uncertain"`` or ``"nlos"`` from RX - FP (see :data:`LOS_MAX_DB`)."""
    d = rx_dbm - fp_dbm
    if not math.isfinite(d):
        return "uncertain"
    if d < LOS_MAX_DB:
        return "los"
    return "nlos" if d > NLOS_MIN_DB else "uncertain"


@dataclass(frozen=True, slots=True)
class CompactReport:
    """One receiver's compact report of one blink. ``rx_stamp`` in ticks (40 bits), I/Q int16.

    ``tag`` is the address the report carried: 8 bits in the 13-byte report, 16 in the extended one."""

    tag: int
    seq: int
    rcphase: int
    rx_stamp: int
    fp_i: int
    fp_q: int

    @property
    def phase(self) -> float:
        """Carrier phase (rad), see :func:`carrier_phase`."""
        return carrier_phase(self.fp_i, self.fp_q, self.rcphase)

    def encode(self, extended: bool = False) -> bytes:
        """The 13-byte payload (``extended``: the 14-byte one with a 16-bit tag address); raises
        ``ValueError`` when a field is out of range."""
        _check("tag", self.tag, 0, 0xFFFF if extended else 255)
        _check("seq", self.seq, 0, 255)
        _check("rcphase", self.rcphase, 0, 127)
        _check("rx_stamp", self.rx_stamp, 0, STAMP_MASK)
        _check("fp_i", self.fp_i, -32768, 32767)
        _check("fp_q", self.fp_q, -32768, 32767)
        fmt = _EXTENDED if extended else _COMPACT
        return fmt.pack(REPORT_TYPE, self.tag, self.seq, self.rcphase, self.rx_stamp & 0xFFFFFFFF,
                        self.rx_stamp >> 32, self.fp_i, self.fp_q)


@dataclass(frozen=True, slots=True)
class FullReport:
    """One receiver's full diagnostic report. Register fields are raw integers; see the properties
    for physical values. ``cir_i``/``cir_q`` hold the 32 window taps. ``tag`` is not on the wire.
    """

    seq: int
    sys_status: int
    rx_finfo: int
    std_noise: int
    fp_ampl2: int
    fp_ampl3: int
    cir_pwr: int
    rx_ttcki: int
    rxtofs: int
    """RX_TTCKO bits 18:0, signed."""
    rsmpdel: int
    rcphase: int
    rx_stamp: int
    fp_index_raw: int
    """FP_INDEX, fixed point 10.6 (taps * 64)."""
    fp_ampl1: int
    rx_rawst: int
    drx_car_int: int
    """Carrier recovery integrator, 21-bit signed."""
    rxpacc_nosat: int
    lde_thresh: int
    lde_ppindx: int
    lde_ppampl: int
    tc_sarl: int
    cir_i: tuple[int, ...]
    cir_q: tuple[int, ...]
    tag: int = DIAG_TAG_DEFAULT

    @property
    def fp_index(self) -> float:
        """First-path index in CIR taps (~1.0016 ns each)."""
        return self.fp_index_raw / 64.0

    @property
    def rxpacc(self) -> int:
        return (self.rx_finfo >> 20) & 0xFFF

    @property
    def prf_mhz(self) -> int:
        """PRF from RX_TTCKI (64 MHz unless it reads the 16 MHz value)."""
        return 16 if self.rx_ttcki == RX_TTCKI_BY_PRF[16] else 64

    @property
    def data_rate_bps(self) -> int:
        """Data rate from RX_FINFO.RXBR (bits 14:13); the reserved code reads as 6.8 Mb/s."""
        return _RXBR_BPS[min((self.rx_finfo >> 13) & 0x3, 2)]

    @property
    def fp_i(self) -> int:
        return self.cir_i[CIR_FP_TAP_IN_WINDOW]

    @property
    def fp_q(self) -> int:
        return self.cir_q[CIR_FP_TAP_IN_WINDOW]

    @property
    def phase(self) -> float:
        """Carrier phase (rad) of the first-path tap, see :func:`carrier_phase`."""
        return carrier_phase(self.fp_i, self.fp_q, self.rcphase)

    @property
    def cir(self) -> np.ndarray:
        """The window as complex128 (32,), raw accumulator units."""
        return np.asarray(self.cir_i, np.float64) + 1j * np.asarray(self.cir_q, np.float64)

    def n_corrected(self, standard_sfd: bool = True) -> int:
        return rxpacc_corrected(self.rxpacc, self.rxpacc_nosat, self.data_rate_bps, standard_sfd)

    def fp_power_dbm(self, standard_sfd: bool = True) -> float:
        return first_path_power_dbm(self.fp_ampl1, self.fp_ampl2, self.fp_ampl3,
                                    self.n_corrected(standard_sfd), self.prf_mhz)

    def rx_power_dbm(self, standard_sfd: bool = True) -> float:
        return rx_power_dbm(self.cir_pwr, self.n_corrected(standard_sfd), self.prf_mhz)

    def los(self, standard_sfd: bool = True) -> str:
        """``"los"``, ``"uncertain"`` or ``"nlos"``, see :func:`los_indicator`."""
        return los_indicator(self.rx_power_dbm(standard_sfd), self.fp_power_dbm(standard_sfd))

    def to_compact(self) -> CompactReport:
        return CompactReport(self.tag, self.seq, self.rcphase, self.rx_stamp, self.fp_i, self.fp_q)

    def encode(self) -> bytes:
        """The 183-byte payload; raises ``ValueError`` when a field is out of range."""
        for name, lo, hi in _FULL_RANGES:
            _check(name, getattr(self, name), lo, hi)
        if len(self.cir_i) != CIR_TAPS or len(self.cir_q) != CIR_TAPS:
            raise ValueError(f"cir_i and cir_q need {CIR_TAPS} taps each")
        for v in self.cir_i + self.cir_q:
            _check("cir tap", v, -32768, 32767)
        cir = [v for pair in zip(self.cir_i, self.cir_q) for v in pair]
        ttcko = (self.rxtofs & 0x7FFFF) | (self.rsmpdel << 24)
        car = self.drx_car_int & 0x1FFFFF
        return _FULL.pack(
            REPORT_TYPE, self.seq, self.sys_status & 0xFFFFFFFF, self.sys_status >> 32, self.rx_finfo,
            self.std_noise, self.fp_ampl2, self.fp_ampl3, self.cir_pwr, self.rx_ttcki,
            ttcko, self.rcphase, self.rx_stamp & 0xFFFFFFFF, self.rx_stamp >> 32, self.fp_index_raw,
            self.fp_ampl1, self.rx_rawst & 0xFFFFFFFF, self.rx_rawst >> 32, car & 0xFFFF, car >> 16,
            self.rxpacc_nosat, self.lde_thresh, self.lde_ppindx, self.lde_ppampl, self.tc_sarl, *cir)


_U16 = (0, 0xFFFF)
_FULL_RANGES = (
    ("seq", 0, 255), ("sys_status", 0, (1 << 40) - 1), ("rx_finfo", 0, 0xFFFFFFFF),
    ("std_noise", *_U16), ("fp_ampl2", *_U16), ("fp_ampl3", *_U16), ("cir_pwr", *_U16),
    ("rx_ttcki", 0, 0xFFFFFFFF), ("rxtofs", -(1 << 18), (1 << 18) - 1), ("rsmpdel", 0, 255),
    ("rcphase", 0, 127), ("rx_stamp", 0, STAMP_MASK), ("fp_index_raw", *_U16), ("fp_ampl1", *_U16),
    ("rx_rawst", 0, STAMP_MASK), ("drx_car_int", -(1 << 20), (1 << 20) - 1), ("rxpacc_nosat", *_U16),
    ("lde_thresh", *_U16), ("lde_ppindx", *_U16), ("lde_ppampl", *_U16), ("tc_sarl", *_U16),
)


def _check(name: str, v: int, lo: int, hi: int) -> None:
    if not isinstance(v, int) or not lo <= v <= hi:
        raise ValueError(f"{name} must be an integer in {lo}..{hi}, got {v!r}")


def _signed(v: int, bits: int) -> int:
    v &= (1 << bits) - 1
    return v - (1 << bits) if v >> (bits - 1) else v


def decode_compact(payload: bytes) -> CompactReport:
    """Decode a 13-byte compact report; raises :class:`FrameError` otherwise."""
    if len(payload) != COMPACT_REPORT_B or payload[0] != REPORT_TYPE:
        raise FrameError(f"not a compact report ({len(payload)} B, type {payload[:1].hex() or '-'})",
                         payload)
    _, tag, seq, rcp, lo, hi, i, q = _COMPACT.unpack(payload)
    return CompactReport(tag, seq, rcp & 0x7F, lo | hi << 32, i, q)


def decode_extended(payload: bytes) -> CompactReport:
    """Decode a 14-byte extended compact report (16-bit tag address); raises :class:`FrameError`."""
    if len(payload) != EXTENDED_REPORT_B or payload[0] != REPORT_TYPE:
        raise FrameError(f"not an extended report ({len(payload)} B, type {payload[:1].hex() or '-'})",
                         payload)
    _, tag, seq, rcp, lo, hi, i, q = _EXTENDED.unpack(payload)
    return CompactReport(tag, seq, rcp & 0x7F, lo | hi << 32, i, q)


def decode_full(payload: bytes, diag_tag: int = DIAG_TAG_DEFAULT) -> FullReport:
    """Decode a 183-byte full diagnostic report (tag address ``diag_tag``); raises :class:`FrameError`."""
    if len(payload) != FULL_REPORT_B or payload[0] != REPORT_TYPE:
        raise FrameError(f"not a full report ({len(payload)} B, type {payload[:1].hex() or '-'})", payload)
    v = _FULL.unpack(payload)
    (_, seq, ss_lo, ss_hi, finfo, noise, a2, a3, cpwr, ttcki, ttcko, ttcko4, st_lo, st_hi, fpi, a1,
     raw_lo, raw_hi, car_lo, car_hi, nosat, thr, ppi, ppa, sarl) = v[:25]
    cir = v[25:]
    return FullReport(
        seq=seq, sys_status=ss_lo | ss_hi << 32, rx_finfo=finfo, std_noise=noise, fp_ampl2=a2,
        fp_ampl3=a3, cir_pwr=cpwr, rx_ttcki=ttcki, rxtofs=_signed(ttcko, 19), rsmpdel=ttcko >> 24,
        rcphase=ttcko4 & 0x7F, rx_stamp=st_lo | st_hi << 32, fp_index_raw=fpi, fp_ampl1=a1,
        rx_rawst=raw_lo | raw_hi << 32, drx_car_int=_signed(car_lo | car_hi << 16, 21),
        rxpacc_nosat=nosat, lde_thresh=thr, lde_ppindx=ppi, lde_ppampl=ppa, tc_sarl=sarl,
        cir_i=tuple(cir[0::2]), cir_q=tuple(cir[1::2]), tag=diag_tag)


def decode_report(payload: bytes, diag_tag: int = DIAG_TAG_DEFAULT) -> CompactReport | FullReport:
    """Any report, told apart by length; raises :class:`FrameError` for anything else."""
    n = len(payload)
    if n == COMPACT_REPORT_B:
        if payload[0] == REPORT_TYPE:  # the full-rate path, inlined
            _, tag, seq, rcp, lo, hi, i, q = _unpack_compact(payload)
            return CompactReport(tag, seq, rcp & 0x7F, lo | hi << 32, i, q)
        return decode_compact(payload)
    if n == EXTENDED_REPORT_B:
        if payload[0] == REPORT_TYPE:
            _, tag, seq, rcp, lo, hi, i, q = _unpack_extended(payload)
            return CompactReport(tag, seq, rcp & 0x7F, lo | hi << 32, i, q)
        return decode_extended(payload)
    if n == FULL_REPORT_B:
        return decode_full(payload, diag_tag)
    raise FrameError(f"receiver report of {n} B: expected {COMPACT_REPORT_B} (compact), "
                     f"{EXTENDED_REPORT_B} (extended) or {FULL_REPORT_B} (full diagnostic)", payload)


class StampUnwrapper:
    """Unwraps 40-bit RX_STAMPs into a monotone tick count; one per module, shared by its receivers.

    A stamp within half a wrap (8.6 s) behind the newest one is taken as late (reports of one blink
    from six receivers, out of order), anything else as forward. The first stamp defines the epoch:
    the result is ticks since the wrap period the first stamp fell in. :meth:`reset` after a SYNC
    pulse restarts the receivers' counters.
    """

    def __init__(self) -> None:
        self._last: int | None = None
        self.wraps = 0

    def reset(self) -> None:
        self._last = None
        self.wraps = 0

    def unwrap(self, stamp: int) -> int:
        """Unwrapped ticks of ``stamp`` (0 .. 2^40 - 1)."""
        stamp &= STAMP_MASK
        last = self._last
        if last is None:
            self._last = stamp
            return stamp
        d = (stamp - last) & STAMP_MASK
        if d >= _HALF_WRAP:  # behind the newest stamp: a late report, do not move forward
            return last - ((1 << DW_STAMP_BITS) - d)
        new = last + d
        if (new >> DW_STAMP_BITS) != (last >> DW_STAMP_BITS):
            self.wraps += 1
        self._last = new
        return new

    def seconds(self, stamp: int) -> float:
        """Unwrapped time of ``stamp`` in seconds on the module time base."""
        return self.unwrap(stamp) * DW_TICK_S
