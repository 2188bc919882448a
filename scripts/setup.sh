#!/usr/bin/env bash
# One-command set-up for a fresh Debian machine (root, Python 3.11).
#   bash scripts/setup.sh demo   -> install everything into .venv, run `evlcal demo`
#   bash scripts/setup.sh test   -> install everything into .venv, run the test suite
# Idempotent: a second run reuses .venv and skips what is already installed.
set -euo pipefail
cd "$(dirname "$0")/.."
what="${1:-demo}"; shift || true

need_apt=()
python3 -c 'import venv, ensurepip' 2>/dev/null || need_apt+=(python3-venv)
# shared libraries the wheels link against but do not bundle (open3d: libusb, EGL, GL, X11, udev)
for pair in libusb-1.0.so.0:libusb-1.0-0 libgomp.so.1:libgomp1 libEGL.so.1:libegl1 libGL.so.1:libgl1 \
            libX11.so.6:libx11-6 libudev.so.1:libudev1; do
  ldconfig -p 2>/dev/null | grep -q "${pair%%:*} " || need_apt+=("${pair##*:}")
done
if [ ${#need_apt[@]} -gt 0 ]; then
  echo "setup: installing system packages: ${need_apt[*]}" >&2
  export DEBIAN_FRONTEND=noninteractive
  apt-get update -qq
  apt-get install -y -qq "${need_apt[@]}" >/dev/null
fi

if [ ! -x .venv/bin/python ]; then
  python3 -m venv .venv
fi
stamp=.venv/.evlcal-installed
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
  echo "setup: installing evlcal and its dependencies into .venv" >&2
  if ! { .venv/bin/python -m pip install -q --upgrade pip && .venv/bin/python -m pip install -q -e '.[test]'; } \
      >.venv/pip.log 2>&1; then
    cat .venv/pip.log >&2; echo "setup: pip install failed (log above)" >&2; exit 1
  fi
  touch "$stamp"
fi

case "$what" in
  demo) exec .venv/bin/evlcal demo "$@" ;;
  test) exec .venv/bin/python -m pytest "$@" ;;
  *) echo "usage: bash scripts/setup.sh demo|test [args...]" >&2; exit 2 ;;
esac
