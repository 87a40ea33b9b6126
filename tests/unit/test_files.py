"""Output files: atomic replace of regular files and new paths only; FIFOs and devices written in
place, symlinks followed. Every case runs in the test's own temp directory (the character device is
a pseudo-terminal the test opens itself, never a system device)."""

import os
import stat
import threading

import pytest

from xrloc_core.files import open_output, write_text


def _reader(path, into: list):
    """Read a FIFO to its end in a thread (opening it for reading unblocks the writer's open)."""
    def run():
        with open(path, "rb") as fh:
            into.append(fh.read())
    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t


def test_new_path_is_created_with_the_usual_mode_and_no_leftovers(tmp_path):
    path = tmp_path / "out.txt"
    write_text(path, "Küche\n")
    assert path.read_text(encoding="utf-8") == "Küche\n"
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~umask  # not mkstemp's 0600
    assert os.listdir(tmp_path) == ["out.txt"]


def test_regular_file_is_replaced_atomically_keeping_its_mode(tmp_path):
    path = tmp_path / "cal.toml"
    path.write_text("old\n", encoding="utf-8")
    os.chmod(path, 0o640)
    before = path.stat()
    with open_output(path) as fh:
        fh.write("new\n")
        assert path.read_text(encoding="utf-8") == "old\n"  # nothing visible until the block ends
    after = path.stat()
    assert path.read_text(encoding="utf-8") == "new\n"
    assert after.st_ino != before.st_ino  # a rename, not a rewrite in place
    assert stat.S_IMODE(after.st_mode) == 0o640
    assert os.listdir(tmp_path) == ["cal.toml"]


def test_failed_write_keeps_the_old_regular_file(tmp_path):
    path = tmp_path / "fixes.jsonl"
    path.write_text("old\n", encoding="utf-8")
    with pytest.raises(RuntimeError):
        with open_output(path) as fh:
            fh.write("half")
            raise RuntimeError("interrupted")
    assert path.read_text(encoding="utf-8") == "old\n"
    assert os.listdir(tmp_path) == ["fixes.jsonl"]


def test_fifo_is_written_in_place_and_stays_a_fifo(tmp_path):
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    got: list[bytes] = []
    reader = _reader(fifo, got)
    write_text(fifo, "one\ntwo\n")
    reader.join(10)
    assert got == [b"one\ntwo\n"]
    assert stat.S_ISFIFO(os.lstat(fifo).st_mode)
    assert os.listdir(tmp_path) == ["pipe"]  # no temporary file beside it either


def test_symlink_to_a_fifo_is_followed(tmp_path):
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    link = tmp_path / "out"
    link.symlink_to(fifo)
    got: list[bytes] = []
    reader = _reader(fifo, got)
    write_text(link, "through the link\n")
    reader.join(10)
    assert got == [b"through the link\n"]
    assert link.is_symlink() and stat.S_ISFIFO(os.lstat(fifo).st_mode)


def test_character_device_is_written_in_place(tmp_path):
    master, slave = os.openpty()  # the test's own terminal: a character device nobody else uses
    try:
        dev = os.ttyname(slave)
        link = tmp_path / "tty"
        link.symlink_to(dev)  # reached through a link in the temp dir, as a udev alias would be
        write_text(link, "to the terminal\n")
        assert stat.S_ISCHR(os.stat(dev).st_mode)
        assert link.is_symlink() and os.readlink(link) == dev
        data = b""
        while b"terminal" not in data:
            data += os.read(master, 1024)
        assert b"to the terminal" in data
    finally:
        os.close(master)
        os.close(slave)
    assert os.listdir(tmp_path) == ["tty"]


def test_symlink_to_a_regular_file_replaces_the_target_and_keeps_the_link(tmp_path):
    target = tmp_path / "real.toml"
    target.write_text("old\n", encoding="utf-8")
    link = tmp_path / "current.toml"
    link.symlink_to("real.toml")
    ino = target.stat().st_ino
    write_text(link, "new\n")
    assert link.is_symlink() and os.readlink(link) == "real.toml"
    assert target.read_text(encoding="utf-8") == "new\n" and target.stat().st_ino != ino
    assert sorted(os.listdir(tmp_path)) == ["current.toml", "real.toml"]


def test_dangling_symlink_creates_its_target(tmp_path):
    link = tmp_path / "out.jsonl"
    link.symlink_to(tmp_path / "made.jsonl")
    write_text(link, "x\n")
    assert link.is_symlink() and (tmp_path / "made.jsonl").read_text(encoding="utf-8") == "x\n"


def test_dash_is_stdout(capsys):
    write_text("-", "to stdout\n")
    assert capsys.readouterr().out == "to stdout\n"


def test_a_directory_is_refused(tmp_path):
    with pytest.raises(IsADirectoryError):
        write_text(tmp_path, "x")
