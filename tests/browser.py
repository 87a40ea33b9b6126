"""Headless Chromium driven over its DevTools WebSocket, for the page tests (viewer, browser client,
offline API docs). Each test gets its own profile in its temp dir and its own browser process."""

from __future__ import annotations

import asyncio
import json
import os
import shutil
import subprocess

import httpx
import websockets

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")
OFFLINE_ARGS = ("--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1",)
"""No name resolves but 127.0.0.1: the page sees no network beyond the daemon (no CDN, no fonts)."""


class Browser:
    """Headless Chromium driven over its DevTools WebSocket (Runtime.evaluate only; promises are awaited)."""

    def __init__(self, profile: str, extra_args: tuple[str, ...] = ()) -> None:
        self.profile = profile
        self.extra_args = extra_args
        self.proc: subprocess.Popen | None = None
        self.ws = None
        self._id = 0

    async def open(self, url: str) -> None:
        self.proc = subprocess.Popen(
            [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
             "--no-first-run", f"--user-data-dir={self.profile}", "--remote-debugging-port=0",
             "--window-size=1200,800", *self.extra_args, url],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        port_file = os.path.join(self.profile, "DevToolsActivePort")
        text = ""
        for _ in range(300):
            if os.path.exists(port_file):
                with open(port_file, encoding="utf-8") as fh:
                    text = fh.read()
                if text.count("\n") >= 1:
                    break
            await asyncio.sleep(0.05)
        port = int(text.split()[0])
        async with httpx.AsyncClient() as c:
            for _ in range(100):
                pages = [t for t in (await c.get(f"http://127.0.0.1:{port}/json/list")).json()
                         if t["type"] == "page"]
                if pages:
                    break
                await asyncio.sleep(0.05)
        self.ws = await websockets.connect(pages[0]["webSocketDebuggerUrl"], max_size=None)

    async def evaluate(self, expression: str):
        self._id += 1
        await self.ws.send(json.dumps({"id": self._id, "method": "Runtime.evaluate",
                                       "params": {"expression": expression, "returnByValue": True,
                                                  "awaitPromise": True}}))
        while True:
            msg = json.loads(await self.ws.recv())
            if msg.get("id") == self._id:
                return msg["result"]["result"].get("value")

    async def wait_for(self, expression: str, timeout_s: float = 20.0):
        for _ in range(int(timeout_s / 0.1)):
            value = await self.evaluate(expression)
            if value:
                return value
            await asyncio.sleep(0.1)
        raise AssertionError(f"page never satisfied {expression!r}")

    async def close(self) -> None:
        if self.ws is not None:
            await self.ws.close()
        if self.proc is not None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


