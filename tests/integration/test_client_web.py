"""The browser client module (/client/xrloc.js) and the offline API docs, in headless Chromium
against a live `xrloc demo`."""

import json
import urllib.request

import pytest

from tests.browser import CHROMIUM, OFFLINE_ARGS, Browser

pytestmark = pytest.mark.browser


@pytest.fixture
async def offline_browser(tmp_path):
    if CHROMIUM is None:
        pytest.fail("headless Chromium is needed (make test installs Debian's chromium)")
    b = Browser(str(tmp_path / "chromium-profile"), OFFLINE_ARGS)
    yield b
    await b.close()


async def test_module_clock_sync_frames_subscriptions_and_prediction(live_demo, offline_browser):
    b = offline_browser
    a = live_demo.tags[0]
    await b.open(live_demo.url)  # the viewer page, which imports the same module
    await b.wait_for("window.xrloc && window.xrloc.connected")
    await b.evaluate(f"""
        import("/client/xrloc.js").then((m) => {{
          const c = new m.XrlocClient(undefined, {{ frame: "unity", tags: ["{a}"] }});
          window.t = {{ c, fixes: [], tags: [], m }};
          c.addEventListener("location", (e) => window.t.fixes.push(e.detail));
          c.addEventListener("tag", (e) => window.t.tags.push(e.detail));
          c.connect();
          return true;
        }})""")
    await b.wait_for("window.t.fixes.length >= 30 && window.t.c.sync.count >= 3", timeout_s=30)
    r = await b.evaluate("""(() => {
        const c = window.t.c, f = window.t.fixes.at(-1);
        return { hello: c.hello.frame, tags: [...new Set(window.t.fixes.map((x) => x.tag))], f,
                 offset: c.clockOffsetUs, rtt: c.clockRttUs, tagZ: c.hello.array.room.tag_z,
                 coarse: c.hello.server_time_us - c.hello.receivedUs,
                 p: c.predict(f.tag, f.t_us + 50000), later: c.predict(f.tag, f.t_us + 5e6) };
    })()""")
    f = r["f"]
    assert r["hello"]["name"] == "unity" and r["tags"] == [a]
    assert f["pos"][1] == pytest.approx(r["tagZ"]) and len(f["cov"]) == 3 and f["quality"]["receivers"] == 6
    # the offset agrees with the hello's server time read on arrival (a coarse offset, late by one
    # trip, and the hello's trip can take far longer than a ping's on a loaded host): a wrong sign,
    # unit or clock would be seconds off
    assert abs(r["offset"] - r["coarse"]) <= r["rtt"] / 2 + 250_000, r
    assert r["p"] == pytest.approx([f["pos"][i] + 0.05 * f["vel"][i] for i in range(3)])
    assert r["later"] == pytest.approx([f["pos"][i] + 0.1 * f["vel"][i] for i in range(3)])  # capped
    # a subscribe through the module: all tags, Godot's frame
    rep = await b.evaluate("window.t.c.subscribe({ tags: null, frame: 'godot' })")
    assert rep["type"] == "subscribed" and rep["frame"] == "godot" and rep["tags"] is None
    await b.wait_for("new Set(window.t.fixes.slice(-40).map((x) => x.tag)).size === 3", timeout_s=20)
    err = await b.evaluate("window.t.c.subscribe({ frame: 'blender' }).then(() => 'ok', (e) => String(e))")
    assert "unknown_frame" in err
    assert await b.evaluate("document.body.dataset.errors") == "0"


async def test_api_docs_render_with_the_network_blocked(live_demo, offline_browser):
    with urllib.request.urlopen(live_demo.url + "openapi.json", timeout=5) as resp:
        spec = json.loads(resp.read())
    ops = sorted((method.upper(), path) for path, item in spec["paths"].items() for method in item)
    assert len(ops) > 15
    b = offline_browser
    await b.open(live_demo.url + "docs")
    shown = await b.wait_for(f"""(() => {{
        const rows = [...document.querySelectorAll('.opblock-summary')].map((s) => [
          s.querySelector('.opblock-summary-method')?.textContent.trim(),
          s.querySelector('.opblock-summary-path')?.getAttribute('data-path')]);
        return rows.length >= {len(ops)} ? rows : null;
    }})()""", timeout_s=30)
    assert sorted(map(tuple, shown)) == ops
    # everything the page loaded came from the daemon
    hosts = await b.evaluate("[...new Set(performance.getEntriesByType('resource').map((e) => new URL(e.name).host))]")
    assert hosts == [live_demo.url.split("/")[2]]
    # ReDoc as well, from the same package
    await b.evaluate("location.href = '/redoc'; true")
    n = await b.wait_for("""(() => { const n = document.querySelectorAll('[data-section-id^="operation/"]').length;
                                    return n > 0 && location.pathname === '/redoc' ? n : null; })()""", timeout_s=30)
    assert n == len(ops)
