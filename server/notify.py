"""The service manager's notify protocol (``sd_notify``) and a watchdog that pings only while healthy.

systemd starts a ``Type=notify`` service with ``NOTIFY_SOCKET`` naming a Unix datagram socket: a path
(``/run/systemd/notify``) or, with a leading ``@``, a name in the abstract namespace. Each datagram is
newline-separated ``KEY=VALUE`` assignments (sd_notify(3)): ``READY=1`` once the service serves,
``STATUS=...`` a line for ``systemctl status``, ``STOPPING=1`` when it begins to stop,
``EXTEND_TIMEOUT_USEC=...`` while a slow start-up is still progressing, and ``WATCHDOG=1`` at least
every ``WATCHDOG_USEC`` (sd_watchdog_enabled(3): every half of it, as here) when ``WatchdogSec=`` is set.

The protocol is a few lines over a socket and written here; the Python bindings of libsystemd need
its headers and a compiler on the TV host, and the small pure-Python packages do not check health.
Nothing here raises: without ``NOTIFY_SOCKET`` every call is a no-op, and a send that fails is
counted and logged once.

:class:`Watchdog` runs on the event loop it guards: a loop that is stuck cannot run it, so the pings
stop by themselves, and on each wake-up it also checks that the loop was not late and that the
daemon's health check passes (the pipeline ticking, no core task ended). Only then does it ping.
"""

from __future__ import annotations

import asyncio
import logging
import os
import socket
from typing import Callable, Mapping

from .logs import LogOnce

log = logging.getLogger(__name__)

WATCHDOG_LAG_LIMIT_S = 1.0
"""A loop that wakes a second late serves no real-time client; one such stall costs one ping, and
WatchdogSec= spans two, so only a loop that stays that slow is restarted."""
STATUS_PERIOD_S = 5.0
"""How often ``STATUS=`` is refreshed without a watchdog (with one: at every ping)."""
RECHECK_FRACTION = 0.2
"""After a withheld ping the health is checked again after this fraction of the ping period, and the
ping sent as soon as it passes: a stall of a second then costs no restart (the next ping still comes
within WATCHDOG_USEC), while a loop that stays stuck or slow for WATCHDOG_USEC is restarted."""


def notify_address(value: str | None) -> str | bytes | None:
    """The socket address of a ``NOTIFY_SOCKET`` value: a path, or bytes for the abstract namespace
    (``@name`` -> ``b"\\0name"``); ``None`` when unset or of a kind this module does not speak."""
    if not value:
        return None
    if value.startswith("@"):
        return b"\0" + value[1:].encode("utf-8")
    if value.startswith("/"):
        return value
    return None  # vsock:CID:PORT (systemd 254+ in VMs) and anything else: not for a TV host


def watchdog_interval_s(env: Mapping[str, str] | None = None, pid: int | None = None) -> float | None:
    """``WATCHDOG_USEC`` in seconds when the watchdog is meant for this process, else ``None``
    (``WATCHDOG_PID``, when set, names the process it is for)."""
    env = os.environ if env is None else env
    pid = os.getpid() if pid is None else pid
    try:
        usec = int(env.get("WATCHDOG_USEC", ""))
    except ValueError:
        return None
    owner = env.get("WATCHDOG_PID")
    if usec <= 0 or (owner and owner.strip() != str(pid)):
        return None
    return usec * 1e-6


class Notifier:
    """Sends notify datagrams to ``address`` (see :func:`notify_address`); a no-op without one."""

    def __init__(self, address: str | bytes | None) -> None:
        self.address = address
        self.sent = 0
        self.errors = 0
        self._sock: socket.socket | None = None
        self._warn = LogOnce(log)

    @classmethod
    def from_env(cls, env: Mapping[str, str] | None = None) -> "Notifier":
        env = os.environ if env is None else env
        value = env.get("NOTIFY_SOCKET")
        address = notify_address(value)
        if value and address is None:
            log.warning("NOTIFY_SOCKET=%s is not a Unix socket path or @name: not notifying", value)
        return cls(address)

    @property
    def enabled(self) -> bool:
        return self.address is not None

    def send(self, **fields: str | int) -> bool:
        """One datagram of ``KEY=VALUE`` lines, e.g. ``send(READY=1, STATUS="serving")``."""
        if self.address is None:
            return False
        text = "\n".join(f"{k}={_one_line(str(v))}" for k, v in fields.items())
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                self._sock.setblocking(False)  # the manager reads at once; a full queue is a lost ping
            self._sock.sendto(text.encode("utf-8"), self.address)
        except OSError as exc:
            self.errors += 1
            self._warn(f"send:{exc.errno}", "cannot notify the service manager at %r: %s", self.address, exc)
            return False
        self.sent += 1
        return True

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None


def _one_line(text: str) -> str:
    return " ".join(text.split("\n"))


class Watchdog:
    """Pings ``WATCHDOG=1`` every ``interval_s / 2`` while healthy, and refreshes ``STATUS=``.

    ``check() -> str | None`` says what is wrong (``None``: healthy) since the previous call;
    ``status() -> str`` is the one-line summary. A wake-up later than ``lag_limit_s`` is itself a
    failed check. While unhealthy it checks again every :data:`RECHECK_FRACTION` of the period.
    Without a watchdog (``interval_s`` ``None``) only the status is refreshed, every
    :data:`STATUS_PERIOD_S`.
    """

    def __init__(self, notifier: Notifier, interval_s: float | None, check: Callable[[], str | None],
                 status: Callable[[], str], *, lag_limit_s: float = WATCHDOG_LAG_LIMIT_S) -> None:
        self.notifier = notifier
        self.interval_s = interval_s
        self.check = check
        self.status = status
        self.lag_limit_s = lag_limit_s
        self.pings = 0
        self.withheld = 0
        self.problem: str | None = None

    @property
    def period_s(self) -> float:
        return STATUS_PERIOD_S if self.interval_s is None else self.interval_s / 2

    async def run(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            period = self.period_s if self.problem is None else self.period_s * RECHECK_FRACTION
            t0 = loop.time()
            await asyncio.sleep(period)
            late = loop.time() - t0 - period
            self.tick(late)

    def tick(self, late_s: float = 0.0) -> None:
        """One wake-up, ``late_s`` after it was due: check, then ping (or not) and report."""
        try:
            checked = self.check()  # also when late: the check's window then starts after this stall
            problem = f"event loop {late_s:.1f} s late" if late_s > self.lag_limit_s else checked
            text = self.status() if problem is None else f"unhealthy: {problem}"
        except Exception as exc:  # a failing check is a failed check, never a dead watchdog
            problem = text = f"unhealthy: health check failed: {exc}"
        if problem is not None and problem != self.problem:
            log.warning("unhealthy: %s%s", problem, " (watchdog pings withheld)" if self.interval_s else "")
        elif problem is None and self.problem is not None:
            log.warning("healthy again after: %s", self.problem)
        self.problem = problem
        if self.interval_s is None:
            self.notifier.send(STATUS=text)
        elif problem is None:
            self.pings += 1
            self.notifier.send(WATCHDOG=1, STATUS=text)
        else:
            self.withheld += 1
            self.notifier.send(STATUS=text)
