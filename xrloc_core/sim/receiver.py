"""A DW1000 receiver's quantisation: from a physical arrival to the raw register values it reports.

* RX_STAMP: the arrival on the receivers' shared time base in 15.65 ps ticks, modulo 2**40
  (it wraps every 17.2 s).
* RCPHASE and the first-path CIR sample: the host computes the carrier phase as
  ``arg(conj(IQ * exp(-j 2 pi RCPHASE / 128)))`` (FACTS.md). The receiver's resampler phase is
  continuous but reported in 7 bits, so a true resampler phase ``theta`` is drawn uniformly, the sample
  is ``IQ = A exp(j (theta - phase))`` and RCPHASE is ``round(128 theta / 2 pi) mod 128``: the host
  recovers the phase to within half an RCPHASE step (pi / 128), as with real hardware.
* Diagnostics of the full report (RXPACC, CIR_PWR, FP_AMPL1..3, STD_NOISE, FP_INDEX, DRX_CAR_INT and
  32 CIR taps) are chosen so that the DW1000 manual's power formulas give back the simulated levels:
  RX = 10 log10(C 2**17 / N**2) - A and FP = 10 log10((F1**2 + F2**2 + F3**2) / N**2) - A.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from ..constants import DW_STAMP_BITS, DW_TICK_S

RCPHASE_STEPS = 128
"""RCPHASE is a 7-bit field (RX_TTCKO byte 4 & 0x7F)."""

PRF64_POWER_CONSTANT_DB = 121.74
"""DW1000 manual 4.7: the constant A of the power formulas at 64 MHz PRF."""

RXPACC_TYPICAL = 118
"""Preamble symbols accumulated for a 128-symbol preamble after the SFD search (a few are lost)."""

STD_NOISE_TYPICAL = 40.0
"""STD_NOISE of a quiet indoor channel, in CIR units."""

FP_INDEX_TYPICAL = 745.0
"""First-path index (taps) where the LDE usually finds it at 64 MHz PRF; fractional part from timing."""

CIR_TAPS = 32
"""Taps of the full report's CIR excerpt around the first path."""

CIR_FIRST_PATH_TAP = 8
"""Position of the first-path tap inside the excerpt: some noise before it, the multipath tail after."""

FREQ_OFFSET_MULTIPLIER_HZ = 998.4e6 / 2.0 / 1024.0 / 131072.0
"""DW1000 carrier integrator unit at 6.8 Mbps (Hz per DRX_CAR_INT count)."""

IQ_MAX = 32000
"""Keep the first-path sample inside int16 with some headroom, as the accumulator saturates."""


class RawReport(NamedTuple):
    """The register values one receiver reports for one blink (an immutable record).

    ``address`` is the tag address (8 or 16 bits), ``seq`` the blink sequence mod 256, ``rx_stamp`` the 40-bit tick
    count, ``rcphase`` 0..127, ``fp_i``/``fp_q`` the int16 first-path sample. The rest feeds the full
    diagnostic report: ``fp_index`` is 10.6 fixed point (taps * 64), ``cir`` is (32, 2) int16 (I, Q) with
    the first path at :data:`CIR_FIRST_PATH_TAP`.
    """

    receiver: int
    address: int
    seq: int
    rx_stamp: int
    rcphase: int
    fp_i: int
    fp_q: int
    fp_index: int
    fp_ampl1: int
    fp_ampl2: int
    fp_ampl3: int
    cir_pwr: int
    rxpacc: int
    std_noise: int
    drx_car_int: int
    cir: np.ndarray


def stamp_ticks(t_s: float) -> int:
    """RX_STAMP for a time ``t_s`` (s, >= 0) on the receivers' time base: ticks modulo 2**40."""
    return int(round(t_s / DW_TICK_S)) % (1 << DW_STAMP_BITS)


def first_path_registers(phase_rad: float, amplitude: float, rng: np.random.Generator) -> tuple[int, int, int]:
    """(RCPHASE, I, Q) that a receiver reports for carrier ``phase_rad`` and first-path ``amplitude``."""
    theta = rng.uniform(0.0, 2.0 * math.pi)
    rcphase = int(round(theta * RCPHASE_STEPS / (2.0 * math.pi))) % RCPHASE_STEPS
    a = min(max(amplitude, 1.0), IQ_MAX)
    iq = a * np.exp(1j * (theta - phase_rad))
    return rcphase, int(round(iq.real)), int(round(iq.imag))


