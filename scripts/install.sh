#!/usr/bin/env bash
# Install everything SOAR needs on a fresh Debian machine: apt packages, a virtual
# environment with the project (training extra included) and the light client, and the
# npm tools used by the tests (buf for proto lint). Idempotent; `make` calls it once.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv}

need_apt=()
# open3d's Linux wheels link libusb; without it `import open3d` fails.
dpkg -s libusb-1.0-0 >/dev/null 2>&1 || need_apt+=(libusb-1.0-0)
command -v npm >/dev/null 2>&1 || need_apt+=(nodejs npm)
# The map-id router; deploy/smoke.sh runs it in front of three replicas.
command -v haproxy >/dev/null 2>&1 || need_apt+=(haproxy)
# The fleet view's browser test (tests/service/test_fleet_view.py) drives it headless.
command -v chromium >/dev/null 2>&1 || need_apt+=(chromium)
if [ ${#need_apt[@]} -gt 0 ]; then
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO=sudo
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${need_apt[@]}"
fi

[ -x "$VENV/bin/python" ] || python3 -m venv "$VENV"
"$VENV/bin/python" -m pip install -q --upgrade pip
"$VENV/bin/python" -m pip install -q -e ./clients/python
"$VENV/bin/python" -m pip install -q -e ".[data,train,dev,survey]"

# buf (proto lint and `buf curl`) from npm, kept inside the project.
if [ ! -x .tools/node_modules/.bin/buf ]; then
  mkdir -p .tools
  npm install --silent --prefix .tools @bufbuild/buf@1 >/dev/null
fi
touch "$VENV/.installed"
