"""A real broker (Debian's mosquitto) on a free port, an independent subscriber (Paho's own threaded
loop, not xrloc's client), and xrloc processes (demo, hub) for the MQTT and hub tests."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
import urllib.request

from server.bench.broker import Mosquitto, free_port, served_url  # noqa: F401 (the tests' broker)

START_TIMEOUT_S = 120.0
"""A cold numba cache compiles the filter kernels first; then the tags join over the emulated LoRa."""


class Recorder:
    """Every message under ``topics`` (MQTT filters) with its arrival time (``time.monotonic()``),
    through Paho's threaded loop."""

    def __init__(self, port: int, topics: list[str]) -> None:
        import paho.mqtt.client as paho

        self.messages: list[tuple[float, str, bytes, bool]] = []
        self._lock = threading.Lock()
        self._subscribed = threading.Event()
        c = self.client = paho.Client(paho.CallbackAPIVersion.VERSION2, client_id=f"test-{os.getpid()}-{id(self)}")
        c.on_message = self._message
        c.on_connect = lambda cl, u, f, rc, p=None: cl.subscribe([(t, 1) for t in topics])
        c.on_subscribe = lambda *a: self._subscribed.set()
        c.connect("127.0.0.1", port, 30)
        c.loop_start()
        if not self._subscribed.wait(10):
            raise RuntimeError("the test subscriber got no SUBACK")

    def _message(self, client, userdata, msg) -> None:
        with self._lock:
            self.messages.append((time.monotonic(), msg.topic, bytes(msg.payload), bool(msg.retain)))

    def since(self, t0: float = 0.0, suffix: str = "") -> list[tuple[float, str, bytes, bool]]:
        with self._lock:
            return [m for m in self.messages if m[0] >= t0 and m[1].endswith(suffix)]

    def docs(self, topic: str, t0: float = 0.0) -> list[dict]:
        return [json.loads(m[2]) for m in self.since(t0) if m[1] == topic]

    def wait(self, pred, timeout: float, what: str):
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            got = pred()
            if got:
                return got
            time.sleep(0.05)
        raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")

    def close(self) -> None:
        self.client.loop_stop()
        self.client.disconnect()


class XrlocProcess:
    """``python -m server.cli ARGS`` in its own session, its output in ``folder/name.log``; the URL
    it serves is read from the line that names it (``viewer URL`` or ``serving on URL``)."""

    def __init__(self, folder, name: str, args: list[str], env: dict[str, str] | None = None) -> None:
        self.name = name
        self.log_path = os.path.join(str(folder), f"{name}.log")
        self._log = open(self.log_path, "w", encoding="utf-8")
        self.proc = subprocess.Popen([sys.executable, "-m", "server.cli", *args], stdout=self._log,
                                     stderr=subprocess.STDOUT, start_new_session=True,
                                     env={**os.environ, **(env or {})})
        self.url = ""

    def log(self) -> str:
        with open(self.log_path, encoding="utf-8", errors="replace") as fh:
            return fh.read()

    def wait_url(self, timeout: float = START_TIMEOUT_S) -> str:
        t0 = time.monotonic()
        while not self.url:
            if self.proc.poll() is not None or time.monotonic() - t0 > timeout:
                raise RuntimeError(f"{self.name} did not start:\n{self.log()[-3000:]}")
            self.url = served_url(self.log())
            time.sleep(0.1)
        return self.url

    def get(self, path: str):
        with urllib.request.urlopen(self.url + path.lstrip("/"), timeout=10) as r:
            return json.loads(r.read())

    def wait_tracking(self, n: int, timeout: float = START_TIMEOUT_S) -> list[str]:
        """The demo's tags once ``n`` of them are tracked."""
        t0 = time.monotonic()
        while True:
            if self.proc.poll() is not None or time.monotonic() - t0 > timeout:
                raise RuntimeError(f"{self.name}: tags never tracked:\n{self.log()[-3000:]}")
            # joined tags (by EUI-64); one still waiting is localized under its address until then
            tracking = sorted(t["id"] for t in self.get("v1/tags") if t["live"] and t["live"]["state"] == "tracking"
                              and not t["id"].startswith("addr-"))
            if len(tracking) >= n:
                return tracking
            time.sleep(0.2)

    @property
    def stream(self) -> str:
        return self.url.replace("http", "ws", 1) + "v1/stream"

    def signal(self, sig: int) -> None:
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, sig)

    def stop(self, timeout: float = 20.0) -> int | None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGCONT)
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._log.close()
        return self.proc.returncode


def script(path, tags: dict[str, tuple[str | None, list[tuple[float, float, float]]]]) -> str:
    """A waypoint file (docs/emulator.md): ``tags`` maps a name to (EUI or None, [(t, x, y), ...])."""
    with open(path, "w", encoding="utf-8") as fh:
        for name, (eui, points) in tags.items():
            for t, x, y in points:
                doc = {"tag": name, "t": t, "x": x, "y": y}
                if eui:
                    doc["eui"] = eui
                fh.write(json.dumps(doc) + "\n")
    return str(path)
