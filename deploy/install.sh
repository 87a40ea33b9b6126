#!/bin/sh
# Install xrloc as a system service on Debian/Ubuntu, from a checkout:
#   sudo deploy/install.sh                 install, or upgrade the code (config, token and state kept)
#   sudo deploy/install.sh --uninstall     remove the code, the unit and the udev rules (config,
#                                          token and state kept)
#   sudo deploy/install.sh --uninstall --purge   also the config, the token, the state, the cache and
#                                          the xrloc user
# Options:
#   --prefix DIR     where the code and its virtualenv go (default /opt/xrloc)
#   --root DIR       install into the tree at DIR as if it were / (an image being built, a test);
#                    steps that act on the running system (systemctl, udevadm) are skipped
#   --pip-args ARGS  extra arguments for pip, e.g. "--no-index --find-links /media/usb/wheels" on a
#                    host without internet
# What it does: the xrloc system user (in dialout), the code and a virtualenv in the prefix, the
# example /etc/xrloc/xrloc.toml, a generated API token in the root-only /etc/xrloc/api-token (the
# unit hands it to the daemon as a credential), the udev rules and the systemd unit. See
# docs/daemon.md, "The service".
set -eu

SRC=$(cd "$(dirname "$0")/.." && pwd)
PY=${PYTHON:-python3}
PREFIX=/opt/xrloc
ROOT=${DESTDIR:-}
PIP_ARGS=
ACTION=install
PURGE=no

usage() { sed -n '2,17p' "$0" | sed 's/^# \{0,1\}//'; exit "${1:-0}"; }
while [ $# -gt 0 ]; do
    case "$1" in
        --prefix) PREFIX=${2:?--prefix needs a directory}; shift 2 ;;
        --prefix=*) PREFIX=${1#*=}; shift ;;
        --root) ROOT=${2:?--root needs a directory}; shift 2 ;;
        --root=*) ROOT=${1#*=}; shift ;;
        --pip-args) PIP_ARGS=${2?--pip-args needs a value}; shift 2 ;;
        --pip-args=*) PIP_ARGS=${1#*=}; shift ;;
        --uninstall) ACTION=uninstall; shift ;;
        --purge) PURGE=yes; shift ;;
        -h|--help) usage 0 ;;
        *) echo "install.sh: unknown option $1 (try --help)" >&2; exit 2 ;;
    esac
