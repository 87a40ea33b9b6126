"""Writing output files without harming the host: the one way xrloc writes a file.

A regular file (or a path that does not exist yet) is replaced atomically: the text goes to a
temporary file beside it, is flushed and fsynced, and is renamed over the target, so a reader sees
the old content or the new, never half of either, and a crash leaves the old file intact. Anything
else is written in place, as a shell redirection would: renaming a temporary file onto a character
device (``/dev/null``), a FIFO or a terminal would replace the special file itself with a regular
file, and as root that breaks the machine for every other program. A symlink is followed: its
target is replaced (atomically, if it is a regular file) and the link stays. ``-`` is standard
output.

The replaced file keeps its permission bits (and, where the writer may set them, its owner); a new
file gets the usual ``0o666 & ~umask``. A file with several hard links gets a new inode under the
written name only, as with any atomic replace.
"""

from __future__ import annotations

import contextlib
import os
import stat
import sys
import tempfile
from typing import IO, Iterator


@contextlib.contextmanager
def open_output(path: str | os.PathLike[str], *, encoding: str = "utf-8",
                newline: str | None = None, binary: bool = False) -> Iterator[IO]:
    """A text file (``binary``: a byte file) to write ``path`` through (see the module docstring for
    what happens where).

    The new content becomes visible when the block ends without an exception; an exception leaves
    a regular target untouched (a special file has had whatever was written so far). Raises
    :class:`OSError` (``IsADirectoryError``, ``PermissionError``, ...) as :func:`open` would.
    """
    if os.fspath(path) == "-":
        out = sys.stdout.buffer if binary else sys.stdout
        yield out
        out.flush()
        return
    kw = {} if binary else {"encoding": encoding, "newline": newline}
    mode = "wb" if binary else "w"
    target = os.path.realpath(path)  # a symlink's target is what gets written (or replaced)
    try:
        st: os.stat_result | None = os.stat(target)
    except FileNotFoundError:
        st = None
    if st is not None and not stat.S_ISREG(st.st_mode):
        # a device, FIFO, terminal or socket: never renamed over, written as it is
        with open(target, mode, **kw) as fh:
            yield fh
        return
    folder = os.path.dirname(target)
    fd, tmp = tempfile.mkstemp(prefix=f".{os.path.basename(target)}.", suffix=".tmp", dir=folder)
    try:
        _take_mode(fd, st)
        with os.fdopen(fd, mode, **kw) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    _sync_dir(folder)


def write_text(path: str | os.PathLike[str], text: str, *, encoding: str = "utf-8",
               newline: str | None = None) -> None:
    """Write ``text`` to ``path`` through :func:`open_output`."""
    with open_output(path, encoding=encoding, newline=newline) as fh:
        fh.write(text)


def write_bytes(path: str | os.PathLike[str], data: bytes) -> None:
    """Write ``data`` to ``path`` through :func:`open_output` (an image, an archive)."""
    with open_output(path, binary=True) as fh:
        fh.write(data)


def _take_mode(fd: int, old: os.stat_result | None) -> None:
    """Give the temporary file (0600 from mkstemp) the mode of the file it replaces, or the mode
    :func:`open` would give a new one."""
    if old is None:
        umask = os.umask(0)
        os.umask(umask)
        os.fchmod(fd, 0o666 & ~umask)
        return
    os.fchmod(fd, stat.S_IMODE(old.st_mode))
    if (old.st_uid, old.st_gid) != (os.geteuid(), os.getegid()):
        with contextlib.suppress(PermissionError):  # only root may give a file away
            os.fchown(fd, old.st_uid, old.st_gid)


def _sync_dir(folder: str) -> None:
    """Make the rename itself durable; some file systems cannot open a directory (then skip)."""
    try:
        dfd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(dfd)
    except OSError:
        pass
    finally:
        os.close(dfd)
