"""The emulator in a process of its own, for ``xrloc demo`` and the benches: spawned, watched, stopped.

The room simulation and the daemon then never take turns on one interpreter's GIL: on a two-core
host each gets a core. :class:`EmulatorProcess` (the parent's handle) starts
``python -m server.emulator.process SPEC`` (a JSON :class:`ProcessSpec`) in its own session, so a
Ctrl-C at the terminal reaches only the parent, which stops the daemon first and the emulator last.
What used to be handed over in process comes over the child's pipes, one JSON object a line:

* child -> parent (stdout): ``{"ready": {...}}`` once the ptys and the daemon config exist
  (``describe()`` of :class:`~server.emulator.Emulator` plus ``t0_monotonic``, the
  ``time.monotonic()`` at simulation time 0: both processes read the same clock, so the parent
  knows the simulation time without asking); ``{"truth": [[eui, seq, t, x, y, z], ...]}`` every
  :data:`TRUTH_BATCH_S` with the ground truth of the blinks of that stretch; ``{"id": n, ...}``
  answers to requests.
* parent -> child (stdin): ``{"id": n, "op": "hold", "point": [x, y]}`` (carry the first tag there
  and hold it: the calibration walkthrough), ``{"id": n, "op": "release"}``, ``{"id": n, "op":
  "status"}``, ``{"op": "stop"}``.

Either side's end is noticed: the parent watches the child's exit and reports an unexpected one
with the last lines of its error output (which it forwards, prefixed ``emulator:``); the child
reads end-of-file on its stdin when the parent is gone, however it went, says so on stderr and
stops (closing its ptys removes the devices).
"""

from __future__ import annotations

import asyncio
import collections
import json
import logging
import os
import signal
import sys
import time
from dataclasses import asdict, dataclass, field
from typing import Any, Callable, NamedTuple

from xrloc_core.geometry import Room

log = logging.getLogger(__name__)

TRUTH_BATCH_S = 0.02
"""Ground truth leaves the child in 50 Hz batches: one line per 20 ms instead of one per blink."""
START_TIMEOUT_S = 30.0
"""Building the room and opening seven ptys takes well under a second; a child silent this long is stuck."""
STOP_TIMEOUT_S = 5.0
"""A child told to stop closes its ptys at once; one still running after this is terminated."""
REQUEST_TIMEOUT_S = 5.0
STDERR_TAIL = 20
"""Lines of the child's error output kept for the report of an unexpected exit."""


@dataclass(frozen=True)
class ProcessSpec:
    """What the child builds: ``scenario`` holds :class:`~xrloc_core.sim.scenario.Scenario` fields
    (JSON values only); ``realistic`` biases the receivers and puts the first tag under the
    walkthrough's control (:func:`server.emulator.carry.realistic_room`); the rest are
    :class:`~server.emulator.EmulatorOptions`."""

    scenario: dict[str, Any] = field(default_factory=dict)
    realistic: bool = False
    run_dir: str | None = None
    server_host: str = "127.0.0.1"
    server_port: int = 8000
    state_dir: str | None = None
    reports: str = "compact"
    min_id: int | list[int] = 0
    framing: str | list[str] = "plain"

    def to_json(self) -> str:
        return json.dumps(asdict(self), separators=(",", ":"))

    @classmethod
    def from_json(cls, text: str) -> "ProcessSpec":
        return cls(**json.loads(text))


class TruthPoint(NamedTuple):
    """The ground truth of one blink as it crosses the pipe: tag EUI-64, sequence mod 256, true
    transmit time (s, simulation clock) and position (m)."""

    eui: int
    seq: int
    t: float
    x: float
    y: float
    z: float

    @property
    def position(self) -> tuple[float, float, float]:
        return (self.x, self.y, self.z)


class EmulatorExited(Exception):
    """The emulator process ended while it was wanted; the message says how, with its last words."""


