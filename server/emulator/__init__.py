"""The hardware emulator: six DW1000 receivers and a LoRa gateway on pseudo-terminals (``xrloc emulate``)."""

from .emulator import Emulator, EmulatorOptions

__all__ = ["Emulator", "EmulatorOptions"]
