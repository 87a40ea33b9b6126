"""``pip install .`` alone gives a working xrloc: every module of ``server`` and ``xrloc_core``
imports in a fresh virtualenv holding only the declared dependencies, and every third-party module
any of them imports (at module level or inside a function, as the benches do) is installed there.

The virtualenv is built in a temporary folder by this interpreter's pip from its cache, without
compiling byte code (about 40 s of CPU on the reference machine; marked ``install`` so that a quick
run can leave it out with ``-m 'not install'``; ``make test`` runs it).
"""

import ast
import json
import os
import pathlib
import subprocess
import sys
import tomllib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]
PACKAGES = ("server", "xrloc_core")
OWN_DISTRIBUTIONS = ("xrloc_client",)
EXTRA_ONLY = {"matplotlib": "eval", "tqdm": "eval"}
"""Imports that belong to an install extra (``pip install 'xrloc[eval]'``): a plain install may lack
them; the modules importing them must then fail with that import only (``xrloc eval`` says what to
install before it computes)."""
"""This repository's other distributions: the stream client (clients/python), which the benches use
and ``make venv`` installs beside xrloc; a user of the daemon needs neither."""

CHECK = r"""
import ast, importlib, importlib.util, json, pathlib, pkgutil, sys
out = {"failed": {}, "missing": {}, "modules": 0, "file": None}
for pkg in %(packages)r:
    root = importlib.import_module(pkg)
    out["file"] = out["file"] or root.__file__
    for m in pkgutil.walk_packages(root.__path__, pkg + "."):
        if m.name.endswith("__main__"):
            continue
        try:
            importlib.import_module(m.name)
            out["modules"] += 1
        except Exception as exc:
            out["failed"][m.name] = repr(exc)
    # every absolute import in the installed files, function-level ones included
    for path in pathlib.Path(root.__file__).parent.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                [node.module] if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module else []
            for name in names:
                top = name.split(".")[0]
                if top in sys.stdlib_module_names or top in %(packages)r or top in %(own)r:
                    continue
                if importlib.util.find_spec(top) is None:
                    out["missing"].setdefault(top, []).append(str(path.relative_to(path.parents[1])))
print(json.dumps(out))
"""


@pytest.mark.install
def test_every_module_imports_from_a_plain_pip_install(tmp_path):
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    py = venv / "bin" / "python"
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    r = subprocess.run([sys.executable, "-m", "pip", "--python", str(py), "install", "--quiet",
                        "--disable-pip-version-check", "--no-input", "--no-compile", str(ROOT)],
                       capture_output=True, text=True, timeout=900, env=env, cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    r = subprocess.run([str(py), "-c", CHECK % {"packages": PACKAGES, "own": OWN_DISTRIBUTIONS}], capture_output=True, text=True,
                       timeout=300, cwd=tmp_path, env=env | {"NUMBA_CACHE_DIR": str(tmp_path / "numba-cache")})
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert str(venv) in out["file"], out["file"]  # the installed package, not this checkout
    extra_missing = {m for m in out["missing"] if m in EXTRA_ONLY}
    failed = {name: err for name, err in out["failed"].items()
              if not any(f"No module named '{m}'" in err for m in extra_missing)}
    assert failed == {} and {m: v for m, v in out["missing"].items() if m not in EXTRA_ONLY} == {}, out
    extras = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["project"]["optional-dependencies"]
    for module, extra in EXTRA_ONLY.items():
        assert any(req.startswith(module) for req in extras[extra]), (module, extra)
    assert out["modules"] > 60
    r = subprocess.run([str(py), "-m", "server.cli", "--version"], capture_output=True, text=True, timeout=120,
                       cwd=tmp_path, env=env)
    assert r.returncode == 0 and r.stdout.startswith("xrloc "), r.stderr
