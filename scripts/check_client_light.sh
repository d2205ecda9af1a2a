#!/usr/bin/env bash
# The drone client installs light: a fresh virtual environment (no system site packages)
# gets `pip install ./clients/python` and must hold no torch, open3d or onnxruntime, and
# the `soar-client` CLI must run from it. Needs a package index (or a wheelhouse via
# PIP_FIND_LINKS / PIP_INDEX_URL) for numpy, grpcio, protobuf and zstandard.
set -euo pipefail
here=$(cd "$(dirname "$0")/.." && pwd)
py=${PYTHON:-python3}
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT

"$py" -m venv "$tmp/venv"  # --system-site-packages is off by default: nothing leaks in
"$tmp/venv/bin/python" -m pip install -q --disable-pip-version-check "$here/clients/python"

"$tmp/venv/bin/python" -m pip list --format=freeze > "$tmp/installed.txt"
heavy=$(grep -iE '^(torch|open3d|open3d-cpu|onnxruntime|onnxruntime-gpu|onnx)==' "$tmp/installed.txt" || true)
if [ -n "$heavy" ]; then
  echo "check_client_light: the client pulled in heavy packages:" >&2
  echo "$heavy" >&2
  exit 1
fi

# The CLI runs, and importing the whole client loads none of them (nor the model package).
cd "$tmp"
"$tmp/venv/bin/soar-client" --help > /dev/null
"$tmp/venv/bin/python" - <<'PY'
import sys

import soar_client
import soar_client.cli
import soar_client.pointfiles
from soar_client import codec
import numpy as np

pts = np.random.default_rng(0).normal(0, 10, (1000, 3)).astype(np.float32)
assert codec.decode(codec.encode(pts)).shape == pts.shape
bad = [m for m in ("torch", "open3d", "onnxruntime", "soar", "soar_service") if m in sys.modules]
assert not bad, f"soar_client imported {bad}"
PY
echo "check_client_light: ok ($(wc -l < "$tmp/installed.txt") packages: $(cut -d= -f1 "$tmp/installed.txt" | tr '\n' ' '))"
