"""The C# client (clients/unity) built with Mono's mcs and run against a live `xrloc demo`: its
console test checks the hello, fixes in the Unity frame, clock sync, prediction, subscriptions and
the XrlocTracker MonoBehaviour (on UnityEngine stubs)."""

import os
import pathlib
import shutil
import subprocess

import pytest

UNITY = pathlib.Path(__file__).resolve().parents[2] / "clients" / "unity"


def test_csharp_client_against_the_live_demo(live_demo, tmp_path):
    if shutil.which("mcs") is None or shutil.which("mono") is None:
        pytest.fail("Mono is needed for the C# client test (make test installs Debian's mono-mcs and mono-runtime)")
    env = {**os.environ, "XRLOC_URL": live_demo.stream}
    r = subprocess.run(["make", "-s", "-C", str(UNITY), "test", f"BUILD={tmp_path / 'build'}"], env=env,
                       capture_output=True, text=True, timeout=240)
    out = r.stdout + r.stderr
    assert r.returncode == 0, out
    assert "0 failed" in out and "FAIL" not in out, out