def reports(address: int, seq: int, rx_time_s: np.ndarray, phase_rad: np.ndarray, rx_level_dbm: np.ndarray,
            fp_level_dbm: np.ndarray, offset_ppm: float, rng: np.random.Generator, *,
            carrier_hz: float = 3494.4e6, cir: bool = False,
            receivers: np.ndarray | None = None) -> list[RawReport]:
    """Quantise one blink's arrivals at several receivers into :class:`RawReport` s.

    Arrays have shape (K,) for the K receivers that got the blink (their indices in ``receivers``,
    default 0..K-1): ``rx_time_s`` is the arrival on the receivers' clock (s), ``phase_rad`` the carrier
    phase, the levels are in dBm. ``offset_ppm`` is the tag's clock offset relative to the receivers and
    ``carrier_hz`` the channel centre (for DRX_CAR_INT). ``cir`` draws the 32-tap excerpt of the full
    report (otherwise an empty (0, 2) array).
    """
    k = len(rx_time_s)
    idx = np.arange(k) if receivers is None else np.asarray(receivers)
    n = RXPACC_TYPICAL
    a_db = PRF64_POWER_CONSTANT_DB
    cir_pwr = np.minimum(np.round(10.0 ** ((rx_level_dbm + a_db) / 10.0) * n * n / 2.0 ** 17), 0xFFFF)
    fp_sum = 10.0 ** ((fp_level_dbm + a_db) / 10.0) * n * n
    # The LDE's three first-path amplitudes are the samples around the peak: the middle one largest.
    f = np.minimum(np.round(np.sqrt(np.outer(fp_sum, [0.30, 0.45, 0.25]))), 0xFFFF).astype(np.int64)
    amplitude = np.clip(f[:, 1] / 2.0, 1.0, IQ_MAX)  # the CIR tap: half the LDE amplitude (two-sided)
    theta = rng.uniform(0.0, 2.0 * math.pi, k)
    rcphase = np.round(theta * RCPHASE_STEPS / (2.0 * math.pi)).astype(np.int64) % RCPHASE_STEPS
    iq = amplitude * np.exp(1j * (theta - phase_rad))
    fp_i = np.round(iq.real).astype(np.int64)
    fp_q = np.round(iq.imag).astype(np.int64)
    frac = (rx_time_s / 1.0016e-9) % 1.0  # the sub-tap position of the first path follows its timing
    fp_index = np.round((FP_INDEX_TYPICAL + frac) * 64).astype(np.int64)
    std_noise = np.maximum(1, np.round(rng.normal(STD_NOISE_TYPICAL, 3.0, k))).astype(np.int64)
    car_int = int(round(-offset_ppm * 1e-6 * carrier_hz / FREQ_OFFSET_MULTIPLIER_HZ))
    car_int = max(-(1 << 20), min((1 << 20) - 1, car_int))
    out = []
    for j in range(k):
        taps = _cir(int(fp_i[j]), int(fp_q[j]), float(amplitude[j]), int(std_noise[j]), rng) if cir else _NO_CIR
        out.append(RawReport(int(idx[j]), address & 0xFFFF, seq & 0xFF, stamp_ticks(float(rx_time_s[j])),
                             int(rcphase[j]), int(fp_i[j]), int(fp_q[j]), int(fp_index[j]), int(f[j, 0]),
                             int(f[j, 1]), int(f[j, 2]), int(cir_pwr[j]), n, int(std_noise[j]), car_int, taps))
    return out


_NO_CIR = np.zeros((0, 2), dtype=np.int16)
_NO_CIR.setflags(write=False)


def _cir(fp_i: int, fp_q: int, amplitude: float, std_noise: int, rng: np.random.Generator) -> np.ndarray:
    """The (32, 2) int16 CIR excerpt: noise, the first path at CIR_FIRST_PATH_TAP, a decaying tail."""
    cir = np.round(rng.normal(0.0, std_noise, (CIR_TAPS, 2)))
    cir[CIR_FIRST_PATH_TAP] = (fp_i, fp_q)
    tail = np.arange(1, CIR_TAPS - CIR_FIRST_PATH_TAP)
    amp = amplitude * 0.6 * np.exp(-tail / 6.0)
    ang = rng.uniform(0, 2 * math.pi, len(tail))
    cir[CIR_FIRST_PATH_TAP + 1:, 0] += np.round(amp * np.cos(ang))
    cir[CIR_FIRST_PATH_TAP + 1:, 1] += np.round(amp * np.sin(ang))
    return np.clip(cir, -32768, 32767).astype(np.int16)


def carrier_phase(rcphase: int, fp_i: int, fp_q: int) -> float:
    """The host's carrier phase (rad, (-pi, pi]) from the registers: arg(conj(IQ exp(-j 2 pi RCPHASE/128)))."""
    return float(np.angle(np.conj(complex(fp_i, fp_q) * np.exp(-2j * math.pi * rcphase / RCPHASE_STEPS))))
