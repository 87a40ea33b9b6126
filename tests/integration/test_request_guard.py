"""What reaches no route: foreign origins, writes that are not JSON, bodies over the limit; and reads
that change nothing. Against a real daemon on ptys, with httpx, websockets and a real browser."""

import asyncio
import functools
import http.server
import json
import threading

import httpx
import pytest
import websockets

from server.daemon import Daemon
from server.guard import OriginPolicy, normalise_origin
from tests.conftest import daemon_config
from tests.integration.test_viewer import CHROMIUM, Browser

TOKEN = "guard-t0ken"
LIMIT = 64 * 1024


@pytest.fixture
async def open_daemon(pty_receivers, tmp_path):
    """No token (a developer's daemon, the case a web page attacks), a small body limit."""
    d = Daemon(daemon_config(pty_receivers.paths, tmp_path / "state",
                             extra={"server": {"port": 0, "state_dir": str(tmp_path / "state"),
                                               "max_body_bytes": LIMIT,
                                               "allowed_origins": ["https://xr.example"]}}))
    await d.start()
    yield d
    await d.stop()


def test_origins_are_compared_normalised_and_the_daemons_own_are_allowed():
    assert normalise_origin("HTTP://TV.Local:8000/") == "http://tv.local:8000"
    assert normalise_origin("https://xr.example") == "https://xr.example:443"
    assert normalise_origin("http://[::1]:8000") == "http://[::1]:8000"
    assert normalise_origin("null") == "null"
    for bad in ("ftp://x", "http://", "http://a/b", "http://a:99999", "javascript:alert(1)"):
        assert normalise_origin(bad) is None, bad
    p = OriginPolicy(["https://xr.example"], host="127.0.0.1")
    on_loopback = ("127.0.0.1", 8000)
    for ok in ("http://127.0.0.1:8000", "http://localhost:8000", "http://[::1]:8000", "https://xr.example", None):
        assert p.allows(ok, on_loopback), ok
    for foreign in ("http://127.0.0.1:8001", "https://127.0.0.1:8000", "http://evil.example:8000", "null",
                    "https://xr.example:8443", "not an origin"):
        assert not p.allows(foreign, on_loopback), foreign
    # on the LAN the daemon's own origin is the address the browser connected to; a name that only
    # resolves here (DNS rebinding) is still foreign, and localhost is not this host
    lan = ("192.168.1.20", 8000)
    assert p.allows("http://192.168.1.20:8000", lan)
    assert not p.allows("http://rebind.example:8000", lan) and not p.allows("http://localhost:8000", lan)
    assert OriginPolicy(["*"]).allows("http://anything.example", lan)


async def test_bodies_over_the_limit_are_refused_before_parsing(open_daemon):
    d = open_daemon
    big = json.dumps({"name": "x" * (2 * LIMIT)}).encode()
    async with httpx.AsyncClient(base_url=d.url, timeout=10.0) as c:
        r = await c.post("/v1/calibration/sessions", content=big, headers={"content-type": "application/json"})
        assert r.status_code == 413 and r.json()["error"] == "payload_too_large", r.text
        assert str(LIMIT) in r.json()["message"]

        async def chunks(data: bytes, n: int = 8192):
            for i in range(0, len(data), n):
                yield data[i:i + n]

        # no Content-Length (chunked): counted as it arrives
        r = await c.post("/v1/calibration/sessions", content=chunks(big), headers={"content-type": "application/json"})
        assert r.status_code == 413 and r.json()["error"] == "payload_too_large", r.text
        assert (await c.get("/v1/calibration/sessions")).json() == []  # nothing got through
        small = json.dumps({"name": "chunked"}).encode()
        r = await c.post("/v1/calibration/sessions", content=chunks(small, 5), headers={"content-type": "application/json"})
        assert r.status_code == 201 and r.json()["name"] == "chunked", r.text
        assert (await c.get("/v1/status")).status_code == 200  # and the daemon carries on


async def test_writes_must_be_json_and_from_an_allowed_origin(open_daemon):
    d = open_daemon
    own = d.url.rstrip("/")
    async with httpx.AsyncClient(base_url=d.url, timeout=5.0) as c:
        # what a page may send to any site without a CORS preflight: refused, nothing created
        for kw in ({"data": {"name": "x"}}, {"content": b'{"name": "x"}', "headers": {"content-type": "text/plain"}},
                   {}):
            r = await c.post("/v1/calibration/sessions", **kw)
            assert r.status_code == 415 and r.json()["error"] == "unsupported_media_type", (kw, r.text)
        r = await c.post("/v1/calibration/sessions", json={}, headers={"origin": "http://evil.example"})
        assert r.status_code == 403 and r.json()["error"] == "forbidden_origin"
        r = await c.delete("/v1/calibration/sessions/1", headers={"origin": "null"})
        assert r.status_code == 403
        assert (await c.get("/v1/calibration/sessions")).json() == []
        # the daemon's own origin (its viewer), a configured one, and programs that send none
        for origin in (own, own.replace("127.0.0.1", "localhost"), "https://xr.example", None):
            r = await c.post("/v1/calibration/sessions", json={"name": str(origin)},
                             headers={} if origin is None else {"origin": origin})
            assert r.status_code == 201, (origin, r.text)
        # a configured origin's page gets its preflight answered
        r = await c.options("/v1/tags", headers={"origin": "https://xr.example", "access-control-request-method": "POST",
                                                 "access-control-request-headers": "content-type,authorization"})
        assert r.status_code == 200 and r.headers["access-control-allow-origin"] == "https://xr.example"
        r = await c.options("/v1/tags", headers={"origin": "http://evil.example", "access-control-request-method": "POST"})
        assert "access-control-allow-origin" not in r.headers