done
case "$PREFIX" in /*) ;; *) echo "install.sh: --prefix must be an absolute path" >&2; exit 2 ;; esac
if [ "$PURGE" = yes ] && [ "$ACTION" != uninstall ]; then
    echo "install.sh: --purge goes with --uninstall" >&2
    exit 2
fi
if [ -n "$ROOT" ]; then
    ROOT=$(mkdir -p "$ROOT" && cd "$ROOT" && pwd)
    [ "$ROOT" = / ] && ROOT=
fi

IS_ROOT=no
[ "$(id -u)" -eq 0 ] && IS_ROOT=yes
if [ "$IS_ROOT" = no ] && [ -z "$ROOT" ]; then
    echo "install.sh: run as root (sudo $0)" >&2
    exit 1
fi
# the running system's service manager and udev, unless installing into another tree
LIVE=no
[ -z "$ROOT" ] && LIVE=yes
SYSTEMD=no
[ "$LIVE" = yes ] && [ -d /run/systemd/system ] && command -v systemctl >/dev/null 2>&1 && SYSTEMD=yes

DEST=$ROOT$PREFIX
ETC=$ROOT/etc/xrloc
TOKEN=$ETC/api-token
UNIT=$ROOT/etc/systemd/system/xrloc.service
RULES=$ROOT/etc/udev/rules.d/99-xrloc.rules
STATE=$ROOT/var/lib/xrloc
CACHE=$ROOT/var/cache/xrloc

have_user() {
    if [ -n "$ROOT" ]; then grep -q '^xrloc:' "$ROOT/etc/passwd" 2>/dev/null; else id xrloc >/dev/null 2>&1; fi
}

if [ "$ACTION" = uninstall ]; then
    if [ "$SYSTEMD" = yes ]; then
        systemctl disable --now xrloc.service 2>/dev/null || true
    fi
    rm -f "$UNIT" "$RULES"
    rm -rf "$DEST"
    [ "$SYSTEMD" = yes ] && systemctl daemon-reload
    [ "$LIVE" = yes ] && command -v udevadm >/dev/null 2>&1 && { udevadm control --reload || true; }
    if [ "$PURGE" = yes ]; then
        rm -rf "$ETC" "$STATE" "$CACHE"
        if have_user && [ "$IS_ROOT" = yes ]; then
            if [ -n "$ROOT" ]; then userdel --prefix "$ROOT" xrloc; else userdel xrloc; fi
        fi
        echo "xrloc removed, with its configuration, API token, state and user."
    else
        echo "xrloc removed. Kept: $ETC (configuration, API token) and $STATE (tags, slots,"
        echo "calibrations); $0 --uninstall --purge removes them too."
    fi
    exit 0
fi

"$PY" -c 'import sys; sys.exit(sys.version_info < (3, 11))' || {
    echo "install.sh: xrloc needs Python 3.11 or newer ($PY)" >&2; exit 1; }
if ! "$PY" -m venv --help >/dev/null 2>&1; then
    [ "$LIVE" = yes ] || { echo "install.sh: $PY has no venv module" >&2; exit 1; }
    apt-get install -y python3-venv
fi

# the service user, in dialout for the serial devices
if ! have_user; then
    if [ "$IS_ROOT" = no ]; then
        echo "install.sh: not root: the xrloc user is not created in $ROOT/etc/passwd"
    elif [ -n "$ROOT" ] && [ ! -f "$ROOT/etc/passwd" ]; then
        echo "install.sh: $ROOT has no etc/passwd: the xrloc user is not created"
    else
        set -- --system --user-group --home-dir /var/lib/xrloc --no-create-home \
            --shell /usr/sbin/nologin --groups dialout xrloc
        if [ -n "$ROOT" ]; then useradd --prefix "$ROOT" "$@"; else useradd "$@"; fi
    fi
fi

# the code (without the checkout's virtualenv, git history and caches) and its virtualenv; an
# unchanged checkout leaves an installed virtualenv as it is
install -d -m 0755 "$DEST"
rm -rf "$DEST/src.new"
mkdir "$DEST/src.new"
tar -C "$SRC" --exclude=./.venv --exclude=./.git --exclude=./build --exclude='*.egg-info' \
    --exclude=__pycache__ --exclude=./.pytest_cache --exclude=./.hypothesis -cf - . | tar -C "$DEST/src.new" -xf -
if [ -x "$DEST/venv/bin/xrloc" ] && [ -d "$DEST/src" ] && \
        diff -rq -x build -x '*.egg-info' -x __pycache__ "$DEST/src" "$DEST/src.new" >/dev/null 2>&1; then
    rm -rf "$DEST/src.new"
    echo "xrloc in $DEST is up to date"
else
    rm -rf "$DEST/src"
    mv "$DEST/src.new" "$DEST/src"
    [ -x "$DEST/venv/bin/python" ] || "$PY" -m venv "$DEST/venv"
    # shellcheck disable=SC2086  # PIP_ARGS is a list of arguments
    "$DEST/venv/bin/python" -m pip install -q --disable-pip-version-check $PIP_ARGS "$DEST/src"
    echo "installed xrloc in $DEST"
fi
install -d -m 0755 "$DEST/docs"
cp -a "$SRC/docs/." "$DEST/docs/"

# configuration: the example once, never overwritten
install -d -m 0755 "$ETC"
if [ ! -f "$ETC/xrloc.toml" ]; then
    install -m 0644 "$SRC/deploy/xrloc.toml" "$ETC/xrloc.toml"
    echo "wrote the example configuration $ETC/xrloc.toml"
fi
if [ ! -f "$ETC/xrloc.env" ]; then
    (umask 077 && printf '%s\n' "# Extra environment of the xrloc service (root only). XRLOC_API_TOKEN=... here" \
        "# overrides the token in /etc/xrloc/api-token." > "$ETC/xrloc.env")
fi

# the API token: generated once, root only; the unit's LoadCredential= hands it to the daemon
if [ -s "$TOKEN" ]; then
    echo "kept the API token in $TOKEN"
else
    (umask 077 && "$PY" -c 'import secrets; print(secrets.token_urlsafe(32))' > "$TOKEN.new")
    [ "$IS_ROOT" = yes ] && chown 0:0 "$TOKEN.new"
    chmod 0600 "$TOKEN.new"
    mv "$TOKEN.new" "$TOKEN"
    echo "generated the API token in $TOKEN (root only; writes need 'Authorization: Bearer <token>')"
fi

install -d -m 0755 "$ROOT/etc/udev/rules.d"
install -m 0644 "$SRC/deploy/99-xrloc.rules" "$RULES"
if [ "$LIVE" = yes ] && command -v udevadm >/dev/null 2>&1; then
    udevadm control --reload || true
    udevadm trigger --subsystem-match=tty || true
fi

install -d -m 0755 "$ROOT/etc/systemd/system"
sed "s#/opt/xrloc#$PREFIX#g" "$SRC/deploy/xrloc.service" > "$UNIT.new"
chmod 0644 "$UNIT.new"
mv "$UNIT.new" "$UNIT"
[ "$SYSTEMD" = yes ] && systemctl daemon-reload

echo "installed. Edit $ETC/xrloc.toml (receiver ports, array), then:"
echo "  systemctl enable --now xrloc && journalctl -u xrloc -f"
echo "The API token is in $ETC/api-token; for example:"
echo "  curl -H \"Authorization: Bearer \$(sudo cat $ETC/api-token)\" -H 'Content-Type: application/json' \\"
echo "       -d '{\"id\": \"70b3d5499a1c0001\", \"name\": \"headset\"}' http://127.0.0.1:8000/v1/tags"
