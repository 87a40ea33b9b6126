"""T-MIN, the transport layer of MIN: in-order delivery with retransmission over a lossy serial line.

Sans I/O. :class:`Transport` is one end of a link (one per port *session*, never shared): feed it
every decoded :class:`~xrloc_core.wire.min.MinFrame` with :meth:`Transport.received` and call
:meth:`Transport.tick` when :meth:`Transport.next_deadline` comes; both return the wire frames to
write. Nothing here reads a clock: ``now`` is passed in (seconds, any monotonic origin).

The rules are those of the MIN reference implementation (``target/min.c``, the MCU side, and
``host/min.py``, ``MINTransport``), so either end interoperates with it::

    transport frame   ID/control = 0x80 | app id, seq, length, payload (seq counts mod 256)
    ACK               ID/control 0xFF, seq = rn (next sequence wanted), payload [rn]
    NACK              ID/control 0xFF, seq = rn, payload [x], x != rn: "I hold frame x; resend rn .. x-1"
    RESET             ID/control 0xFE, seq 0, no payload: both ends clear their transport state

Receiving (``rn``, the next sequence wanted): a frame with ``seq == rn`` is delivered, ``rn`` moves
on, frames stashed earlier that now join up are delivered after it, and an ACK goes back (a NACK
instead when stashed frames still wait for a gap). A frame up to ``rx_window - 1`` ahead of ``rn`` is
stashed and, once per gap, NACKed. Anything else is a duplicate (behind ``rn``, e.g. a retransmission
whose ACK was lost; answered by an ACK at once) or out of the window (counted and dropped; after
``resync_after`` of them in a row the end sends a RESET, the only way out of a lost sequence). While
the peer is active (a transport frame within ``idle_timeout_s``) the last ACK is repeated every
``ack_period_s``.

Sending (``sn_min`` .. ``sn_max``, the window): :meth:`Transport.send` queues a frame in a FIFO of
``fifo_frames`` frames and ``fifo_bytes`` payload bytes and refuses it (counted) when either is full;
at most ``window`` frames are unacknowledged at once; a frame unacknowledged for ``retransmit_s`` is
sent again while the peer is connected (anything heard within ``idle_timeout_s``); a NACK resends the
range it names at once. An ACK more than the window ahead is spurious (an old session's) and ignored.

Defaults are the reference's: window 16 (the MCU's FIFO of 16 frames and 1024 payload bytes), ACK
repeat 25 ms, retransmission 50 ms, idle time-out 1 s. ``stash=False`` gives the MCU's receiver,
which keeps no early frames and sends no NACKs.

Two host-side options go beyond the reference, both within its rules (every ACK is cumulative, and
the reference MCU answers any NACK by resending the range it names):

* ``nack_repeat_s``: while a gap stays open, the NACK is repeated this often (on the next early
  frame, or at :meth:`Transport.tick`). The reference NACKs a gap once; if that retransmission is
  lost too, the sender's window fills behind the gap and new frames are refused until its 50 ms
  time-out - at 1000 reports/s, 35 reports lost per port. One repeat after a round trip closes most
  such gaps while the window still has room.
* ``ack_every`` / ``ack_delay_s``: in-order frames are ACKed every ``ack_every`` frames or
  ``ack_delay_s`` after the first one not yet ACKed, whichever comes first (a *delayed ACK*, as TCP
  has). The sender's window of 16 frames lasts 16 ms at 1000 reports/s; an ACK every 4 frames or
  3 ms keeps it nearly empty at a quarter of the writes.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, fields

from .min import ACK_ID, ID_MASK, MAX_PAYLOAD_B, RESET_ID, TRANSPORT_BIT, MinFrame, encode_frame

WINDOW = 16
"""Unacknowledged frames at most: the reference MCU's FIFO holds 16 frames (TRANSPORT_MAX_WINDOW_SIZE)."""
FIFO_BYTES = 1024
"""Payload bytes the reference MCU's FIFO holds (2^10): 78 compact reports, but only 5 full ones."""
ACK_PERIOD_S = 0.025
"""The reference repeats its ACK every 25 ms while the peer is active: a lost ACK costs 25 ms."""
RETRANSMIT_S = 0.050
"""The reference resends a frame after 50 ms without an ACK: a window at full rate plus an ACK's trip."""
IDLE_TIMEOUT_S = 1.0
"""The reference MCU stops retransmitting (and ACKing) once it has heard nothing for 1 s."""
RESYNC_AFTER = 8
"""Out-of-window frames in a row before a RESET: the sender restarted (or our RESET was lost) with a
sequence we cannot join; 8 is half a window, never reached by reordering inside the window."""
KEEPALIVE_S = 0.5
"""While the peer is idle, a host end repeats its ACK this often, unless the peer has shown that it
speaks plain MIN only (plain frames and no transport frame in this session). The reference does not, and deadlocks after an outage longer than its 1 s idle time-out:
its MCU stops retransmitting a full window because it hears nothing, and the host stops ACKing
because it receives nothing. One 11-byte ACK every half second ends that."""
RESYNC_HOLDOFF_S = 0.1
"""Least time between two resynchronising RESETs: the peer needs a moment to act on one."""
NACK_REPEAT_S = 0.003
"""A host end's NACK repeat while a gap stays open (``nack_repeat_s``): three USB frames of 1 ms, a
round trip of the NACK and its retransmission. Repeating sooner only costs a duplicate; later lets
the window fill (1 % of bytes corrupted at 1000 reports/s: 4 ms loses ~1.2 % to a full window in
the link model of the tests, 3 ms ~0.5 %, the reference's single NACK ~40 %)."""
ACK_EVERY = 4
ACK_DELAY_S = 0.003
"""A host end's delayed ACK: every 4 in-order frames, or 3 ms after the first one not yet ACKed.
The sender's 16-frame window then never holds more than about 4 frames plus a round trip."""