async def test_the_token_is_checked_before_the_body_is_read(pty_receivers, tmp_path):
    d = Daemon(daemon_config(pty_receivers.paths, tmp_path / "state", token=TOKEN))
    await d.start()
    try:
        big = b"{" + b" " * (4 << 20) + b"}"  # over the default limit too: the token comes first
        async with httpx.AsyncClient(base_url=d.url, timeout=10.0) as c:
            r = await c.post("/v1/tags", content=big, headers={"content-type": "application/json"})
            assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
            assert "/etc/xrloc/api-token" in r.json()["message"]
            r = await c.post("/v1/tags", json={"id": "70b3d5499a1c0001"}, headers={"authorization": f"Bearer {TOKEN}"})
            assert r.status_code == 201
    finally:
        await d.stop()


async def test_the_stream_refuses_a_foreign_origin_at_the_handshake(open_daemon):
    d = open_daemon
    url = d.url.replace("http", "ws") + "v1/stream"
    with pytest.raises(websockets.InvalidStatus) as e:
        await websockets.connect(url, origin="http://evil.example")
    assert e.value.response.status_code == 403
    for origin in (d.url.rstrip("/"), "https://xr.example", None):
        async with websockets.connect(url, origin=origin) as ws:
            assert json.loads(await ws.recv())["type"] == "hello"


async def test_reads_under_calibration_open_nothing_and_start_nothing(open_daemon, tmp_path):
    d = open_daemon
    db = tmp_path / "state" / "calibration.sqlite3"
    async with httpx.AsyncClient(base_url=d.url, timeout=5.0) as c:
        assert (await c.get("/v1/calibration")).json()["versions"] == []
        assert (await c.get("/v1/calibration/sessions")).json() == []
        assert (await c.get("/v1/calibration/sessions/1")).status_code == 404
        assert (await c.get("/v1/calibration/versions/1")).status_code == 404
        assert not db.exists() and "xrloc:calibration-capture" not in d.tasks.names()
        assert d.calibration.db is None and d.calibration.measurement_received not in d.pipeline.taps
        assert (await c.post("/v1/calibration/sessions", json={})).status_code == 201  # a write does
        assert db.exists() and "xrloc:calibration-capture" in d.tasks.names()


# -- a real browser on a foreign page ---------------------------------------------------------------

EVIL_PAGE = """<!doctype html><html><body>
<form id="f" method="POST" action="{api}/v1/calibration/sessions" enctype="text/plain" target="sink">
  <input name='{{"name": "form", "x": "' value='"}}'></form>
<iframe name="sink"></iframe>
<script>
window.results = {{}};
document.getElementById("f").submit();
const tries = [
  fetch("{api}/v1/calibration/sessions", {{method: "POST", mode: "no-cors", body: "{{}}"}}),
  fetch("{api}/v1/calibration/sessions", {{method: "POST", mode: "no-cors",
        headers: {{"Content-Type": "text/plain"}}, body: '{{"name": "fetch"}}'}}),
  fetch("{api}/v1/calibration/sessions", {{method: "POST", headers: {{"Content-Type": "application/json"}},
        body: '{{"name": "preflighted"}}'}}),
];
Promise.allSettled(tries).then((r) => {{ window.results.fetches = r.map((x) => x.status); }});
const ws = new WebSocket("{ws}/v1/stream");
ws.onmessage = () => {{ window.results.ws = "read the stream"; }};
ws.onclose = () => {{ window.results.ws = window.results.ws || "refused"; }};
</script></body></html>"""


@pytest.mark.browser
async def test_a_foreign_page_in_a_browser_can_neither_write_nor_read_the_stream(open_daemon, tmp_path):
    if CHROMIUM is None:
        pytest.fail("headless Chromium is needed (make test installs Debian's chromium)")
    d = open_daemon
    site = tmp_path / "evil"
    site.mkdir()
    api = d.url.rstrip("/")
    (site / "index.html").write_text(EVIL_PAGE.format(api=api, ws=api.replace("http", "ws")), encoding="utf-8")
    handler = functools.partial(QuietHandler, directory=str(site))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    b = Browser(str(tmp_path / "chromium-profile"))
    try:
        # another origin: the same address on another port, as any site the user visits would be
        await b.open(f"http://127.0.0.1:{server.server_address[1]}/")
        await b.wait_for("window.results && window.results.fetches && window.results.ws")
        results = await b.evaluate("JSON.stringify(window.results)")
        await asyncio.sleep(0.3)  # let the form's navigation land, if it were going to
        async with httpx.AsyncClient(base_url=d.url, timeout=5.0) as c:
            sessions = (await c.get("/v1/calibration/sessions")).json()
    finally:
        await b.close()
        server.shutdown()
        server.server_close()
    assert sessions == [], sessions
    assert json.loads(results)["ws"] == "refused", results


class QuietHandler(http.server.SimpleHTTPRequestHandler):
    def log_message(self, *args):
        pass
