#!/usr/bin/env bash
# The service installs as declared: a fresh virtual environment (no system site packages)
# gets `pip install .` alone (no extras, no separate client install) and must import
# soar_service, serve the bundled demo map, and localize a bundled scan over REST. Needs a
# package index (or a wheelhouse via PIP_FIND_LINKS / PIP_INDEX_URL).
set -euo pipefail
here=$(cd "$(dirname "$0")/.." && pwd)
py=${PYTHON:-python3}
tmp=$(mktemp -d)
pid=""
cleanup() { [ -n "$pid" ] && kill "$pid" 2>/dev/null; wait 2>/dev/null || true; rm -rf "$tmp"; }
trap cleanup EXIT

"$py" -m venv "$tmp/venv"
# A copy of the tree: building in place would leave build/ and *.egg-info behind.
mkdir "$tmp/src"
tar -C "$here" --exclude=./.git --exclude=./.venv --exclude=build --exclude='*.egg-info' \
  --exclude=./runs --exclude=./data --exclude=./maps --exclude=./.tools -cf - . | tar -C "$tmp/src" -xf -
"$tmp/venv/bin/python" -m pip install -q --disable-pip-version-check "$tmp/src"
rm -rf "$tmp/src"

cd "$tmp"  # nothing importable from the checkout
"$tmp/venv/bin/python" -c "import soar_service.server, soar_client.codec, soar.mappkg"
ports=$("$tmp/venv/bin/python" -c "
import socket
s = [socket.socket() for _ in range(2)]
for x in s: x.bind(('127.0.0.1', 0))
print(*(x.getsockname()[1] for x in s))")
read -r grpc_port http_port <<< "$ports"
"$tmp/venv/bin/soar" serve --host 127.0.0.1 --grpc-port "$grpc_port" --http-port "$http_port" \
  --preload demo --log-format text > "$tmp/serve.log" 2>&1 &
pid=$!
"$tmp/venv/bin/python" - "$http_port" <<'PY' || { cat "$tmp/serve.log" >&2; exit 1; }
import json, sys, time, urllib.error, urllib.request
from importlib.resources import files

base = f"http://127.0.0.1:{sys.argv[1]}"
for _ in range(600):
    try:
        with urllib.request.urlopen(base + "/readyz", timeout=2) as r:
            if r.status == 200:
                break
    except (urllib.error.URLError, ConnectionError):
        pass
    time.sleep(0.1)
else:
    sys.exit("check_service_install: not ready within 60 s")
scans = files("soar.assets") / "demo_scans" / "scans"
scan = sorted(p for p in scans.iterdir() if p.name.endswith(".bin"))[0]
req = urllib.request.Request(
    base + "/v1/maps/demo/localize?format=bin", data=scan.read_bytes(),
    headers={"Content-Type": "application/octet-stream"},
)
with urllib.request.urlopen(req, timeout=60) as r:
    body = json.load(r)
assert body["map_id"] == "demo" and len(body["pose"]["translation"]) == 3, body
print(f"check_service_install: served demo: {scan.name}, {body['num_points']} points -> a pose")
PY
"$tmp/venv/bin/python" -m pip list --format=freeze | grep -iE '^(torch|open3d|open3d-cpu)==' \
  && { echo "check_service_install: the runtime pulled in torch or open3d" >&2; exit 1; }
echo "check_service_install: ok"
