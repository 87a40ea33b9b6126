"""The byte examples in docs/protocols.md are what the codecs produce."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from xrloc_core.wire.dw1000 import CompactReport
from xrloc_core.wire.gateway import TxAt
from xrloc_core.wire.mac import (
    AcceptEntry, JoinAccept, JoinRequest, JoinSlots, Leave, Reslot, SlotAssignment, TimeSync,
)
from xrloc_core.wire.min import MinDecoder, encode_frame
from xrloc_core.wire.transport import encode_ack, encode_nack, encode_reset

DOC = (Path(__file__).resolve().parents[2] / "docs" / "protocols.md").read_text(encoding="utf-8")
EUI = 0x0011223344556677
REPORT = CompactReport(7, 254, 32, 0x0123456789, 1000, -2)


def _row(label: str) -> bytes:
    """The last backticked hex of the table row that starts with ``| label |``."""
    rows = [line for line in DOC.splitlines() if line.startswith(f"| {label} |")]
    assert len(rows) == 1, f"{label!r}: {len(rows)} rows in docs/protocols.md"
    return bytes.fromhex(re.findall(r"`([0-9A-F ]+)`", rows[0])[-1])


EXAMPLES = {
    "plain, id 05, compact report": encode_frame(0x05, REPORT.encode()),
    "transport, id 00, seq 05, compact report": encode_frame(0x80, REPORT.encode(), seq=5),
    "ACK rn 03": encode_ack(3),
    "NACK rn 03, holding 07": encode_nack(3, 7),
    "RESET": encode_reset(),
    "transport id 2A (ID/control AA), seq 01, a compact report": encode_frame(0xAA, REPORT.encode(), seq=1),
    "JOIN_REQUEST 100 Hz, 3000 mV": JoinRequest(EUI, 100.0, 3000).encode(),
    "SLOT_ASSIGN short 5, offset 3, period 10, epoch 42": SlotAssignment(EUI, 5, 3, 10, 42).encode(),
    "TIME_SYNC 100 000 000 us, superframe 100": TimeSync(100_000_000, 100).encode(),
    "RESLOT short 5, offset 7, period 10, from superframe 50": Reslot(5, 7, 10, 50).encode(),
    "LEAVE short 5": Leave(5).encode(),
    "JOIN_ACCEPT at 100 000 000 us, superframe 100, epoch 100: short 6677 offset 3 and EUI ..55-00-42 short 0042 "
    "offset 4, period 1000": JoinAccept(100_000_000, 100, 100, (AcceptEntry(EUI, 0x6677, 3, 1000),
                                                                AcceptEntry(0x0011223344550042, 0x42, 4, 1000))).encode(),
    "JOIN_SLOTS at 100 000 000 us, superframe 100, 54 ms slots, polling 6677 and 0042, 2 open":
        JoinSlots(100_000_000, 100, 54, 2, (0x6677, 0x0042)).encode(),
}


@pytest.mark.parametrize("label", sorted(EXAMPLES))
def test_documented_bytes(label):
    assert _row(label) == EXAMPLES[label]


def test_documented_extended_report_and_tx_at():
    ext = CompactReport(775, 254, 32, 0x0123456789, 1000, -2)
    assert "`00 07 03 FE 20 89 67 45 23 01 E8 03 FE FF`" in DOC
    framed = encode_frame(0x00, ext.encode(extended=True)).hex(" ").upper()
    assert f"`{framed}`" in DOC
    tx = TxAt(7, 5_000_000, JoinRequest(EUI, 100.0, 3000).encode()).frame().hex(" ").upper()
    assert f"`{tx}`" in DOC
    assert [f.min_id for f in MinDecoder().feed(_row("RESET") + _row("ACK rn 03"))] == [0xFE, 0xFF]
