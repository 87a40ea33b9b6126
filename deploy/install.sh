#!/bin/sh
# Install xrloc as a system service on Debian/Ubuntu: a dedicated user, a virtualenv in
# /opt/xrloc, the example config, the udev rules and the systemd unit. Run as root from a checkout:
#   sudo deploy/install.sh
# Re-running upgrades the code and keeps /etc/xrloc and /var/lib/xrloc.
set -eu

SRC=$(cd "$(dirname "$0")/.." && pwd)
PREFIX=/opt/xrloc
PY=${PYTHON:-python3}

if [ "$(id -u)" -ne 0 ]; then
    echo "install.sh: run as root (sudo $0)" >&2
    exit 1
fi
"$PY" -c 'import sys; sys.exit(sys.version_info < (3, 11))' || {
    echo "install.sh: xrloc needs Python 3.11 or newer" >&2; exit 1; }
"$PY" -m venv --help >/dev/null 2>&1 || apt-get install -y python3-venv

if ! id xrloc >/dev/null 2>&1; then
    useradd --system --home-dir /var/lib/xrloc --no-create-home --shell /usr/sbin/nologin \
        --groups dialout xrloc
fi

install -d -m 0755 "$PREFIX"
rm -rf "$PREFIX/src"
cp -a "$SRC" "$PREFIX/src"
rm -rf "$PREFIX/src/.venv" "$PREFIX/src/.git"
[ -d "$PREFIX/venv" ] || "$PY" -m venv "$PREFIX/venv"
"$PREFIX/venv/bin/pip" install -q --upgrade pip
"$PREFIX/venv/bin/pip" install -q "$PREFIX/src"
install -d -m 0755 "$PREFIX/docs"
cp -a "$SRC/docs/." "$PREFIX/docs/"

install -d -m 0755 /etc/xrloc
[ -f /etc/xrloc/xrloc.toml ] || install -m 0644 "$SRC/deploy/xrloc.toml" /etc/xrloc/xrloc.toml
if [ ! -f /etc/xrloc/xrloc.env ]; then
    umask 077
    printf '# XRLOC_API_TOKEN=change-me\n' > /etc/xrloc/xrloc.env
fi

install -m 0644 "$SRC/deploy/99-xrloc.rules" /etc/udev/rules.d/99-xrloc.rules
if command -v udevadm >/dev/null 2>&1; then
    udevadm control --reload || true
    udevadm trigger --subsystem-match=tty || true
fi

install -m 0644 "$SRC/deploy/xrloc.service" /etc/systemd/system/xrloc.service
systemctl daemon-reload
echo "installed. Edit /etc/xrloc/xrloc.toml (receiver ports, array), then:"
echo "  systemctl enable --now xrloc && journalctl -u xrloc -f"
