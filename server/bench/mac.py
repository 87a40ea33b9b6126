"""``xrloc bench mac``: blink success and onboarding of static tags, with and without the MAC.

The room simulation runs in simulated time (minutes in seconds): tags blink, collide on the UWB air,
join over a half-duplex LoRa gateway (join rounds, batched accepts) and keep their slots through
time syncs; the same tags without the MAC blink unscheduled on their drifting crystals. Success is
per blink: heard by at least one receiver. With the MAC it is counted from the moment every tag has
joined (the steady state; ``success_all_pct`` includes onboarding). The figures come from
:func:`xrloc_core.sim.controller.mac_study`, which ``xrloc eval`` can call as well.

``--daemon-memory`` measures instead what 1000 tags cost the daemon in memory: the emulator plays
``--tags`` tags (default 1000) at ``--rate`` Hz (default 1) with extended reports (16-bit addresses)
onto the ptys, the daemon runs as ``xrloc serve`` in its own process, and its resident memory is
read once with the receivers silent (the baseline, same run) and again when every tag's filter is
tracking. The tags blink unscheduled (no MAC: onboarding 1000 tags takes 86 s, and the MAC's own
state is a few hundred bytes a tag); the daemon localizes each under its report address.
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--tags", type=int, default=None,
                        help="number of static tags (default 10; 1000 with --daemon-memory)")
    parser.add_argument("--rate", type=float, default=None,
                        help="blink rate of each tag, Hz (default 100; 1 with --daemon-memory)")
    parser.add_argument("--minutes", type=float, default=5.0, help="simulated minutes (default 5)")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--json", action="store_true", help="print one JSON object on the last line")
    parser.add_argument("--daemon-memory", action="store_true",
                        help="resident memory of the daemon holding --tags converged filters (default 1000 "
                             "tags at 1 Hz), beside the same daemon idle")


def bench_mac(tags: int, rate_hz: float, minutes: float, seed: int = 1) -> dict[str, Any]:
    """Both runs' figures, JSON-able: ``{"tags", "rate_hz", "minutes", "seed", "with": {...},
    "without": {...}, "wall_s"}``."""
    from xrloc_core.sim.controller import mac_study

    if tags < 1 or rate_hz <= 0 or minutes <= 0:
        raise ValueError("--tags, --rate and --minutes must be positive")
    duration = minutes * 60.0
    t0 = time.perf_counter()
    on = mac_study(tags, rate_hz, duration, mac=True, seed=seed)
    t1 = time.perf_counter()
    off = mac_study(tags, rate_hz, duration, mac=False, seed=seed)
    t2 = time.perf_counter()
    with_ = on.summary()
    with_["onboarding"] = on.onboarding
    with_["lora"] = on.lora
    return {"tags": tags, "rate_hz": rate_hz, "minutes": minutes, "seed": seed,
            "with": with_, "without": off.summary(),
            "wall_s": {"with": round(t1 - t0, 2), "without": round(t2 - t1, 2)}}


def _pct(v: Any) -> str:
    return "-" if v is None else f"{v:.2f} %"


MEMORY_TARGET_MB = 150.0
"""What 1000 converged tags may add to the daemon's resident memory (a TV SoC has little to spare)."""
MEMORY_TAGS = 1000
MEMORY_RATE_HZ = 1.0
CONVERGED_SHARE = 0.98
"""Tags that must be tracking before the memory is read (a few may still be converging)."""
MEMORY_TIMEOUT_S = 180.0


def _rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status", encoding="ascii") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


