"""MIN framing, as the XRLoc receiver firmware writes it on USB CDC (and the LoRa gateway link reuses).

A frame on the wire (byte offsets before stuffing)::

    +------+------+------+---------+-------+--------+-------------------+--------------+------+
    | 0xAA | 0xAA | 0xAA | ID/ctrl | [seq] | length | payload (0..255)  | CRC-32 (BE)  | 0x55 |
    +------+------+------+---------+-------+--------+-------------------+--------------+------+
      0      1      2      3         4       4 or 5   5 or 6 ...          4 bytes        EOF
                         |<----------------- body: stuffed --------------------------->|

    ID/ctrl  bit 7 set: transport frame, a sequence byte follows; bits 5..0: application id.
             0xFF is the transport ACK, 0xFE the transport RESET; 0xAA (transport id 42) is
             told from junk before a header by its CRC.
    CRC-32   zlib polynomial (0xEDB88320 reflected), over ID/ctrl, [seq], length and payload,
             sent most significant byte first.
    Stuffing after any two consecutive 0xAA inside the body the sender inserts 0x55, which the
             receiver drops; so three 0xAA never occur inside a body and always mean "new frame".
             The EOF byte is not stuffed.

The decoder works on ``bytes`` with ``find`` and slicing: a frame whose body contains no two
consecutive 0xAA (nearly every frame) is located, checked and cut out with a handful of C-level
calls. Only bodies with a 0xAA 0xAA pair go through the byte-by-byte unstuffing path. It never
raises: every byte it drops is counted in :class:`MinStats`.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

HEADER_BYTE = 0xAA
STUFF_BYTE = 0x55
EOF_BYTE = 0x55
HEADER = b"\xaa\xaa\xaa"
_PAIR = b"\xaa\xaa"

TRANSPORT_BIT = 0x80
ID_MASK = 0x3F
ACK_ID = 0xFF
RESET_ID = 0xFE

AA_ID = 0xAA
"""ID/control 0xAA is transport id 42, which the reference sends like any other. After a header it
makes a run of four (five, with seq 0xAA) 0xAA, which junk before a header can make too: the
decoder takes the run as this ID only when that frame's CRC checks, so a frame cut off after an 0xAA
(a receiver reset mid-frame) still cannot swallow the header of the next one."""

MAX_PAYLOAD_B = 255
"""The length byte is 8 bits; a smaller limit can be given to the decoder to reject junk early."""

MAX_FRAME_WIRE_B = 3 + (2 + 1 + MAX_PAYLOAD_B + 4) * 3 // 2 + 1
"""Worst case on the wire: header, body grown by one stuff byte per 0xAA pair, EOF (397 B)."""


@dataclass(frozen=True, slots=True)
class MinFrame:
    """One decoded frame. ``min_id`` is the full ID/control byte (ACK 0xFF, RESET 0xFE included);
    :attr:`app_id` masks it to the 6-bit application id. ``seq`` is ``None`` for non-transport frames.
    """

    min_id: int
    payload: bytes
    seq: int | None = None

    @property
    def is_transport(self) -> bool:
        return bool(self.min_id & TRANSPORT_BIT)

    @property
    def app_id(self) -> int:
        return self.min_id & ID_MASK

    @property
    def is_ack(self) -> bool:
        return self.min_id == ACK_ID

    @property
    def is_reset(self) -> bool:
        return self.min_id == RESET_ID


@dataclass
class MinStats:
    """Counters of one decoder. ``bytes_skipped`` counts every input byte not part of a good frame."""

    frames: int = 0
    crc_errors: int = 0
    bad_length: int = 0
    bad_eof: int = 0
    bad_stuffing: int = 0
    aborted: int = 0
    """Frames cut short by a new header (three 0xAA) before their end."""
    acks: int = 0
    resets: int = 0
    bytes_in: int = 0
    bytes_skipped: int = 0

    @property
    def dropped(self) -> int:
        """Frames started but not delivered."""
        return self.crc_errors + self.bad_length + self.bad_eof + self.bad_stuffing + self.aborted

    def as_dict(self) -> dict[str, int]:
        return {k: getattr(self, k) for k in (
            "frames", "crc_errors", "bad_length", "bad_eof", "bad_stuffing", "aborted", "acks",
            "resets", "bytes_in", "bytes_skipped")}


def _stuff(body: bytes) -> bytes:
    if _PAIR not in body:
        return body
    out = bytearray()
    run = 0
    for b in body:
        out.append(b)
        if b == HEADER_BYTE:
            run += 1
            if run == 2:
                out.append(STUFF_BYTE)
                run = 0
        else:
            run = 0
    return bytes(out)


def encode_frame(min_id: int, payload: bytes = b"", seq: int | None = None) -> bytes:
    """One frame ready for the wire. ``seq`` is required for transport ids (bit 7 set) and
    forbidden otherwise; raises ``ValueError`` on out-of-range arguments.
    """
    if not 0 <= min_id <= 0xFF:
        raise ValueError(f"min_id must be 0..255, got {min_id}")
    payload = bytes(payload)
    if len(payload) > MAX_PAYLOAD_B:
        raise ValueError(f"MIN payload is at most {MAX_PAYLOAD_B} bytes, got {len(payload)}")
    if min_id & TRANSPORT_BIT:
        if seq is None or not 0 <= seq <= 0xFF:
            raise ValueError(f"transport frame 0x{min_id:02X} needs a sequence byte 0..255, got {seq}")
        head = bytes((min_id, seq, len(payload)))
    else:
        if seq is not None:
            raise ValueError(f"frame 0x{min_id:02X} is not a transport frame (bit 7 clear): no seq")
        head = bytes((min_id, len(payload)))
    body = head + payload
    body += zlib.crc32(body).to_bytes(4, "big")
    return HEADER + _stuff(body) + b"\x55"


class MinDecoder:
    """Incremental MIN decoder: ``feed(data) -> list[MinFrame]``, any chunking, never raises.

    ``max_payload`` rejects longer frames early (counted as ``bad_length``). The pending buffer
    holds at most one partial frame, so never more than :data:`MAX_FRAME_WIRE_B` bytes.
    """

    def __init__(self, max_payload: int = MAX_PAYLOAD_B) -> None:
        if not 0 <= max_payload <= MAX_PAYLOAD_B:
            raise ValueError(f"max_payload must be 0..{MAX_PAYLOAD_B}, got {max_payload}")
        self.max_payload = max_payload
        self.stats = MinStats()
        self._buf = b""

    @property
    def pending(self) -> int:
        """Bytes held back waiting for the rest of a frame."""
        return len(self._buf)

    def reset(self) -> None:
        """Forget a partial frame (e.g. after the port was reopened); counted as skipped."""
        self.stats.bytes_skipped += len(self._buf)
        self._buf = b""

    def feed(self, data: bytes) -> list[MinFrame]:
        """Decode what ``data`` completes; returns the good frames in order."""
        if not isinstance(data, bytes):
            data = bytes(memoryview(data))  # bytearray / memoryview; anything else is a TypeError
        st = self.stats
        st.bytes_in += len(data)
        buf = self._buf + data if self._buf else data
        out: list[MinFrame] = []
        n = len(buf)
        pos = 0
        find = buf.find
        crc32 = zlib.crc32
        max_len = self.max_payload
        while True:
            h = find(HEADER, pos)
            if h < 0:
                # keep a trailing 0xAA or 0xAA 0xAA: it may be the start of the next header
                keep = 0
                if n - pos >= 1 and buf[n - 1] == HEADER_BYTE:
                    keep = 2 if n - pos >= 2 and buf[n - 2] == HEADER_BYTE else 1
                st.bytes_skipped += n - pos - keep
                self._buf = buf[n - keep:] if keep else b""
                return out
            st.bytes_skipped += h - pos
            s = h + 3
            if s < n and buf[s] == HEADER_BYTE:
                # A run of more than three 0xAA: either ID/control 0xAA (transport id 42: one or, with
                # seq 0xAA, two 0xAA after the header, the pair then stuffed) or junk before a header.
                # The first reading stands only if its CRC checks; otherwise the last three are the header.
                e = s
                while e < n and buf[e] == HEADER_BYTE:
                    e += 1
                if e >= n:
                    keep = max(h, n - 5)  # the run may go on, or be an 0xAA frame: hold its end
                    st.bytes_skipped += keep - h
                    h = keep
                    break
                # the body can begin with 0xAA 0xAA (then a stuff byte follows) or with one 0xAA
                cands = ([e - 2] if e - s >= 2 and buf[e] == STUFF_BYTE else []) + [e - 1]
                status = _BAD
                for c in cands:
                    status, frame, end = _parse_at(buf, c, max_len)
                    if status != _BAD:
                        break
                if status == _NEED:
                    # complete the other reading if it is a whole valid frame already; else wait
                    status, frame, end = _parse_at(buf, e, max_len)
                    if status != _OK:
                        st.bytes_skipped += c - 3 - h
                        h = c - 3
                        break
                    c = e
                if status == _OK:
                    st.bytes_skipped += c - 3 - h
                    self._deliver(out, frame.min_id, frame.payload, frame.seq)
                    pos = end
                    continue
                st.bytes_skipped += e - 3 - h
                h = e - 3
                s = e
            if s + 2 > n:
                break
            idc = buf[s]
            hl = 2 if idc & 0x80 else 1
            if s + hl >= n:
                break
            ln = buf[s + hl]
            e = s + hl + 1 + ln + 4  # index of EOF if nothing was stuffed
            if find(_PAIR, s, min(e, n)) >= 0:
                # stuffing (or a header) inside the body: careful path
                res = self._slow(buf, s, out)
                if res < 0:
                    break
                pos = res
                continue
            if ln > max_len:
                st.bad_length += 1
                pos = _before_aa_run(buf, s, s + hl + 1)  # a 0xAA length byte may open a header
                st.bytes_skipped += pos - h
                continue
            if e >= n:
                break
            if buf[e] != EOF_BYTE:
                st.bad_eof += 1
                st.bytes_skipped += 3
                pos = s
                continue
            if crc32(buf[s:e - 4]) != int.from_bytes(buf[e - 4:e], "big"):
                st.crc_errors += 1
                st.bytes_skipped += 3
                pos = s
                continue
            # delivery inlined: this line runs for every report of every receiver
            st.frames += 1
            if idc >= RESET_ID:
                if idc == ACK_ID:
                    st.acks += 1
                else:
                    st.resets += 1
            out.append(MinFrame(idc, buf[s + hl + 1:e - 4], buf[s + 1] if hl == 2 else None))
            pos = e + 1
        # incomplete frame from h: hold it; its size is bounded by its length byte
        self._buf = buf[h:]
        return out

    def _deliver(self, out: list[MinFrame], idc: int, payload: bytes, seq: int | None) -> None:
        st = self.stats
        st.frames += 1
        if idc == ACK_ID:
            st.acks += 1
        elif idc == RESET_ID:
            st.resets += 1
        out.append(MinFrame(idc, payload, seq))

    def _slow(self, buf: bytes, s: int, out: list[MinFrame]) -> int:
        """Unstuff the body starting at ``s`` byte by byte. Returns the index to continue scanning
        from, or -1 when more data is needed (nothing consumed).
        """
        st = self.stats
        n = len(buf)
        body = bytearray()
        need = -1  # unstuffed body length once the length byte is known
        run = 0
        i = s
        while True:
            if i >= n:
                return -1
            b = buf[i]
            i += 1
            if run == 2:
                run = 0
                if b == STUFF_BYTE:
                    continue
                if b == HEADER_BYTE:
                    # the pair plus this byte form a new header: this frame ends here
                    st.aborted += 1
                    st.bytes_skipped += 3 + (i - s) - 3
                    return i - 3
                st.bad_stuffing += 1
                st.bytes_skipped += 3 + (i - s) - 1
                return i - 1
            run = run + 1 if b == HEADER_BYTE else 0
            body.append(b)
            if need < 0:
                hl = 2 if body[0] & 0x80 else 1
                if len(body) == hl + 1:
                    ln = body[hl]
                    if ln > self.max_payload:
                        st.bad_length += 1
                        j = _before_aa_run(buf, s, i)
                        st.bytes_skipped += 3 + (j - s)
                        return j
                    need = hl + 1 + ln + 4
            elif len(body) == need:
                break
        # EOF: unstuffed; but a stuff byte may follow a CRC ending in 0xAA 0xAA
        if run == 2:
            if i >= n:
                return -1
            if buf[i] == STUFF_BYTE:
                i += 1
            elif buf[i] == HEADER_BYTE:
                st.aborted += 1
                st.bytes_skipped += 3 + (i - s) - 2
                return i - 2
            else:
                st.bad_stuffing += 1
                st.bytes_skipped += 3 + (i - s)
                return i
        if i >= n:
            return -1
        if buf[i] != EOF_BYTE:
            st.bad_eof += 1
            j = _before_aa_run(buf, s, i)  # a cut-off frame's last 0xAA may open the next header
            st.bytes_skipped += 3 + (j - s)
            return j
        raw = bytes(body)
        if zlib.crc32(raw[:-4]) != int.from_bytes(raw[-4:], "big"):
            st.crc_errors += 1
            st.bytes_skipped += 3 + (i - s) + 1
            return i + 1
        hl = 2 if raw[0] & 0x80 else 1
        self._deliver(out, raw[0], raw[hl + 1:-4], raw[1] if hl == 2 else None)
        return i + 1


_OK, _NEED, _BAD = range(3)


def _parse_at(buf: bytes, s: int, max_len: int) -> tuple[int, MinFrame | None, int]:
    """Unstuff and check one frame whose body starts at ``s``, changing nothing: ``(_OK, frame, index
    after its EOF)``, ``(_NEED, None, 0)`` when ``buf`` ends first, ``(_BAD, None, 0)`` otherwise."""
    n = len(buf)
    body = bytearray()
    need = -1
    run = 0
    i = s
    while True:
        if i >= n:
            return _NEED, None, 0
        b = buf[i]
        i += 1
        if run == 2:
            run = 0
            if b == STUFF_BYTE:
                continue
            return _BAD, None, 0
        run = run + 1 if b == HEADER_BYTE else 0
        body.append(b)
        if need < 0:
            hl = 2 if body[0] & 0x80 else 1
            if len(body) == hl + 1:
                if body[hl] > max_len:
                    return _BAD, None, 0
                need = hl + 1 + body[hl] + 4
        elif len(body) == need:
            break
    if run == 2:
        if i >= n:
            return _NEED, None, 0
        if buf[i] != STUFF_BYTE:
            return _BAD, None, 0
        i += 1
    if i >= n:
        return _NEED, None, 0
    if buf[i] != EOF_BYTE:
        return _BAD, None, 0
    raw = bytes(body)
    if zlib.crc32(raw[:-4]) != int.from_bytes(raw[-4:], "big"):
        return _BAD, None, 0
    hl = 2 if raw[0] & 0x80 else 1
    return _OK, MinFrame(raw[0], raw[hl + 1:-4], raw[1] if hl == 2 else None), i + 1


def _before_aa_run(buf: bytes, s: int, i: int) -> int:
    """Start of the run of 0xAA ending just before ``i`` (not before ``s``)."""
    while i > s and buf[i - 1] == HEADER_BYTE:
        i -= 1
    return i


_SEARCH, _ID, _SEQ, _LEN, _PAYLOAD, _CRC, _EOF = range(7)


class ReferenceMinDecoder:
    """The obvious per-byte state machine for the same framing rules as :class:`MinDecoder`.

    Slow (a Python branch per byte); it is the reference the fast decoder is tested against and the
    baseline of ``xrloc bench wire``. Counts ``frames``, ``crc_errors``, ``bad_length``, ``bad_eof``,
    ``bad_stuffing`` and ``aborted`` in :attr:`stats` like the fast decoder.
    """

    def __init__(self, max_payload: int = MAX_PAYLOAD_B) -> None:
        self.max_payload = max_payload
        self.stats = MinStats()
        self._state = _SEARCH
        self._run = 0
        self._id = 0
        self._seq: int | None = None
        self._len = 0
        self._body = bytearray()
        self._crc = bytearray()

    def feed(self, data: bytes) -> list[MinFrame]:
        out: list[MinFrame] = []
        self.stats.bytes_in += len(data)
        for b in bytes(data):
            self._byte(b, out)
        return out

    def _byte(self, b: int, out: list[MinFrame]) -> None:
        st = self.stats
        state = self._state
        if self._run == 2:
            self._run = 0
            if b == HEADER_BYTE:
                if state not in (_SEARCH, _ID):
                    st.aborted += 1
                self._state = _ID
                return
            if b == STUFF_BYTE:
                return
            if state not in (_SEARCH, _ID):
                st.bad_stuffing += 1
            self._state = _SEARCH
            return
        self._run = self._run + 1 if b == HEADER_BYTE else 0
        if state == _SEARCH:
            return
        if state == _ID:
            if b == HEADER_BYTE:  # a longer 0xAA run: still the header
                self._run = 0
                return
            self._id = b
            self._seq = None
            self._body = bytearray((b,))
            self._crc = bytearray()
            self._state = _SEQ if b & TRANSPORT_BIT else _LEN
        elif state == _SEQ:
            self._seq = b
            self._body.append(b)
            self._state = _LEN
        elif state == _LEN:
            self._len = b
            self._body.append(b)
            if b > self.max_payload:
                st.bad_length += 1
                self._state = _SEARCH
            else:
                self._state = _PAYLOAD if b else _CRC
        elif state == _PAYLOAD:
            self._body.append(b)
            if len(self._body) == self._len + (3 if self._seq is not None else 2):
                self._state = _CRC
        elif state == _CRC:
            self._crc.append(b)
            if len(self._crc) == 4:
                self._state = _EOF
        else:  # _EOF
            self._state = _SEARCH
            if b != EOF_BYTE:
                st.bad_eof += 1
            elif zlib.crc32(self._body) != int.from_bytes(self._crc, "big"):
                st.crc_errors += 1
            else:
                st.frames += 1
                if self._id == ACK_ID:
                    st.acks += 1
                elif self._id == RESET_ID:
                    st.resets += 1
                hl = 2 if self._seq is not None else 1
                out.append(MinFrame(self._id, bytes(self._body[hl + 1:]), self._seq))