_SEQ = 0xFF


def encode_ack(rn: int) -> bytes:
    """An ACK: everything before ``rn`` (0..255) was received."""
    return encode_frame(ACK_ID, bytes((rn & _SEQ,)), seq=rn & _SEQ)


def encode_nack(rn: int, early: int) -> bytes:
    """A NACK: everything before ``rn`` was received and frame ``early`` is held; resend rn .. early-1."""
    return encode_frame(ACK_ID, bytes((early & _SEQ,)), seq=rn & _SEQ)


def encode_reset() -> bytes:
    """A RESET (ID/control 0xFE, seq 0, no payload), as the reference sends it."""
    return encode_frame(RESET_ID, b"", seq=0)


RESET_FRAME = encode_reset()


@dataclass
class TransportStats:
    """Counters of one :class:`Transport` (one port session). All are totals since :meth:`Transport.open`
    or construction; ``as_dict`` gives them for /v1/status and /metrics."""

    delivered: int = 0
    """Transport frames handed to the application, in order, each once."""
    plain: int = 0
    """Non-transport frames passed through."""
    stashed: int = 0
    """Frames received early and held for a gap (each counted once, also if delivered later)."""
    duplicates: int = 0
    """Frames behind the next sequence wanted (already delivered): dropped, answered by an ACK."""
    out_of_window: int = 0
    """Frames neither delivered, stashed nor duplicates: stale sequence, dropped."""
    acks_sent: int = 0
    nacks_sent: int = 0
    resets_sent: int = 0
    resets_received: int = 0
    resyncs: int = 0
    """RESETs sent because the peer's sequence could not be joined."""
    queued: int = 0
    refused: int = 0
    """Frames :meth:`Transport.send` refused because the FIFO (frames or bytes) was full."""
    sent: int = 0
    """New transport frames put on the wire."""
    retransmitted: int = 0
    """Frames sent again: time-outs and NACKed ranges."""
    acked: int = 0
    """Own frames acknowledged by the peer."""
    spurious_acks: int = 0
    """ACKs naming a sequence beyond the window (an old session's), ignored."""

    def as_dict(self) -> dict[str, int]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


@dataclass(eq=False)
class _Out:
    min_id: int
    payload: bytes
    seq: int = 0
    last_sent: float = 0.0


