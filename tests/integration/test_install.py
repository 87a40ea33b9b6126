"""deploy/install.sh in a scratch root (``--root``): the user, the code and its virtualenv, the
generated root-only token, a second run that keeps token, config and state, uninstall and purge;
the host's /etc and /opt are never touched. The virtualenv step runs pip for real (xrloc itself,
``--no-deps``: its build backend comes from the package index)."""

import os
import pathlib
import shutil
import stat
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[2]
INSTALL = ROOT / "deploy" / "install.sh"
AS_ROOT = os.geteuid() == 0


def scratch_root(tmp_path) -> pathlib.Path:
    """A tree with the account files of a fresh Debian system: root, and the dialout group."""
    r = tmp_path / "root"
    (r / "etc").mkdir(parents=True)
    (r / "etc" / "passwd").write_text("root:x:0:0:root:/root:/bin/bash\n", encoding="utf-8")
    (r / "etc" / "group").write_text("root:x:0:\ndialout:x:20:\n", encoding="utf-8")
    (r / "etc" / "shadow").write_text("root:*:19000:0:99999:7:::\n", encoding="utf-8")
    (r / "etc" / "gshadow").write_text("root:*::\ndialout:*::\n", encoding="utf-8")
    for f in ("shadow", "gshadow"):
        os.chmod(r / "etc" / f, 0o600)
    return r


def install(root: pathlib.Path, tmp_path, *args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHON": sys.executable, "PIP_CACHE_DIR": str(tmp_path / "pip-cache")}
    env.pop("DESTDIR", None)
    r = subprocess.run(["sh", str(INSTALL), "--root", str(root), "--pip-args", "--no-deps", *args],
                       capture_output=True, text=True, timeout=300, env=env)
    assert r.returncode == 0, r.stdout + r.stderr
    return r


def host_fingerprint() -> dict[str, object]:
    """What an install on this host would change: it must stay as it is."""
    return {p: (os.path.exists(p) and os.stat(p).st_mtime_ns) for p in
            ("/etc/xrloc", "/opt/xrloc", "/etc/systemd/system/xrloc.service", "/etc/udev/rules.d/99-xrloc.rules",
             "/etc/passwd", "/etc/group", "/var/lib/xrloc", "/var/cache/xrloc")}


def test_install_twice_keeps_token_config_and_state_then_uninstall_and_purge(tmp_path):
    host = host_fingerprint()
    r = scratch_root(tmp_path)
    etc = r / "etc" / "xrloc"

    out = install(r, tmp_path).stdout
    token = etc / "api-token"
    st = token.stat()
    assert stat.S_IMODE(st.st_mode) == 0o600 and (not AS_ROOT or (st.st_uid, st.st_gid) == (0, 0))
    secret = token.read_text(encoding="utf-8").strip()
    assert len(secret) >= 40 and secret not in out  # 32 random bytes; printed is where, never what
    assert f"generated the API token in {token}" in out and "Authorization: Bearer" in out
    assert (r / "opt/xrloc/venv/bin/xrloc").read_text(encoding="utf-8").startswith(f"#!{r}/opt/xrloc/venv/bin/python")
    assert not list((r / "opt/xrloc/src").glob(".venv")) and not (r / "opt/xrloc/src/.git").exists()
    unit = (r / "etc/systemd/system/xrloc.service").read_text(encoding="utf-8")
    assert unit == (ROOT / "deploy/xrloc.service").read_text(encoding="utf-8")  # the default prefix
    assert (r / "etc/udev/rules.d/99-xrloc.rules").exists() and (etc / "xrloc.toml").exists()
    if AS_ROOT:
        passwd = (r / "etc/passwd").read_text(encoding="utf-8")
        assert "xrloc:x:" in passwd and ":/usr/sbin/nologin" in passwd
        assert "dialout:x:20:xrloc" in (r / "etc/group").read_text(encoding="utf-8")

    # the operator edits the config; the daemon has state; then the code is installed again
    (etc / "xrloc.toml").write_text((etc / "xrloc.toml").read_text(encoding="utf-8") + "# edited\n", encoding="utf-8")
    state = r / "var/lib/xrloc"
    state.mkdir(parents=True)
    (state / "xrloc.sqlite3").write_bytes(b"tags and slots")
    out = install(r, tmp_path).stdout
    assert token.read_text(encoding="utf-8").strip() == secret and f"kept the API token in {token}" in out
    assert (etc / "xrloc.toml").read_text(encoding="utf-8").endswith("# edited\n")
    assert (state / "xrloc.sqlite3").read_bytes() == b"tags and slots"
    assert "is up to date" in out  # an unchanged checkout leaves the virtualenv alone
    if AS_ROOT:
        lines = (r / "etc/passwd").read_text(encoding="utf-8").splitlines()
        assert sum(ln.startswith("xrloc:") for ln in lines) == 1

    if shutil.which("systemd-analyze"):  # the unit as installed, its command resolved in the scratch tree
        check = tmp_path / "xrloc.service"
        check.write_text(unit.replace("ExecStart=/opt/xrloc", f"ExecStart={r}/opt/xrloc"), encoding="utf-8")
        v = subprocess.run(["systemd-analyze", "verify", str(check)], capture_output=True, text=True, timeout=60)
        assert v.returncode == 0 and not (v.stdout + v.stderr).strip(), v.stdout + v.stderr

    out = install(r, tmp_path, "--uninstall").stdout
    assert not (r / "opt/xrloc").exists() and not (r / "etc/systemd/system/xrloc.service").exists()
    assert not (r / "etc/udev/rules.d/99-xrloc.rules").exists()
    assert token.read_text(encoding="utf-8").strip() == secret and (state / "xrloc.sqlite3").exists()
    assert "--purge" in out

    install(r, tmp_path, "--uninstall", "--purge")
    assert not etc.exists() and not state.exists()
    if AS_ROOT:
        assert "xrloc" not in (r / "etc/passwd").read_text(encoding="utf-8")
    assert host_fingerprint() == host


def test_install_refuses_nonsense_before_touching_anything(tmp_path):
    r = tmp_path / "root"
    for args, words in ((["--prefix", "relative/dir"], "absolute"), (["--purge"], "--uninstall"),
                        (["--colour"], "unknown option")):
        p = subprocess.run(["sh", str(INSTALL), "--root", str(r), *args], capture_output=True, text=True, timeout=60)
        assert p.returncode == 2 and words in p.stderr, (args, p.stderr)
    assert not list(r.rglob("*"))

