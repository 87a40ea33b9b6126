"""The viewer in a real headless Chromium: it loads from the daemon, connects to the stream and
draws the tags. The page exposes its counters in the side panel; we read them over the DevTools
protocol instead of sleeping and hoping."""

import asyncio

import pytest

from server.daemon import Daemon
from tests.conftest import daemon_config
from tests.browser import CHROMIUM, Browser
from tests.integration.test_daemon_api import Feeder

pytestmark = pytest.mark.browser


@pytest.fixture
async def browser(tmp_path):
    if CHROMIUM is None:
        pytest.fail("headless Chromium is needed (make test installs Debian's chromium)")
    b = Browser(str(tmp_path / "chromium-profile"))
    yield b
    await b.close()


def counter(name: str) -> str:
    return f"Number(document.getElementById('{name}').textContent)"


async def test_viewer_draws_live_tags(pty_receivers, tmp_path, browser):
    d = Daemon(daemon_config(pty_receivers.paths, tmp_path / "state"), seed=3)
    await d.start()
    feeder = d.tasks.spawn("test-feeder", Feeder(pty_receivers, {4: (1.0, 2.0), 6: (2.2, 1.1)}).run())
    try:
        await browser.open(d.url)
        assert await browser.wait_for("document.body.dataset.ws === 'open'")
        await browser.wait_for(f"{counter('stat-fixes')} > 100")
        await browser.wait_for(f"{counter('stat-drawn')} === 2")
        assert await browser.evaluate(f"{counter('stat-frames')} > 1")
        rows = await browser.evaluate("[...document.querySelectorAll('#tags tbody tr')].map(r => r.dataset.tag)")
        assert sorted(rows) == ["addr-4", "addr-6"]
        # a waiting tag that joins: the viewer moves its track to the new name instead of adding a tag
        moved = await browser.evaluate(
            "(() => { const { state, handle } = window.xrlocViewer;"
            " const n = state.tags.get('addr-4').trail.length;"
            " handle({type: 'tag', event: 'identified', tag: '70b3d59000000004', was: 'addr-4', name: ''});"
            " const t = state.tags.get('70b3d59000000004');"
            " return [state.tags.has('addr-4'), t.trail.length >= n, state.counts.renamed]; })()")
        assert moved == [False, True, 1]
        # the server's status messages reach the panel
        await browser.wait_for("document.getElementById('srv-rx').textContent === '6 / 6'", timeout_s=5)
        assert await browser.evaluate("document.body.dataset.errors") == "0"
    finally:
        feeder.cancel()
        await d.stop()


async def test_demo_viewer_shows_tags_and_truth(tmp_path, browser):
    import argparse

    from server import demo

    args = argparse.Namespace(tags=3, rate=50.0, host="127.0.0.1", port=0, seed=4, trajectory="walk",
                              state_dir=str(tmp_path / "state"), dispatch=None, realistic=False)
    ready: asyncio.Future = asyncio.get_running_loop().create_future()
    stop = asyncio.Event()
    emu_of = []
    run = asyncio.create_task(demo.demo(args, on_ready=lambda d, emu: (emu_of.append(emu), ready.set_result(d)),
                                        stop=stop))
    try:
        d = await asyncio.wait_for(asyncio.shield(ready), 60)
        await browser.open(d.url)
        await browser.wait_for(f"{counter('stat-truth')} > 50", timeout_s=40)  # tags join over LoRa first
        await browser.wait_for(f"{counter('stat-drawn')} === 3", timeout_s=30)
        # tags localized before they joined go on under their EUI-64: one row each, no addr-<n> left
        rows = await browser.wait_for(
            "(() => { const r = [...document.querySelectorAll('#tags tbody tr')].map(r => r.dataset.tag);"
            " return r.length === 3 && r.every(t => t.startsWith('70b3d5')) ? r : null; })()", timeout_s=20)
        assert sorted(rows) == sorted(f"{eui:016x}" for eui in emu_of[0].tags)
        errs = await browser.wait_for(
            "(() => { const e = [...document.querySelectorAll('#tags tbody tr td:last-child')]"
            ".map(td => td.textContent).filter(t => t.endsWith(' cm')); return e.length === 3 ? e : null; })()",
            timeout_s=20)
        assert all(float(e.split()[0]) < 50 for e in errs), errs  # the panel compares fixes with the truth
        assert await browser.evaluate("document.body.dataset.errors") == "0"
    finally:
        stop.set()
        await asyncio.wait_for(run, 30)
