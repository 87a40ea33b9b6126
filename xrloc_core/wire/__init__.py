"""Wire codecs, pure (no I/O): MIN framing, DW1000 receiver reports, blink assembly, the LoRa
gateway host protocol, the LoRa MAC air messages and air-time arithmetic. Byte layouts are drawn in
docs/protocols.md.
"""
