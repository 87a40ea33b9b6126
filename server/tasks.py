"""Named, referenced asyncio tasks: the only way the daemon starts background work.

``asyncio.create_task`` keeps only a weak reference, so a task nobody holds can vanish mid-flight,
and an exception in it is reported only when it is garbage-collected. :class:`TaskSet` holds every
task it starts, names it (visible in ``asyncio.all_tasks()`` and in /v1/status), logs a crash at
once, and cancels the lot in reverse start order on shutdown.

The daemon's own loops survive a failing step (:func:`every`, :class:`LoopErrors`): a dead assembly
timer would leave incomplete blinks waiting until the assembler overflows, a dead status stream
would freeze the viewer's panel.
"""

from __future__ import annotations

import asyncio
import logging
from typing import Any, Callable, Coroutine

from .metrics import Counter, Metrics
from .logs import LogOnce

log = logging.getLogger(__name__)

CANCEL_TIMEOUT_S = 5.0
"""How long shutdown waits for cancelled tasks; a task ignoring cancellation longer is a bug, logged."""


def how_it_ended(exc: BaseException | None) -> str:
    """A task's end in words, for the failure status of a service whose essential task ended."""
    if isinstance(exc, asyncio.CancelledError):
        return "was cancelled"
    return "returned" if exc is None else f"crashed: {type(exc).__name__}: {exc}"


class TaskSet:
    """Owner of a group of long-lived tasks (port supervisors, senders, monitors).

    An *essential* task is one the service cannot do without (a port supervisor, the assembly
    timer, the web server): its end for any reason but :meth:`close` calls ``on_essential_end(name,
    exc)`` (``exc`` ``None`` for a return), and the daemon stops with a failure status.
    """

    def __init__(self, prefix: str = "xrloc", *,
                 on_essential_end: Callable[[str, BaseException | None], None] | None = None) -> None:
        self._prefix = prefix
        self._tasks: dict[str, asyncio.Task[Any]] = {}
        self._order: list[str] = []
        self._essential: set[asyncio.Task[Any]] = set()
        self._closing = False
        self.on_essential_end = on_essential_end
        self.crashes = 0

    def spawn(self, name: str, coro: Coroutine[Any, Any, Any], *, essential: bool = False) -> asyncio.Task[Any]:
        """Start ``coro`` as the task ``<prefix>:<name>``; names are unique within the set."""
        self._closing = False
        full = f"{self._prefix}:{name}"
        old = self._tasks.get(full)
        if old is not None and not old.done():
            coro.close()
            raise RuntimeError(f"task {full!r} is already running")
        task = asyncio.get_running_loop().create_task(coro, name=full)
        self._tasks[full] = task
        self._order.append(full)
        if essential:
            self._essential.add(task)
        task.add_done_callback(self._finished)
        return task

    def _finished(self, task: asyncio.Task[Any]) -> None:
        name = task.get_name()
        if self._tasks.get(name) is task:
            del self._tasks[name]
            self._order.remove(name)
        essential = task in self._essential
        self._essential.discard(task)
        exc = None if task.cancelled() else task.exception()
        if exc is not None:
            self.crashes += 1
            log.error("task %s crashed", name, exc_info=exc)
        if essential and not self._closing and self.on_essential_end is not None:
            self.on_essential_end(name, asyncio.CancelledError() if task.cancelled() else exc)

    def names(self) -> list[str]:
        return list(self._order)

    def __len__(self) -> int:
        return len(self._tasks)

    async def cancel(self, name: str) -> None:
        """Cancel one task by its short name and wait for it."""
        task = self._tasks.get(f"{self._prefix}:{name}")
        if task is not None:
            task.cancel()
            await asyncio.wait([task], timeout=CANCEL_TIMEOUT_S)

    async def close(self) -> None:
        """Cancel every task, newest first, and wait for them to finish."""
        self._closing = True
        for name in reversed(list(self._order)):
            task = self._tasks.get(name)
            if task is None:
                continue
            task.cancel()
            done, pending = await asyncio.wait([task], timeout=CANCEL_TIMEOUT_S)
            if pending:
                log.error("task %s ignored cancellation for %.1f s", name, CANCEL_TIMEOUT_S)


class LoopErrors:
    """Failed steps of background loops, by loop name: counted (``/v1/status`` ``loop_errors``,
    ``xrloc_loop_errors_total{loop}``) and logged, at WARNING the first time and at DEBUG after."""

    def __init__(self, metrics: Metrics) -> None:
        self._metrics = metrics
        self._counters: dict[str, Counter] = {}
        self._warn = LogOnce(log)
        metrics.describe("xrloc_loop_errors_total", "Failed steps of a background loop (it carries on)")

    def __call__(self, name: str, exc: Exception) -> None:
        c = self._counters.get(name)
        if c is None:
            c = self._counters[name] = self._metrics.counter("xrloc_loop_errors_total", loop=name)
        c.inc()
        self._warn(name, "background loop %s failed (continuing): %s", name, exc, exc_info=exc)

    def as_dict(self) -> dict[str, int]:
        return {name: c.value for name, c in self._counters.items()}


async def every(period_s: float, step: Callable[[], Any], failed: Callable[[Exception], None]) -> None:
    """Call ``step()`` every ``period_s`` for ever; a step that raises is reported to ``failed`` and
    the loop carries on."""
    while True:
        await asyncio.sleep(period_s)
        try:
            step()
        except Exception as exc:
            failed(exc)
