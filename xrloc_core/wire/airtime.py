"""Air time of LoRa (SX1272) packets and of UWB (DW1000) blinks, in seconds.

LoRa, Semtech AN1200.13 "LoRa Modem Designer's Guide"::

    Tsym      = 2^SF / BW
    Tpreamble = (Npreamble + 4.25) Tsym
    Npayload  = 8 + max(ceil((8 PL - 4 SF + 28 + 16 CRC - 20 IH) / (4 (SF - 2 DE))) (CR + 4), 0)
    T         = Tpreamble + Npayload Tsym

with PL payload bytes, CRC 1 when the payload CRC is on, IH 1 for an implicit header, DE 1 with
LowDataRateOptimize, CR 1..4 for 4/5..4/8. The SX1272 needs LowDataRateOptimize (RegModemConfig1
bit 0) when a symbol lasts 16 ms or more: SF11 and SF12 at 125 kHz, SF12 at 250 kHz.

UWB, the DW1000 user manual's frame-duration arithmetic (IEEE 802.15.4-2011 HRP UWB PHY)::

    T = (PSR + SFD) Tpsym + 21 Tphr + Nbits Tdsym
    Nbits = 8 L + 48 ceil(8 L / 330)

Tpsym is the preamble symbol (993.59 ns at 16 MHz PRF, 1017.63 ns at 64 MHz); the SFD is 8 symbols
(64 at 110 kb/s) for the standard SFD, 8 / 16 / 64 symbols at 6.8 M / 850 k / 110 k for the Decawave
SFD; the 21-bit PHR goes at 850 kb/s (1025.64 ns per bit), or 110 kb/s (8205.13 ns) at that rate;
L payload bytes including the 2-byte FCS, each 330-bit block Reed-Solomon coded with 48 parity bits,
sent at Tdsym = 128.21 / 1025.64 / 8205.13 ns per bit at 6.8 M / 850 k / 110 k.
"""

from __future__ import annotations

import math

LORA_HEADER_SYMBOLS = 8
LORA_PREAMBLE_EXTRA_SYMBOLS = 4.25
"""Sync word and SFD after the programmed preamble (AN1200.13)."""

UWB_PREAMBLE_SYMBOL_S = {16: 993.59e-9, 64: 1017.63e-9}
"""Preamble symbol duration by PRF (MHz)."""
UWB_DATA_BIT_S = {110_000: 8205.13e-9, 850_000: 1025.64e-9, 6_800_000: 128.21e-9}
"""Data symbol (one coded bit) duration by data rate (b/s)."""
UWB_PHR_BITS = 21
UWB_RS_BLOCK_BITS = 330
UWB_RS_PARITY_BITS = 48
UWB_SFD_SYMBOLS = {
    (110_000, True): 64, (850_000, True): 8, (6_800_000, True): 8,
    (110_000, False): 64, (850_000, False): 16, (6_800_000, False): 8,
}
"""SFD length by (data rate, standard SFD)."""
UWB_PSR = (64, 128, 256, 512, 1024, 1536, 2048, 4096)
"""Preamble lengths (symbols) the DW1000 can send."""
BLINK_FRAME_B = 12
"""IEEE 802.15.4 blink: frame control, seq, EUI-64, FCS."""


def ldro_required(sf: int, bw_hz: int) -> bool:
    """LowDataRateOptimize rule of the SX1272: on for SF11/12 at 125 kHz and SF12 at 250 kHz."""
    return (bw_hz == 125_000 and sf >= 11) or (bw_hz == 250_000 and sf == 12)


def lora_symbol_s(sf: int, bw_hz: int) -> float:
    return (1 << sf) / bw_hz


def lora_payload_symbols(payload_b: int, sf: int, cr: int = 1, *, crc: bool = True,
                         explicit_header: bool = True, ldro: bool = False) -> int:
    """Number of payload symbols (header included) of a ``payload_b``-byte packet."""
    num = 8 * payload_b - 4 * sf + 28 + 16 * crc - 20 * (not explicit_header)
    den = 4 * (sf - 2 * ldro)
    return LORA_HEADER_SYMBOLS + max(math.ceil(num / den) * (cr + 4), 0)


def lora_airtime_s(payload_b: int, sf: int = 7, bw_hz: int = 125_000, cr: int = 1, *,
                   preamble: int = 8, crc: bool = True, explicit_header: bool = True,
                   ldro: bool | None = None) -> float:
    """Time on air (s) of one LoRa packet; ``ldro=None`` applies :func:`ldro_required`."""
    if not 6 <= sf <= 12:
        raise ValueError(f"spreading factor must be 6..12, got {sf}")
    if not 1 <= cr <= 4:
        raise ValueError(f"coding rate index must be 1..4 (4/5..4/8), got {cr}")
    if not 0 <= payload_b <= 255:
        raise ValueError(f"LoRa payload must be 0..255 bytes, got {payload_b}")
    if bw_hz <= 0:
        raise ValueError(f"bandwidth must be positive, got {bw_hz}")
    de = ldro_required(sf, bw_hz) if ldro is None else ldro
    tsym = lora_symbol_s(sf, bw_hz)
    n = lora_payload_symbols(payload_b, sf, cr, crc=crc, explicit_header=explicit_header, ldro=de)
    return (preamble + LORA_PREAMBLE_EXTRA_SYMBOLS) * tsym + n * tsym


def uwb_frame_s(payload_b: int = BLINK_FRAME_B, *, data_rate_bps: int = 6_800_000,
                preamble: int = 128, prf_mhz: int = 64, standard_sfd: bool = True) -> float:
    """Time on air (s) of one UWB frame of ``payload_b`` bytes (FCS included)."""
    if data_rate_bps not in UWB_DATA_BIT_S:
        raise ValueError(f"data rate must be one of {sorted(UWB_DATA_BIT_S)} b/s, got {data_rate_bps}")
    if prf_mhz not in UWB_PREAMBLE_SYMBOL_S:
        raise ValueError(f"PRF must be 16 or 64 MHz, got {prf_mhz}")
    if preamble not in UWB_PSR:
        raise ValueError(f"preamble must be one of {UWB_PSR} symbols, got {preamble}")
    if not 0 <= payload_b <= 1023:
        raise ValueError(f"UWB frame must be 0..1023 bytes, got {payload_b}")
    sfd = UWB_SFD_SYMBOLS[(data_rate_bps, standard_sfd)]
    phr_bit = UWB_DATA_BIT_S[110_000 if data_rate_bps == 110_000 else 850_000]
    bits = 8 * payload_b + UWB_RS_PARITY_BITS * math.ceil(8 * payload_b / UWB_RS_BLOCK_BITS)
    return ((preamble + sfd) * UWB_PREAMBLE_SYMBOL_S[prf_mhz] + UWB_PHR_BITS * phr_bit
            + bits * UWB_DATA_BIT_S[data_rate_bps])
