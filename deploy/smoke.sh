#!/usr/bin/env bash
# Smoke test of map-id routing: three `soar serve` replicas and HAProxy running
# deploy/haproxy.cfg, all on loopback ports (the checks are in deploy/smoke/run.py).
# It stops everything it started, also when the time limit below sends SIGTERM.
set -euo pipefail
cd "$(dirname "$0")/.."
if ! command -v haproxy >/dev/null 2>&1; then
  echo "smoke: haproxy is not installed (scripts/install.sh installs it)" >&2
  exit 1
fi
haproxy -v | sed -n 1p  # sed reads it all: no SIGPIPE under pipefail
PY=${PYTHON:-.venv/bin/python}
exec timeout -s TERM 300 "$PY" deploy/smoke/run.py "$@"
