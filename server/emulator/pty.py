"""A pseudo-terminal that plays one serial device, written and read with asyncio on its master side.

The slave side (``/dev/pts/N``, plus a stable symlink in the run directory) is what the daemon opens,
exactly like a USB CDC port. The emulator never blocks on it: the master is non-blocking, bytes the
kernel does not take yet wait in a bounded buffer flushed by ``loop.add_writer``; when that overflows
(nobody reads), the queued bytes are discarded and counted (a reader that stops reading must not stall
the emulator, nor get seconds-old reports when it comes back).

We keep our own slave descriptor open so the terminal survives the reader closing and reopening it
(a daemon restart), and so the master never reads EIO between readers.
"""

from __future__ import annotations

import asyncio
import errno
import logging
import os
import termios
import tty
from dataclasses import dataclass
from typing import Callable

from xrloc_core.errors import XrlocError

log = logging.getLogger(__name__)

OUT_BUFFER_MAX_B = 64 * 1024
"""Bytes held for a slow reader: about 3 s of one receiver's compact reports (23 B) at 1000 blinks/s."""

READ_CHUNK_B = 4096


@dataclass
class PortCounters:
    bytes_written: int = 0
    frames_written: int = 0
    frames_dropped: int = 0
    bytes_read: int = 0
    reopened: int = 0
    flushes: int = 0


class PtyPort:
    """One emulated serial device. ``name`` names the symlink ``<run_dir>/<name>``; ``data_received``
    (optional) gets the bytes the reader writes to the device (the gateway's host commands)."""

    def __init__(self, name: str, run_dir: str, *, data_received: Callable[[bytes], None] | None = None) -> None:
        self.name = name
        self.link = os.path.join(run_dir, name)
        self.data_received = data_received
        self.counters = PortCounters()
        self.master: int | None = None
        self.slave: int | None = None
        self.path: str | None = None
        self._out = bytearray()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._writing = False

    @property
    def is_open(self) -> bool:
        return self.master is not None

    def open(self, loop: asyncio.AbstractEventLoop) -> str:
        """Create the terminal in raw mode and point the symlink at it; returns the slave path."""
        if os.path.lexists(self.link) and not os.path.islink(self.link):
            # only a symlink is ever replaced here: a file of that name in the run directory is someone's
            raise XrlocError(f"{self.link} exists and is not a symlink: the emulator replaces only its own "
                             f"links; choose another run directory (--dir)")
        self._loop = loop
        master, slave = os.openpty()
        tty.setraw(slave)  # no echo, no line editing, no CR/LF translation: a byte pipe like USB CDC
        os.set_blocking(master, False)
        self.master, self.slave = master, slave
        self.path = os.ttyname(slave)
        tmp = f"{self.link}.tmp{os.getpid()}"
        if os.path.lexists(tmp):
            os.unlink(tmp)
        os.symlink(self.path, tmp)
        os.replace(tmp, self.link)  # atomic: a reader never sees the link missing while we reopen
        loop.add_reader(master, self._readable)
        return self.path

    def close(self, *, unlink: bool = True) -> None:
        """Close the terminal (the device vanishes: its reader gets EOF/EIO); idempotent."""
        if self.master is None:
            return
        loop = self._loop
        if loop is not None and not loop.is_closed():
            loop.remove_reader(self.master)
            if self._writing:
                loop.remove_writer(self.master)
        self._writing = False
        self._out.clear()
        for fd in (self.master, self.slave):
            try:
                os.close(fd)
            except OSError:
                pass
        self.master = self.slave = None
        if unlink and os.path.islink(self.link):
            os.unlink(self.link)

    def reopen(self) -> str:
        """The device returns (a new /dev/pts/N; the symlink follows)."""
        self.close(unlink=False)
        self.counters.reopened += 1
        return self.open(self._loop)

    def write_frame(self, data: bytes) -> bool:
        """Queue one whole frame; False (and counted) if the port is closed or the reader is too slow."""
        return self.write_frames([data]) == 1

    def write_frames(self, frames: list[bytes]) -> int:
        """Queue whole frames with one write; returns how many were taken (the rest are counted dropped)."""
        if self.master is None:
            self.counters.frames_dropped += len(frames)
            return 0
        data = b"".join(frames)
        if len(self._out) + len(data) > OUT_BUFFER_MAX_B:
            # Nobody has read for seconds (no reader, or a stuck one): discard what is queued, in the
            # kernel too, so that whoever opens the device next gets fresh reports, not stale ones,
            # as with a USB CDC device whose host port is closed.
            self.counters.frames_dropped += len(frames)
            self.counters.flushes += 1
            self._out.clear()
            try:
                termios.tcflush(self.slave, termios.TCIFLUSH)
            except termios.error:
                pass
            return 0
        self._out += data
        self.counters.frames_written += len(frames)
        if not self._writing:
            self._flush()
        return len(frames)

    def _flush(self) -> None:
        if self.master is None:
            return
        while self._out:
            try:
                n = os.write(self.master, self._out)
            except BlockingIOError:
                break
            except OSError as exc:
                if exc.errno in (errno.EIO, errno.EBADF):
                    self._out.clear()
                    return
                raise
            self.counters.bytes_written += n
            del self._out[:n]
        if self._out and not self._writing:
            self._loop.add_writer(self.master, self._flush)
            self._writing = True
        elif not self._out and self._writing:
            self._loop.remove_writer(self.master)
            self._writing = False

    def _readable(self) -> None:
        try:
            data = os.read(self.master, READ_CHUNK_B)
        except BlockingIOError:
            return
        except OSError as exc:
            if exc.errno == errno.EIO:  # no reader at the moment; nothing to read
                return
            raise
        self.counters.bytes_read += len(data)
        if data and self.data_received is not None:
            try:
                self.data_received(data)
            except Exception:  # a handler bug must not take the port down with it
                log.exception("%s: handler failed on %d bytes", self.name, len(data))
