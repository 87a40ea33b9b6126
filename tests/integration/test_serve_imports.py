"""``xrloc serve`` runs on the production modules only: a fresh interpreter starts it as the command
line does, serves a few requests, stops it, and no module of the emulator, the benches, the demo
wiring or the simulated room was ever imported."""

import json
import subprocess
import sys

from xrloc_core.geometry import paper_setup, setup_to_toml

PROBE = r"""
import asyncio, json, sys, urllib.request
from server.cli import build_parser

argv = ["serve", "--config", sys.argv[1], "--port", "0"]
args = build_parser(argv).parse_args(argv)  # imports the serve command's module, as `xrloc serve` does
from server import serve

config = serve.apply_overrides(serve.load_config(args.config), args)
seen = {}

async def main():
    stop = asyncio.Event()

    def ready(d):
        async def requests():
            for path in ("v1/status", "metrics", "v1/calibration", "v1/tags", "v1/array"):
                await asyncio.to_thread(lambda: urllib.request.urlopen(d.url + path, timeout=10).read())
            stop.set()
        d.tasks.spawn("probe", requests())

    await serve.run_until_signalled(serve.Daemon(config), ready, stop)

asyncio.run(main())
print(json.dumps(sorted(sys.modules)))
"""

NOT_SERVED = ("server.emulator", "server.bench", "server.demo", "server.calibration_demo", "xrloc_core.sim",
              "server.eval", "xrloc_core.evaluation", "matplotlib", "tqdm")


def test_serve_imports_no_emulator_bench_or_demo_module(tmp_path):
    cfg = tmp_path / "xrloc.toml"
    cfg.write_text(setup_to_toml(paper_setup())
                   + "".join(f'[[receivers]]\nport = "{tmp_path}/rx{i}"\n' for i in range(6))
                   + f'[server]\nstate_dir = "{tmp_path}/state"\n', encoding="utf-8")
    r = subprocess.run([sys.executable, "-c", PROBE, str(cfg)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    modules = json.loads(r.stdout.splitlines()[-1])
    # it really ran the daemon, its web stack and the services behind the routes asked for
    assert {"server.serve", "server.daemon", "server.api", "server.web", "server.calibration_service",
            "server.exposition", "uvicorn", "xrloc_core.filter"} <= set(modules)
    leaked = [m for m in modules if m.startswith(NOT_SERVED)]
    assert not leaked, leaked
