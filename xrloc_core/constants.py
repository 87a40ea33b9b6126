"""Physical and DW1000 constants, SI units. Sources: DW1000 user manual, IEEE 802.15.4 (see docs/)."""

from __future__ import annotations

C_M_S = 299_792_458.0
"""Speed of light in vacuum (m/s); air differs by 3e-4, inside the calibrated TOA offsets."""

DW_TICK_S = 1.0 / (128 * 499.2e6)
"""DW1000 time-stamp unit: 15.650040 ps (4.69 mm of flight)."""

DW_STAMP_BITS = 40
DW_STAMP_WRAP_S = (1 << DW_STAMP_BITS) * DW_TICK_S
"""RX_STAMP wraps every 2**40 ticks = 17.2074 s."""

UWB_CHANNEL_CENTRE_HZ = {
    1: 3494.4e6,
    2: 3993.6e6,
    3: 4492.8e6,
    4: 3993.6e6,
    5: 6489.6e6,
    7: 6489.6e6,
}
"""IEEE 802.15.4 UWB channel centre frequencies supported by the DW1000."""