class EmulatorProcess:
    """The parent's handle: :meth:`start` spawns the child and waits until it is ready; then
    :attr:`config_path`, :attr:`info` (``emulator.json``'s content), :attr:`tags` (EUI-64s in
    room order), :meth:`now` (simulation time), :meth:`add_truth_callback`, :meth:`hold`,
    :meth:`release`, :meth:`status` and :meth:`stop`. :attr:`exited` resolves when the child
    ends; :attr:`failure` says why when that was not asked for.
    """

    def __init__(self, spec: ProcessSpec, *, python: str = sys.executable,
                 stderr: Callable[[str], None] | None = None) -> None:
        self.spec = spec
        self._python = python
        self._stderr = stderr if stderr is not None else (lambda line: print(line, file=sys.stderr, flush=True))
        self.proc: asyncio.subprocess.Process | None = None
        self.info: dict[str, Any] = {}
        self.failure: str | None = None
        self._t0 = 0.0
        self._callbacks: list[Callable[[TruthPoint], None]] = []
        self._pending: dict[int, asyncio.Future] = {}
        self._ids = 0
        self._tail: collections.deque[str] = collections.deque(maxlen=STDERR_TAIL)
        self._tasks: list[asyncio.Task] = []
        self._stopping = False
        self._ready: asyncio.Future | None = None
        self.exited: asyncio.Future | None = None
        self.holding = False

    # -- lifecycle ---------------------------------------------------------------------------------

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        self._ready = loop.create_future()
        self.exited = loop.create_future()
        self.proc = await asyncio.create_subprocess_exec(
            self._python, "-m", "server.emulator.process", self.spec.to_json(),
            stdin=asyncio.subprocess.PIPE, stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE,
            start_new_session=True)  # the terminal's Ctrl-C is the parent's to handle
        self._tasks = [loop.create_task(self._read_stdout(), name="emulator-stdout"),
                       loop.create_task(self._read_stderr(), name="emulator-stderr"),
                       loop.create_task(self._watch(), name="emulator-watch")]
        try:
            await asyncio.wait_for(asyncio.shield(self._ready), START_TIMEOUT_S)
        except BaseException:
            await self.stop()
            if self.failure is not None:
                raise EmulatorExited(self.failure) from None
            raise
        ready = self._ready.result()
        self._t0 = float(ready.pop("t0_monotonic"))
        self.info = ready

    async def stop(self) -> None:
        """Ask the child to stop (it closes its ptys), then terminate or kill it if it lingers."""
        self._stopping = True
        proc = self.proc
        if proc is not None and proc.returncode is None:
            try:
                proc.stdin.write(b'{"op":"stop"}\n')
                await proc.stdin.drain()
                proc.stdin.close()
            except (ConnectionError, RuntimeError):
                pass
            try:
                await asyncio.wait_for(proc.wait(), STOP_TIMEOUT_S)
            except asyncio.TimeoutError:
                proc.terminate()
                try:
                    await asyncio.wait_for(proc.wait(), STOP_TIMEOUT_S)
                except asyncio.TimeoutError:
                    proc.kill()
                    await proc.wait()
        for t in self._tasks:
            if not t.done():
                try:
                    await asyncio.wait_for(asyncio.shield(t), 1.0)
                except (asyncio.TimeoutError, Exception):
                    t.cancel()
        for fut in self._pending.values():
            if not fut.done():
                fut.set_exception(EmulatorExited("the emulator stopped"))
        self._pending.clear()

    # -- views -------------------------------------------------------------------------------------

    @property
    def pid(self) -> int | None:
        return None if self.proc is None else self.proc.pid

    @property
    def config_path(self) -> str:
        return self.info["config"]

    @property
    def tags(self) -> list[int]:
        """The tags' EUI-64s in room order."""
        return [int(t["eui"], 16) for t in self.info.get("tags", [])]

    @property
    def room(self) -> Room:
        r = self.info["room"]
        return Room(tuple(r["min"]), tuple(r["max"]), r["tag_z"])

    def now(self) -> float:
        """Simulation time (s), read from the monotonic clock both processes share."""
        return time.monotonic() - self._t0

    def add_truth_callback(self, fn: Callable[[TruthPoint], None]) -> None:
        self._callbacks.append(fn)

    # -- requests ----------------------------------------------------------------------------------

    async def request(self, op: str, **args: Any) -> dict[str, Any]:
        proc = self.proc
        if proc is None or proc.returncode is not None:
            raise EmulatorExited(self.failure or "the emulator is not running")
        self._ids += 1
        rid = self._ids
        fut = asyncio.get_running_loop().create_future()
        self._pending[rid] = fut
        proc.stdin.write((json.dumps({"id": rid, "op": op, **args}) + "\n").encode("utf-8"))
        try:
            await proc.stdin.drain()
            answer = await asyncio.wait_for(fut, REQUEST_TIMEOUT_S)
        finally:
            self._pending.pop(rid, None)
        if "error" in answer:
            raise EmulatorExited(f"emulator refused {op}: {answer['error']}")
        return answer

    async def hold(self, point: tuple[float, float]) -> float:
        """Carry the first tag to ``point`` and hold it; returns the simulation time of arrival."""
        arrive = (await self.request("hold", point=[float(point[0]), float(point[1])]))["arrive_s"]
        self.holding = True
        return arrive

    async def release(self) -> float:
        """Let the first tag walk back onto its path; returns the simulation time it is there."""
        arrive = (await self.request("release"))["arrive_s"]
        self.holding = False
        return arrive

    async def status(self) -> dict[str, Any]:
        return (await self.request("status"))["status"]

    # -- the pipes ---------------------------------------------------------------------------------

    async def _read_stdout(self) -> None:
        assert self.proc is not None and self.proc.stdout is not None
        out = self.proc.stdout
        while True:
            line = await out.readline()
            if not line:
                return
            try:
                msg = json.loads(line)
            except ValueError:
                self._stderr(f"emulator: unreadable line on its stdout: {line[:200]!r}")
                continue
            if "truth" in msg:
                for rec in msg["truth"]:
                    point = TruthPoint(int(rec[0], 16), *rec[1:])
                    for fn in self._callbacks:
                        try:
                            fn(point)
                        except Exception:
                            log.exception("ground-truth callback failed")
            elif "id" in msg:
                fut = self._pending.get(msg["id"])
                if fut is not None and not fut.done():
                    fut.set_result(msg)
            elif "ready" in msg and self._ready is not None and not self._ready.done():
                self._ready.set_result(msg["ready"])

    async def _read_stderr(self) -> None:
        assert self.proc is not None and self.proc.stderr is not None
        err = self.proc.stderr
        while True:
            line = await err.readline()
            if not line:
                return
            text = line.decode("utf-8", "replace").rstrip()
            self._tail.append(text)
            self._stderr(f"emulator: {text}")

    async def _watch(self) -> None:
        assert self.proc is not None
        code = await self.proc.wait()
        # the error output may still be in the pipe: let it be read before quoting it
        for t in self._tasks[:2]:
            try:
                await asyncio.wait_for(asyncio.shield(t), 1.0)
            except (asyncio.TimeoutError, Exception):
                pass
        if not self._stopping:
            how = f"exit status {code}" if code >= 0 else f"signal {signal.Signals(-code).name}"
            last = " | ".join(list(self._tail)[-3:]) or "no error output"
            self.failure = f"the emulator (pid {self.proc.pid}) ended unexpectedly ({how}): {last}"
            if self._ready is not None and not self._ready.done():
                self._ready.set_exception(EmulatorExited(self.failure))
            for fut in self._pending.values():
                if not fut.done():
                    fut.set_exception(EmulatorExited(self.failure))
        if not self.exited.done():
            self.exited.set_result(code)


