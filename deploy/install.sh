#!/bin/sh
# Install phplc as a systemd service: a virtualenv under $PREFIX with the package from this source tree and its
# dependencies from the hashed lock requirements-runtime.lock, the unit
# files, example configs (never overwriting existing ones) and docs/deploy.md. Prints what it does.
#
#   sudo deploy/install.sh                           # onto this machine, then: systemctl daemon-reload
#   DESTDIR=/tmp/stage deploy/install.sh             # into a staging root (packaging); never calls systemctl
#
# Environment:
#   DESTDIR    staging root, default empty (install into /)
#   PREFIX     install prefix, default /opt/phplc (the unit files expect /opt/phplc/venv/bin/phplc)
#   PYTHON     interpreter for the virtualenv (>= 3.11, with the venv module), default python3
#   PHPLC_EXTRAS  optional features to install too, comma-separated: "opcua" (the OPC UA server, asyncua and its
#              dependencies), "live" (the live view, foxglove-sdk), each from the hashed requirements.lock
#   PIP_ARGS   extra pip install arguments, e.g. "--no-index --find-links /media/wheels" on an offline site (the
#              wheels must be the locked versions: their hashes are checked)
#
# A virtualenv is not relocatable: with DESTDIR set, the entry points' #! lines and the activate scripts are
# rewritten to the final $PREFIX path, and the venv links to this machine's $PYTHON, which the target must have
# at the same path (build the staging root on the same OS image as the target).
set -eu

DESTDIR=${DESTDIR:-}
PREFIX=${PREFIX:-/opt/phplc}
PYTHON=${PYTHON:-python3}
PIP_ARGS=${PIP_ARGS:-}
PHPLC_EXTRAS=${PHPLC_EXTRAS:-}
# The opcua extra's packages beyond the runtime lock: asyncua's dependency closure (tests/test_deploy.py checks
# this list against the installed asyncua's requirements).
OPCUA_PACKAGES="asyncua aiosqlite anyio cffi cryptography idna pycparser python-dateutil pytz sortedcontainers tzdata wait-for2"
# The live extra's: foxglove-sdk alone (no required dependencies).
LIVE_PACKAGES="foxglove-sdk"

SRC=$(cd "$(dirname "$0")/.." && pwd)
LOCK="$SRC/requirements-runtime.lock"
VENV="$DESTDIR$PREFIX/venv"
UNITS="$DESTDIR/etc/systemd/system"
CONF="$DESTDIR/etc/phplc"
DOC="$DESTDIR$PREFIX/share/doc"

say() { printf 'install: %s\n' "$*"; }