class Transport:
    """One end of a T-MIN link; see the module docstring for the rules. Pure: no clock, no I/O.

    ``received(frame, now) -> (deliveries, frames_to_send)``: deliveries are the application frames
    in order (transport frames once each, plain frames as they come); ACK and RESET frames are
    consumed. ``tick(now) -> frames_to_send``: retransmissions, new frames and repeated ACKs that are
    due. ``send(min_id, payload, now) -> bool`` queues a transport frame. ``open(now)`` starts a
    session and returns the RESET to write first.
    """

    def __init__(self, *, window: int = WINDOW, rx_window: int = WINDOW, fifo_frames: int = WINDOW,
                 fifo_bytes: int = FIFO_BYTES, ack_period_s: float = ACK_PERIOD_S,
                 retransmit_s: float = RETRANSMIT_S, idle_timeout_s: float = IDLE_TIMEOUT_S,
                 stash: bool = True, resync_after: int = RESYNC_AFTER,
                 keepalive_s: float | None = KEEPALIVE_S, nack_repeat_s: float | None = None,
                 ack_every: int = 1, ack_delay_s: float = 0.0) -> None:
        if not 1 <= window <= 127 or not 1 <= rx_window <= 127:
            raise ValueError("window and rx_window must be 1..127 (sequence numbers are 8 bits)")
        if fifo_frames < window:
            raise ValueError("fifo_frames must be at least the window")
        if min(ack_period_s, retransmit_s, idle_timeout_s) <= 0:
            raise ValueError("ack_period_s, retransmit_s and idle_timeout_s must be positive")
        if nack_repeat_s is not None and nack_repeat_s <= 0:
            raise ValueError("nack_repeat_s must be positive (or None: NACK a gap once)")
        if ack_every < 1 or ack_delay_s < 0 or (ack_every > 1 and ack_delay_s <= 0):
            raise ValueError("ack_every must be >= 1 and ack_delay_s >= 0 (positive when ack_every > 1)")
        self.window = window
        self.rx_window = rx_window
        self.fifo_frames = fifo_frames
        self.fifo_bytes = fifo_bytes
        self.ack_period_s = ack_period_s
        self.retransmit_s = retransmit_s
        self.idle_timeout_s = idle_timeout_s
        self.stash = stash
        self.resync_after = resync_after
        self.keepalive_s = keepalive_s if stash else None
        self.nack_repeat_s = nack_repeat_s if stash else None
        self.ack_every = ack_every
        self.ack_delay_s = ack_delay_s
        self.stats = TransportStats()
        self.dropped: str | None = None
        """Why the last frame given to :meth:`received` was dropped (``"duplicate"``,
        ``"out_of_window"``), else ``None``."""
        self._reset_state(0.0)

    # -- state ----------------------------------------------------------------------------------

    def _reset_state(self, now: float) -> None:
        self.rn = 0
        """Next sequence number wanted from the peer."""
        self._stash: dict[int, MinFrame] = {}
        self._nack_outstanding: int | None = None
        self._last_nack = -float("inf")
        self._pending_acks = 0            # in-order frames delivered and not yet ACKed
        self._ack_due: float | None = None
        self._last_ack = now
        self._last_heard = now           # anything at all: the peer is connected
        self._last_frame = -float("inf")  # a transport frame: the peer is active
        self._stale_run = 0
        self._last_resync = -float("inf")
        self._plain_seen = False
        self.sn_min = 0
        self.sn_max = 0
        self._fifo: deque[_Out] = deque()
        self._fifo_bytes_used = 0

    @property
    def unacked(self) -> int:
        """Own frames sent and not yet acknowledged."""
        return (self.sn_max - self.sn_min) & _SEQ

    @property
    def queued(self) -> int:
        """Own frames held (unacknowledged ones and those not sent yet)."""
        return len(self._fifo)

    @property
    def stashed(self) -> int:
        """Early frames held for a gap."""
        return len(self._stash)

    def open(self, now: float) -> list[bytes]:
        """A new session (the port was (re)opened): clear everything and return the RESET to write,
        so that the peer's sequence starts at 0 like ours."""
        self._reset_state(now)
        self.stats.resets_sent += 1
        return [RESET_FRAME]

    def reset(self, now: float) -> list[bytes]:
        """Drop both directions' state and tell the peer (the reference's ``transport_reset``)."""
        return self.open(now)

    # -- receiving ------------------------------------------------------------------------------

    def received(self, frame: MinFrame, now: float) -> tuple[list[MinFrame], list[bytes]]:
        """One decoded frame at time ``now`` (s). Returns (application frames in order, frames to write).

        Works for every frame a :class:`~xrloc_core.wire.min.MinDecoder` yields: plain frames come
        straight back, ACK and RESET frames are consumed, transport frames come back in order."""
        self._last_heard = now
        self.dropped = None
        idc = frame.min_id
        if not idc & TRANSPORT_BIT:
            self.stats.plain += 1
            self._plain_seen = True
            return [frame], []
        if idc == ACK_ID:
            return [], self._ack_received(frame, now)
        if idc == RESET_ID:
            self.stats.resets_received += 1
            self._reset_state(now)
            return [], []
        return self._data_received(frame, now)

    def plain_received(self, n: int, now: float) -> None:
        """``n`` plain frames arrived (a caller that passes plain frames by itself, on its fast path,
        reports them here: they count, and show the peer speaks plain MIN)."""
        if n:
            self.stats.plain += n
            self._plain_seen = True
            self._last_heard = now

    def _data_received(self, frame: MinFrame, now: float) -> tuple[list[MinFrame], list[bytes]]:
        st = self.stats
        self._last_frame = now
        seq = frame.seq if frame.seq is not None else 0
        ahead = (seq - self.rn) & _SEQ
        if ahead == 0:
            self._stale_run = 0
            out = [frame]
            self.rn = (self.rn + 1) & _SEQ
            while self.rn in self._stash:
                out.append(self._stash.pop(self.rn))
                self.rn = (self.rn + 1) & _SEQ
                if self.rn == self._nack_outstanding:
                    self._nack_outstanding = None
            if self._nack_outstanding is not None and ((self._nack_outstanding - self.rn) & _SEQ) >= self.rx_window:
                self._nack_outstanding = None  # passed by: the gap it asked for is closed
            st.delivered += len(out)
            send: list[bytes]
            if self._stash and self._nack_outstanding is None:
                early = self._earliest_stashed()
                if (early - self.rn) & _SEQ < self.rx_window:
                    self._nack_outstanding = early
                    send = [self._nack(early, now)]
                else:  # stale leftovers (cannot happen with in-window stashing; kept bounded anyway)
                    self._stash.clear()
                    send = [self._ack(now)]
            elif self._stash and self._nack_due(now):
                send = [self._nack(self._earliest_stashed(), now)]
            else:
                self._pending_acks += len(out)
                # a closed gap is ACKed at once: the sender's window has been stuck behind it
                if self._pending_acks >= self.ack_every or len(out) > 1:
                    send = [self._ack(now)]
                else:
                    if self._ack_due is None:
                        self._ack_due = now + self.ack_delay_s
                    send = []
            return out, send
        if self.stash and ahead < self.rx_window:
            self._stale_run = 0
            if seq not in self._stash:
                st.stashed += 1
            self._stash[seq] = frame
            if self._nack_outstanding is None:
                self._nack_outstanding = seq
                return [], [self._nack(seq, now)]
            if self._nack_due(now):
                return [], [self._nack(self._earliest_stashed(), now)]
            return [], []
        behind = (self.rn - seq) & _SEQ
        if 0 < behind <= self.rx_window:
            # Already delivered: our ACK was lost and the peer resent it. Tell it at once.
            st.duplicates += 1
            self.dropped = "duplicate"
            self._stale_run = 0
            return [], ([self._ack(now)] if self.stash else [])
        st.out_of_window += 1
        self.dropped = "out_of_window"
        self._stale_run += 1
        if (self.stash and self._stale_run >= self.resync_after
                and now - self._last_resync >= RESYNC_HOLDOFF_S):
            st.resyncs += 1
            out_frames = self.open(now)
            self._last_resync = now
            return [], out_frames
        return [], []

    def _earliest_stashed(self) -> int:
        return min(self._stash, key=lambda s: (s - self.rn) & _SEQ)

    def _nack_due(self, now: float) -> bool:
        """A gap is still open and its NACK is to be repeated now (``nack_repeat_s``)."""
        return self.nack_repeat_s is not None and now - self._last_nack >= self.nack_repeat_s

    def _ack(self, now: float) -> bytes:
        self.stats.acks_sent += 1
        self._last_ack = now
        self._pending_acks = 0
        self._ack_due = None
        return encode_ack(self.rn)

    def _nack(self, early: int, now: float) -> bytes:
        self.stats.nacks_sent += 1
        self._last_ack = self._last_nack = now
        self._pending_acks = 0  # a NACK acknowledges everything before rn too
        self._ack_due = None
        return encode_nack(self.rn, early)

    def _ack_received(self, frame: MinFrame, now: float) -> list[bytes]:
        seq = frame.seq if frame.seq is not None else 0
        n_acked = (seq - self.sn_min) & _SEQ
        in_window = self.unacked
        if n_acked > in_window:
            self.stats.spurious_acks += 1
            return []
        for _ in range(n_acked):
            f = self._fifo.popleft()
            self._fifo_bytes_used -= len(f.payload)
        self.sn_min = seq
        self.stats.acked += n_acked
        to = frame.payload[0] if frame.payload else seq
        n_nacked = min((to - seq) & _SEQ, self.unacked)
        out = []
        for i in range(n_nacked):
            out.append(self._put(self._fifo[i], now))
        self.stats.retransmitted += n_nacked
        return out

    # -- sending --------------------------------------------------------------------------------

    def send(self, min_id: int, payload: bytes) -> bool:
        """Queue a transport frame (application id 0..63); False (counted in ``refused``) when the FIFO
        is full. It goes on the wire at the next :meth:`tick`."""
        if not 0 <= min_id <= ID_MASK:
            raise ValueError(f"transport application id must be 0..63, got {min_id}")
        payload = bytes(payload)
        if len(payload) > MAX_PAYLOAD_B:
            raise ValueError(f"MIN payload is at most {MAX_PAYLOAD_B} bytes, got {len(payload)}")
        if len(self._fifo) >= self.fifo_frames or self._fifo_bytes_used + len(payload) > self.fifo_bytes:
            self.stats.refused += 1
            return False
        self._fifo.append(_Out(min_id, payload))
        self._fifo_bytes_used += len(payload)
        self.stats.queued += 1
        return True

    def can_send(self, n_bytes: int) -> bool:
        """Whether :meth:`send` would take a payload of ``n_bytes`` now."""
        return len(self._fifo) < self.fifo_frames and self._fifo_bytes_used + n_bytes <= self.fifo_bytes

    def _put(self, f: _Out, now: float) -> bytes:
        f.last_sent = now
        return encode_frame(TRANSPORT_BIT | f.min_id, f.payload, seq=f.seq)

    def tick(self, now: float) -> list[bytes]:
        """Frames due at ``now``: new frames the window admits, retransmissions, a repeated ACK."""
        out: list[bytes] = []
        while self.unacked < self.window and len(self._fifo) > self.unacked:
            f = self._fifo[self.unacked]
            f.seq = self.sn_max
            self.sn_max = (self.sn_max + 1) & _SEQ
            out.append(self._put(f, now))
            self.stats.sent += 1
        if self.unacked and now - self._last_heard < self.idle_timeout_s:
            due = [f for f in list(self._fifo)[:self.unacked] if now - f.last_sent >= self.retransmit_s]
            due.sort(key=lambda f: f.last_sent)
            for f in due:
                out.append(self._put(f, now))
            self.stats.retransmitted += len(due)
        since_ack = now - self._last_ack
        if self._stash and self._nack_due(now):
            out.append(self._nack(self._earliest_stashed(), now))
        elif self._ack_due is not None and now >= self._ack_due:
            out.append(self._ack(now))
        elif since_ack > self.ack_period_s and now - self._last_frame < self.idle_timeout_s:
            out.append(self._ack(now))
        elif self._keepalive() and since_ack > self.keepalive_s:
            out.append(self._ack(now))
        return out

    def _keepalive(self) -> bool:
        return self.keepalive_s is not None and (self._last_frame > -float("inf") or not self._plain_seen)

    def next_deadline(self) -> float | None:
        """The earliest time at which :meth:`tick` has something to do (a time already past, ``-inf``
        included, means at once), or ``None``: only new input or :meth:`send` can start anything."""
        cands = []
        if len(self._fifo) > self.unacked and self.unacked < self.window:
            return -float("inf")  # frames waiting for the window: at once
        if self.unacked:
            oldest = min(f.last_sent for f in list(self._fifo)[:self.unacked])
            t = oldest + self.retransmit_s
            if t < self._last_heard + self.idle_timeout_s:
                cands.append(t)
        if self._ack_due is not None:
            cands.append(self._ack_due)
        if self._stash and self.nack_repeat_s is not None:
            cands.append(self._last_nack + self.nack_repeat_s)
        if self._last_frame + self.idle_timeout_s > self._last_ack + self.ack_period_s:
            cands.append(self._last_ack + self.ack_period_s + 1e-9)
        elif self._keepalive():
            cands.append(self._last_ack + self.keepalive_s + 1e-9)
        return min(cands) if cands else None