# -- the child ---------------------------------------------------------------------------------------


def _emit(obj: dict[str, Any]) -> None:
    sys.stdout.write(json.dumps(obj, separators=(",", ":")) + "\n")
    sys.stdout.flush()


def _per_receiver(value: Any) -> Any:
    """One value for every receiver, or a list (one per receiver) as the options' tuple."""
    return tuple(value) if isinstance(value, list) else value


async def child_main(spec: ProcessSpec) -> int:
    """The child: build and start the emulator, announce it, serve requests until told to stop or
    until the parent is gone (end of stdin)."""
    from xrloc_core.sim.scenario import Scenario, room_config

    from .carry import realistic_room
    from .emulator import Emulator, EmulatorOptions

    scenario = Scenario(**spec.scenario)
    held = None
    if spec.realistic:
        room, held = realistic_room(scenario)
    else:
        room = room_config(scenario)
    emu = Emulator(EmulatorOptions(scenario=scenario, run_dir=spec.run_dir, reports=spec.reports, truth_port=None,
                                   min_id=_per_receiver(spec.min_id), framing=_per_receiver(spec.framing),
                                   server_host=spec.server_host, server_port=spec.server_port,
                                   state_dir=spec.state_dir), room=room)
    batch: list[list] = []

    def truth(tr: Any) -> None:
        p = tr.position
        batch.append([f"{tr.eui:016x}", tr.seq, tr.t, float(p[0]), float(p[1]), float(p[2])])

    emu.truth.add_callback(truth)
    loop = asyncio.get_running_loop()
    stopped = asyncio.Event()
    loop.add_signal_handler(signal.SIGTERM, stopped.set)
    await emu.start()
    try:
        r = room.setup.room
        _emit({"ready": {**emu.describe(), "t0_monotonic": time.monotonic() - emu.now(),
                         "room": {"min": list(r.min), "max": list(r.max), "tag_z": r.tag_z}}})

        async def flush_truth() -> None:
            while True:
                await asyncio.sleep(TRUTH_BATCH_S)
                if batch:
                    _emit({"truth": batch[:]})
                    batch.clear()

        flusher = loop.create_task(flush_truth(), name="emulator-truth")
        player = loop.create_task(emu.wait(), name="emulator-play")
        terminated = loop.create_task(stopped.wait(), name="emulator-sigterm")
        reader = asyncio.StreamReader()
        await loop.connect_read_pipe(lambda: asyncio.StreamReaderProtocol(reader), sys.stdin)
        try:
            while True:
                line_task = loop.create_task(reader.readline())
                done, _ = await asyncio.wait({line_task, player, terminated}, return_when=asyncio.FIRST_COMPLETED)
                if player in done:
                    line_task.cancel()
                    player.result()  # the play loop failed: its traceback goes to stderr
                    return 1
                if terminated in done:
                    line_task.cancel()
                    return 0
                line = line_task.result()
                if not line:
                    print(f"the demo process (pid {os.getppid()}) that started the emulator is gone; stopping",
                          file=sys.stderr, flush=True)
                    return 1
                try:
                    msg = json.loads(line)
                except ValueError:
                    print(f"unreadable request {line[:200]!r}", file=sys.stderr, flush=True)
                    continue
                op = msg.get("op")
                if op == "stop":
                    return 0
                _emit({"id": msg.get("id"), **_answer(op, msg, emu, held)})
        finally:
            for t in (flusher, player, terminated):
                t.cancel()
    finally:
        await emu.stop()


def _answer(op: str | None, msg: dict[str, Any], emu: Any, held: Any) -> dict[str, Any]:
    if op == "status":
        return {"status": emu.status()}
    if op in ("hold", "release"):
        if held is None:
            return {"error": "no tag is under control (the room is not the realistic one)"}
        if op == "hold":
            x, y = msg["point"]
            return {"arrive_s": held.hold((float(x), float(y)), emu.now())}
        return {"arrive_s": held.release(emu.now())}
    return {"error": f"unknown op {op!r}"}


def main(argv: list[str]) -> int:
    if len(argv) != 1:
        print("usage: python -m server.emulator.process SPEC_JSON (started by xrloc demo)", file=sys.stderr)
        return 2
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent stops us, in its own order
    spec = ProcessSpec.from_json(argv[0])
    return asyncio.run(child_main(spec))


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
