#!/usr/bin/env bash
# Set up quadtk on a fresh machine: the Debian libraries Open3D needs, a virtual environment
# in .venv (override with QUADTK_VENV) and the package with the tested versions pinned in
# constraints.txt. Safe to run again: it does nothing when the environment is up to date.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${QUADTK_VENV:-.venv}
PY=${PYTHON:-python3}

# Debian libraries: libusb for open3d's wheel; Vulkan/EGL/GL and Mesa for offscreen renders.
DEBS="libusb-1.0-0 libvulkan1 mesa-vulkan-drivers libegl1 libgl1"
missing=""
if command -v dpkg-query >/dev/null 2>&1; then
  for p in $DEBS; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing="$missing $p"
  done
fi
if [ -n "$missing" ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    echo "setup: installing Debian packages:$missing"
    apt-get update -qq >/dev/null && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $missing >/dev/null
  else
    echo "setup: missing Debian packages:$missing — run: sudo apt-get install -y$missing" >&2
    exit 1
  fi
fi

stamp="$VENV/.quadtk-setup"
want=$(cat pyproject.toml constraints.txt | sha256sum | cut -d' ' -f1)
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ] && [ -x "$VENV/bin/quadtk" ]; then
  exit 0
fi
[ -x "$VENV/bin/python" ] || "$PY" -m venv "$VENV"
echo "setup: installing quadtk and its dependencies into $VENV (first run takes a few minutes)"
"$VENV/bin/python" -m pip install -q --upgrade pip >/dev/null 2>&1 || true
log="$VENV/setup.log"
# Byte-compiled at install (pip's default): where PYTHONDONTWRITEBYTECODE is set, as on the
# development machine, a venv installed with --no-compile recompiles torch in every process
# (the suite took 761 s instead of about 600 s on 2026-12-24).
if ! "$VENV/bin/python" -m pip install -q -c constraints.txt -e ".[dev]" >"$log" 2>&1; then
  tail -n 30 "$log" >&2
  echo "setup: pip install failed (full log: $log)" >&2
  exit 1
fi
echo "$want" > "$stamp"
echo "setup: done"
