"""A private mosquitto for ``xrloc bench hub`` and the tests: 127.0.0.1 at a free port, config and
log in a folder of the caller's, no persistence, ``$SYS`` counters every second."""

from __future__ import annotations

import os
import pwd
import shutil
import socket
import subprocess
import time

MOSQUITTO = shutil.which("mosquitto") or next((p for p in ("/usr/sbin/mosquitto", "/usr/bin/mosquitto")
                                                if os.path.exists(p)), None)
START_TIMEOUT_S = 10.0


def served_url(log_text: str) -> str:
    """The URL an ``xrloc demo`` (``viewer URL``) or ``xrloc hub`` (``serving on URL``) printed, or ""."""
    for line in log_text.splitlines():
        words = line.split()
        if line.strip().startswith("viewer "):
            return words[-1]
        if "serving on" in line:
            return words[words.index("on") + 1]
    return ""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Mosquitto:
    """mosquitto on 127.0.0.1 at a free port; :meth:`kill` and :meth:`start` again on the same port
    (no persistence: a restarted broker has lost its retained messages, as after a crash)."""

    def __init__(self, folder: str, port: int | None = None, *, tls: tuple[str, str, str] | None = None,
                 password_file: str | None = None) -> None:
        """``tls``: (CA, certificate, key) files for a TLS listener; ``password_file``: mosquitto's
        (``mosquitto_passwd``), and anonymous clients refused."""
        if MOSQUITTO is None:
            raise RuntimeError("mosquitto is missing: apt-get install mosquitto (make test installs it)")
        self.folder = str(folder)
        self.port = port or free_port()
        self.conf = os.path.join(self.folder, "mosquitto.conf")
        self.log_path = os.path.join(self.folder, "mosquitto.log")
        # started as root, mosquitto would switch to its own user, who cannot read files in the
        # caller's private folder (certificates, passwords): it stays the caller
        lines = [f"user {pwd.getpwuid(os.geteuid()).pw_name}", f"listener {self.port} 127.0.0.1", "persistence false",
                 "sys_interval 1",
                 "max_queued_messages 100000", "set_tcp_nodelay true"]
        if tls is not None:
            lines += [f"cafile {tls[0]}", f"certfile {tls[1]}", f"keyfile {tls[2]}"]
        lines += [f"password_file {password_file}", "allow_anonymous false"] if password_file else ["allow_anonymous true"]
        with open(self.conf, "w", encoding="utf-8") as fh:
            fh.write("\n".join(lines) + "\n")
        self.proc: subprocess.Popen | None = None
        self.start()

    @property
    def url(self) -> str:
        return f"mqtt://127.0.0.1:{self.port}"

    def start(self) -> None:
        with open(self.log_path, "a", encoding="utf-8") as log:
            self.proc = subprocess.Popen([MOSQUITTO, "-c", self.conf], stdout=log, stderr=subprocess.STDOUT)
        t0 = time.monotonic()
        while True:
            try:
                with socket.create_connection(("127.0.0.1", self.port), timeout=0.5):
                    return
            except OSError:
                if self.proc.poll() is not None or time.monotonic() - t0 > START_TIMEOUT_S:
                    raise RuntimeError(f"mosquitto did not start: {self.log()[-2000:]}") from None
                time.sleep(0.05)

    def log(self) -> str:
        with open(self.log_path, encoding="utf-8", errors="replace") as fh:
            return fh.read()

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