case "$PREFIX" in
/*) ;;
*)
    echo "install: PREFIX must be an absolute path, got '$PREFIX'" >&2
    exit 2
    ;;
esac
# Prerequisites, each with what to install: an interpreter >= 3.11 with the venv module and ensurepip (Debian and
# Ubuntu split these into python3-venv; without it `python3 -m venv` fails half-way with a note about ensurepip).
need() {
    printf 'install: %s\n' "$1" >&2
    exit 2
}
command -v "$PYTHON" >/dev/null 2>&1 ||
    need "no '$PYTHON' on PATH: install Python >= 3.11 (Debian/Ubuntu: apt install python3), or set PYTHON=/path/to/python3.11"
"$PYTHON" -c 'import sys; sys.exit(sys.version_info < (3, 11))' ||
    need "$PYTHON is Python $("$PYTHON" -c 'import sys; print(sys.version.split()[0])'); phplc needs >= 3.11: install a newer one and set PYTHON=/path/to/python3.11"
"$PYTHON" -c 'import venv, ensurepip' >/dev/null 2>&1 ||
    need "$PYTHON has no working venv module (venv/ensurepip missing): install it (Debian/Ubuntu: apt install python3-venv, or python$("$PYTHON" -c 'import sys; print("%d.%d" % sys.version_info[:2])')-venv; Fedora/RHEL: part of python3)"

EXTRAS=$(printf '%s' "$PHPLC_EXTRAS" | tr ',' ' ')
for extra in $EXTRAS; do
    [ "$extra" = opcua ] || [ "$extra" = live ] || need "PHPLC_EXTRAS: unknown extra '$extra' (known: opcua, live)"
done

say "virtualenv $VENV ($("$PYTHON" -c 'import sys; print(sys.executable, sys.version.split()[0])'))"
"$PYTHON" -m venv "$VENV"
# Exactly the tested bits: every dependency (pip and the build backend too) from the hashed runtime lock, then
# phplc itself with --no-deps, so nothing is resolved here and a dependency's new release changes nothing.
say "pip install --require-hashes -r $LOCK${PIP_ARGS:+ ($PIP_ARGS)}"
# shellcheck disable=SC2086  # PIP_ARGS is a list of words
"$VENV/bin/python" -m pip install --quiet --disable-pip-version-check --require-hashes $PIP_ARGS -r "$LOCK"
for extra in $EXTRAS; do
    if [ "$extra" = opcua ]; then pkgs=$OPCUA_PACKAGES; else pkgs=$LIVE_PACKAGES; fi  # checked above
    extra_lock="$DESTDIR$PREFIX/requirements-$extra.lock"
    mkdir -p "$(dirname "$extra_lock")"
    # Each package's block of the hashed lock (its pin, its hashes, its "via" comments), nothing else.
    awk -v pkgs=" $pkgs " '/^[A-Za-z0-9]/ { split($1, a, "=="); keep = index(pkgs, " " a[1] " ") > 0 } keep' \
        "$SRC/requirements.lock" >"$extra_lock"
    say "pip install --require-hashes -r $extra_lock (extra $extra)"
    # shellcheck disable=SC2086
    "$VENV/bin/python" -m pip install --quiet --disable-pip-version-check --require-hashes $PIP_ARGS -r "$extra_lock"
done
say "pip install --no-deps $SRC"
# shellcheck disable=SC2086
"$VENV/bin/python" -m pip install --quiet --disable-pip-version-check --no-deps --no-build-isolation $PIP_ARGS "$SRC"
"$VENV/bin/python" -m pip list --format=freeze | grep -iE '^(phplc|pymodbus|numpy|pydantic|structlog|mcap)==' |
    sed 's/^/install:   /'

if [ -n "$DESTDIR" ]; then
    final="$PREFIX/venv"
    for f in "$VENV"/bin/*; do
        [ -f "$f" ] && [ ! -L "$f" ] || continue
        if head -n 1 "$f" | grep -q "^#!$VENV/bin/"; then
            sed -i "1s|^#!$VENV/bin/|#!$final/bin/|" "$f"
        elif grep -q "$VENV" "$f" 2>/dev/null && grep -Iq . "$f"; then
            sed -i "s|$VENV|$final|g" "$f"
        fi
    done
    say "rewrote $VENV -> $final in the venv's scripts"
fi

mkdir -p "$UNITS" "$CONF" "$DOC"
for unit in phplc@.service plant-emulator.service; do
    install -m 0644 "$SRC/deploy/$unit" "$UNITS/$unit"
    say "unit $UNITS/$unit"
done

# The emulator instance talks to plant-emulator.service, which runs in real time: start after it, and scan on the
# real-time clock (config/emulator.toml is written for lockstep runs from tests and `phplc experiment`).
dropin="$UNITS/phplc@emulator.service.d/10-emulator.conf"
if [ -e "$dropin" ]; then
    say "kept existing $dropin"
else
    mkdir -p "$(dirname "$dropin")"
    cat >"$dropin" <<EOF
# Installed by deploy/install.sh: phplc@emulator runs against plant-emulator.service (real time).
[Unit]
Wants=plant-emulator.service
After=plant-emulator.service

[Service]
ExecStart=
ExecStart=$PREFIX/venv/bin/phplc run --config /etc/phplc/%i.toml --log-dir /var/lib/phplc/%i --clock realtime
EOF
    chmod 0644 "$dropin"
    say "drop-in $dropin"
fi

# installed name : source under config/ (the emulator's plant file is the pilot plant)
for pair in emulator.toml:emulator.toml plc-example.toml:plc-example.toml plant.toml:plants/pilot.toml; do
    name=${pair%%:*}
    src=${pair#*:}
    if [ -e "$CONF/$name" ]; then
        say "kept existing $CONF/$name"
    else
        install -m 0644 "$SRC/config/$src" "$CONF/$name"
        say "config $CONF/$name"
    fi
done

install -m 0644 "$SRC/docs/deploy.md" "$DOC/deploy.md"
say "doc $DOC/deploy.md"

if [ -z "$DESTDIR" ] && [ -d /run/systemd/system ] && command -v systemctl >/dev/null 2>&1; then
    systemctl daemon-reload
    say "systemctl daemon-reload"
fi

cat <<EOF
install: done. Next steps (docs/deploy.md):
  $PREFIX/venv/bin/phplc check-config /etc/phplc/NAME.toml
  systemctl enable --now plant-emulator phplc@emulator     # against the emulator
  systemctl enable --now phplc@NAME                        # against real PLC I/O, /etc/phplc/NAME.toml
EOF