async def _daemon_memory(tags: int, rate_hz: float, seed: int) -> dict[str, Any]:
    import asyncio
    import os
    import subprocess
    import sys
    import tempfile

    import httpx

    from xrloc_core.errors import XrlocError
    from xrloc_core.sim.scenario import Scenario

    from ..emulator import Emulator, EmulatorOptions

    with tempfile.TemporaryDirectory(prefix="xrloc-bench-memory-") as run_dir:
        emu = Emulator(EmulatorOptions(
            scenario=Scenario(n_tags=tags, rate_hz=rate_hz, trajectory="static", mac=False, seed=seed,
                              address_bits=16),
            reports="extended", run_dir=run_dir, truth_port=None, server_port=0,
            state_dir=os.path.join(run_dir, "state")))
        await emu.start()
        for i in range(len(emu.receivers)):
            emu.silence(i, 1e9)
        log = open(os.path.join(run_dir, "daemon.log"), "w", encoding="utf-8")
        proc = subprocess.Popen([sys.executable, "-m", "server.cli", "serve", "--config", emu.config_path],
                                stdout=subprocess.PIPE, stderr=log, text=True)
        try:
            line = await asyncio.wait_for(asyncio.to_thread(proc.stdout.readline), MEMORY_TIMEOUT_S)
            if "serving on" not in line:
                raise XrlocError(f"the daemon did not start: {line!r} (see {log.name})")
            url = line.split("serving on ")[1].split()[0]
            async with httpx.AsyncClient(base_url=url, timeout=10.0) as http:
                await http.get("/v1/status")
                await asyncio.sleep(2.0)
                idle = _rss_mb(proc.pid)
                for i in range(len(emu.receivers)):
                    emu.silence(i, 0.0)
                t0 = time.monotonic()
                while True:
                    await asyncio.sleep(1.0)
                    p = (await http.get("/v1/status")).json()["pipeline"]
                    tracking = p["filter_states"].get("tracking", 0)
                    if tracking >= CONVERGED_SHARE * tags or time.monotonic() - t0 > MEMORY_TIMEOUT_S:
                        break
                converge_s = time.monotonic() - t0
                full = _rss_mb(proc.pid)
        except (OSError, httpx.HTTPError) as exc:
            log.flush()
            with open(log.name, encoding="utf-8", errors="replace") as fh:
                raise XrlocError(f"the daemon failed ({exc}); its log ends:\n{fh.read()[-3000:]}") from None
        finally:
            proc.terminate()
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
            log.close()
            await emu.stop()
    added = full - idle
    return {"tags": tags, "rate_hz": rate_hz, "rss_idle_mb": round(idle, 1), "rss_mb": round(full, 1),
            "added_mb": round(added, 1), "per_tag_kb": round(added * 1024 / tags, 1), "filters": p["filters"],
            "tracking": tracking, "converge_s": round(converge_s, 1), "target_added_mb": MEMORY_TARGET_MB}


def run_daemon_memory(args: argparse.Namespace) -> int:
    import asyncio

    tags = MEMORY_TAGS if args.tags is None else args.tags
    rate = MEMORY_RATE_HZ if args.rate is None else args.rate
    if not 1 <= tags <= 1000 or not 0 < rate <= 1000 or tags * rate > 1000:
        print(f"xrloc bench mac: --tags x --rate must fit the superframe's 1000 blinks/s, 1..1000 tags "
              f"(got {tags} x {rate:g})")
        return 2
    r = asyncio.run(_daemon_memory(tags, rate, args.seed))
    print(f"xrloc bench mac --daemon-memory: {r['tags']} tags x {r['rate_hz']:g} Hz, extended reports, "
          f"daemon in its own process")
    print(f"  daemon idle (receivers silent)   {r['rss_idle_mb']:8.1f} MB resident")
    print(f"  with {r['tracking']} of {r['tags']} filters tracking {r['rss_mb']:8.1f} MB "
          f"(+{r['added_mb']:.1f} MB, {r['per_tag_kb']:.1f} kB a tag; {r['converge_s']:g} s to converge)")
    print(f"  target: 1000 tags add at most {MEMORY_TARGET_MB:g} MB")
    if args.json:
        print(json.dumps(r))
    return 0


def run(args: argparse.Namespace) -> int:
    if getattr(args, "daemon_memory", False):
        return run_daemon_memory(args)
    try:
        r = bench_mac(10 if args.tags is None else args.tags, 100.0 if args.rate is None else args.rate,
                      args.minutes, args.seed)
    except ValueError as exc:
        print(f"xrloc bench mac: {exc}")
        return 2
    w, wo = r["with"], r["without"]
    ob = w["onboarding"]
    print(f"xrloc bench mac: {r['tags']} static tags x {r['rate_hz']:g} Hz, {r['minutes']:g} simulated minutes, "
          f"seed {r['seed']}")
    print(f"  with the MAC     success {_pct(w['success_pct'])} once all had joined "
          f"({_pct(w['success_all_pct'])} from power-on); per tag {_pct(w.get('per_tag_min_pct'))} .. "
          f"{_pct(w.get('per_tag_max_pct'))}")
    print(f"                   joined {w['joined']} of {r['tags']}: p95 {w['join_s_p95']} s, last {w['join_s_max']} s "
          f"({ob.get('rounds', 0)} join rounds, {ob.get('accepts', 0)} accepts, {ob.get('repeats', 0)} repeats)")
    print(f"  without the MAC  success {_pct(wo['success_pct'])}; per tag {_pct(wo.get('per_tag_min_pct'))} .. "
          f"{_pct(wo.get('per_tag_max_pct'))}")
    print(f"  simulated in {r['wall_s']['with']} s + {r['wall_s']['without']} s of wall time")
    if args.json:
        print(json.dumps(r))
    return 0
