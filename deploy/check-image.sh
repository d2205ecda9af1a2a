#!/usr/bin/env bash
# Checks a built image by running it:
#   runtime image (default): torch and open3d are absent; the image's own ENTRYPOINT/CMD
#     (`tini -- soar serve`, the bundled demo map) starts as the image's user and gets ready
#     (/readyz); a bundled demo scan, encoded by the image's soar_client, is localized over
#     REST with curl and must answer status "localized"; a gRPC Health check must answer
#     SERVING; then SIGTERM stops it (tini forwards it, the service drains).
#   --mapbuild: the map-build image's entrypoint (`tini -- soar map build`) answers --help,
#     `soar --help` runs, torch is a CPU build (no CUDA libraries either) and open3d casts a
#     ray headless, as the LiDAR simulator does.
# Each command runs with `podman run`; where podman run cannot start a container (as in some
# sandboxes, where crun cannot set RLIMIT_NOFILE) it says so and runs the same command in the
# image's mounted root instead: chroot as the image's user, with the image's environment (and
# TINI_SUBREAPER=1), a fresh /proc, a minimal /dev and a tmpfs /tmp. Exits non-zero on any failure. Run as root.
set -euo pipefail

usage() {
  cat <<'EOF'
Usage: deploy/check-image.sh [--mapbuild] [IMAGE]

  IMAGE        the image to check [runtime: $SOAR_IMAGE or localhost/soar:dev;
               --mapbuild: $SOAR_MAPBUILD_IMAGE or localhost/soar-mapbuild:dev]
  --mapbuild   check a map-build image instead of a runtime image
  --chroot     skip the podman run attempt and use the mounted root directly
  --help       this text

Environment: SOAR_CHECK_HTTP_PORT, SOAR_CHECK_GRPC_PORT (loopback ports the service listens
on during the check; default: two free ports), SOAR_CHECK_READY_TIMEOUT (seconds to wait
for /readyz, default 180), SOAR_CHECK_PYTHON (a Python with grpcio-health-checking for the
gRPC Health check from outside the image; default python3, else the image's own Python).
EOF
}

KIND=runtime
FORCE_CHROOT=0
IMAGE=""
while (($#)); do
  case "$1" in
    --mapbuild) KIND=mapbuild ;;
    --chroot) FORCE_CHROOT=1 ;;
    -h | --help) usage; exit 0 ;;
    -*) echo "check-image: unknown option '$1' (see --help)" >&2; exit 2 ;;
    *) [[ -z $IMAGE ]] || { echo "check-image: one image at a time" >&2; exit 2; }; IMAGE=$1 ;;
  esac
  shift
done
if [[ -z $IMAGE ]]; then
  if [[ $KIND == runtime ]]; then IMAGE=${SOAR_IMAGE:-localhost/soar:dev}; else IMAGE=${SOAR_MAPBUILD_IMAGE:-localhost/soar-mapbuild:dev}; fi
fi

say() { echo "check-image: $*"; }
die() { echo "check-image: FAIL: $*" >&2; exit 1; }
ok() { echo "check-image: ok: $*"; }

[[ $(id -u) == 0 ]] || die "run as root (podman image mount and chroot need it)"
for cmd in podman curl python3; do command -v "$cmd" >/dev/null || die "$cmd is not installed"; done
podman image exists "$IMAGE" || die "no image $IMAGE (build it with deploy/build-images.sh)"

# The image's configuration, one item a line (no JSON tool needed).
cfg() { podman image inspect --format "$1" "$IMAGE"; }
mapfile -t ENTRYPOINT < <(cfg '{{range .Config.Entrypoint}}{{println .}}{{end}}' | sed '/^$/d')
mapfile -t CMD < <(cfg '{{range .Config.Cmd}}{{println .}}{{end}}' | sed '/^$/d')
mapfile -t IMAGE_ENV < <(cfg '{{range .Config.Env}}{{println .}}{{end}}' | sed '/^$/d')
START=("${ENTRYPOINT[@]}" "${CMD[@]}")  # what a container of the image runs
[[ ${#START[@]} -gt 0 ]] || die "$IMAGE has neither ENTRYPOINT nor CMD"
USER_SPEC=$(cfg '{{.Config.User}}')
WORKDIR=$(cfg '{{.Config.WorkingDir}}')
say "image $IMAGE ($KIND): entrypoint [${ENTRYPOINT[*]}] cmd [${CMD[*]}] user '${USER_SPEC:-root}'"

WORK=$(mktemp -d "${TMPDIR:-/tmp}/soar-check.XXXXXX")
MNT=""
SUBMOUNTS=()
SERVER_PID=""
CONTAINER=""
cleanup() {
  local rc=$?
  if [[ -n $CONTAINER ]]; then podman rm -f -t 0 "$CONTAINER" >/dev/null 2>&1 || true; fi
  if [[ -n $SERVER_PID ]] && kill -0 "$SERVER_PID" 2>/dev/null; then
    kill -KILL "$SERVER_PID" 2>/dev/null || true
    wait "$SERVER_PID" 2>/dev/null || true
  fi
  local i
  for ((i = ${#SUBMOUNTS[@]} - 1; i >= 0; i--)); do umount "${SUBMOUNTS[$i]}" 2>/dev/null || true; done
  if [[ -n $MNT ]]; then podman image unmount "$IMAGE" >/dev/null || true; fi
  rm -rf "$WORK"
  if [[ $rc == 0 ]]; then say "PASS: $IMAGE"; else echo "check-image: FAILED: $IMAGE" >&2; fi
}
trap cleanup EXIT
trap "exit 130" INT
trap "exit 143" TERM

MNT=$(podman image mount "$IMAGE")
say "image mounted at $MNT"

# The user as uid and gid, for chroot: "uid", "uid:gid" or a name from the image's passwd.
resolve_user() {
  local spec=${USER_SPEC:-0} user group uid gid
  user=${spec%%:*}
  group=""
  [[ $spec == *:* ]] && group=${spec#*:}
  if [[ $user =~ ^[0-9]+$ ]]; then
    uid=$user
    gid=$(awk -F: -v u="$uid" '$3 == u { print $4; exit }' "$MNT/etc/passwd")
  else
    uid=$(awk -F: -v u="$user" '$1 == u { print $3; exit }' "$MNT/etc/passwd")
    gid=$(awk -F: -v u="$user" '$1 == u { print $4; exit }' "$MNT/etc/passwd")
    [[ -n $uid ]] || die "user '$user' is not in the image's /etc/passwd"
  fi
  if [[ -n $group ]]; then
    if [[ $group =~ ^[0-9]+$ ]]; then gid=$group; else gid=$(awk -F: -v g="$group" '$1 == g { print $3; exit }' "$MNT/etc/group"); fi
  fi
  echo "$uid:${gid:-$uid}"
}
UIDGID=$(resolve_user)

# How commands run: podman run if it can start a container here, else chroot into the mount.
MODE=podman
if [[ $FORCE_CHROOT == 1 ]]; then
  MODE=chroot
  say "--chroot: not trying podman run"
elif ! podman run --rm --network=host --entrypoint /bin/true "$IMAGE" >"$WORK/probe.log" 2>&1; then
  MODE=chroot
  say "podman run cannot start a container here: $(tail -n 1 "$WORK/probe.log")"
  say "falling back to the mounted image: chroot as $UIDGID with the image's environment"
fi
if [[ $MODE == chroot ]]; then
  mount -t proc proc "$MNT/proc"
  SUBMOUNTS+=("$MNT/proc")
  mount -t tmpfs -o mode=0755,nosuid tmpfs "$MNT/dev"
  SUBMOUNTS+=("$MNT/dev")
  for node in "null 1 3" "zero 1 5" "full 1 7" "random 1 8" "urandom 1 9" "tty 5 0"; do
    read -r name major minor <<<"$node"
    mknod -m 0666 "$MNT/dev/$name" c "$major" "$minor"
  done
  mkdir -m 1777 "$MNT/dev/shm"
  ln -s /proc/self/fd "$MNT/dev/fd"
  mount -t tmpfs -o mode=1777,nosuid,nodev tmpfs "$MNT/tmp"
  SUBMOUNTS+=("$MNT/tmp")
fi

# image_argv [VAR=value ...] -- COMMAND ARGS...: sets ARGV to the command line that runs
# COMMAND in the image with the image's environment plus those variables, as its user.
image_argv() {
  local extra=() v
  while [[ $1 != -- ]]; do extra+=("$1"); shift; done
  shift
  if [[ $MODE == podman ]]; then
    ARGV=(podman run --rm -i --network=host)
    for v in "${extra[@]}"; do ARGV+=(-e "$v"); done
    ARGV+=(--entrypoint "$1" "$IMAGE" "${@:2}")
  else
    # TINI_SUBREAPER: tini is not PID 1 here; as a subreaper it still reaps as it would there.
    ARGV=(env -i "${IMAGE_ENV[@]}" TINI_SUBREAPER=1 "${extra[@]}"
      chroot --userspec="$UIDGID" --groups="${UIDGID#*:}" "$MNT")
    if [[ -n $WORKDIR && $WORKDIR != / ]]; then
      # shellcheck disable=SC2016  # $0 and $@ are the inner shell's
      ARGV+=(/bin/sh -c 'cd "$0" && exec "$@"' "$WORKDIR")
    fi
    ARGV+=("$@")
  fi
}
in_image() { image_argv "$@"; "${ARGV[@]}"; }

check_mapbuild() {
  local out
  out=$(in_image -- "${START[@]}" --help) || die "'${START[*]} --help' failed"
  grep -q -- "--scene" <<<"$out" || die "the entrypoint's help does not describe 'soar map build' (no --scene)"
  ok "entrypoint '${START[*]} --help' ran: $(grep -m1 -i usage <<<"$out" | sed 's/^[[:space:]]*//; s/[[:space:]]*$//')"
  out=$(in_image -- soar --help) || die "'soar --help' failed"
  ok "'soar --help' ran ($(grep -c . <<<"$out") lines)"
  out=$(in_image -- python -c '
import numpy as np, open3d as o3d, torch
assert torch.version.cuda is None, f"torch is a CUDA build ({torch.version.cuda})"
assert float(torch.ones(3).sum()) == 3.0
# Headless ray casting, as the LiDAR simulator does: one ray down onto a unit box.
scene = o3d.t.geometry.RaycastingScene()
scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(o3d.geometry.TriangleMesh.create_box()))
hit = scene.cast_rays(o3d.core.Tensor([[0.5, 0.5, 5.0, 0.0, 0.0, -1.0]], dtype=o3d.core.float32))
assert abs(float(hit["t_hit"].numpy()[0]) - 4.0) < 1e-5, hit["t_hit"]
print(f"torch {torch.__version__} (CPU), open3d {o3d.__version__}: a ray cast hits the box at 4.0 m")
') || die "torch (CPU) and open3d do not work"
  found=$(find "$MNT/usr" -maxdepth 6 -type d -name nvidia -path '*-packages/*' 2>/dev/null || true)
  [[ -z $found ]] || die "the map-build image holds CUDA libraries: ${found//$MNT/}"
  ok "$out"
}

if [[ $KIND == mapbuild ]]; then
  check_mapbuild
  exit 0
fi

# ---- runtime image ------------------------------------------------------------------------
found=$(find "$MNT/usr" -maxdepth 7 -type d \( -name torch -o -name open3d \) -path '*-packages/*' 2>/dev/null || true)
[[ -z $found ]] || die "the runtime image holds heavy packages: ${found//$MNT/}"
out=$(in_image -- python -c '
import importlib.util as u
print(" ".join(m for m in ("torch", "open3d") if u.find_spec(m)) or "none")') || die "the image's python does not run"
[[ $out == none ]] || die "the runtime image can import: $out"
ok "torch and open3d are not in the runtime image (no files, no importable module)"

# A bundled held-out scan of the demo map with its IMU gravity, as in README's curl example,
# prepared by the image itself (its soar.assets and soar_client codec).
PREP='
import sys
from soar.assets import demo_scans_dir
from soar.data.sequence import open_sequence
f = open_sequence(demo_scans_dir())[3]
if sys.argv[1] == "payload":
    from soar_client.codec import encode
    sys.stdout.buffer.write(encode(f.points))
else:
    print(",".join(f"{g:.6f}" for g in f.gravity), " ".join(f"{v:.6f}" for v in f.pose[:3, 3]))
'
in_image -- python -c "$PREP" payload >"$WORK/demo3.soar" || die "could not encode a demo scan in the image"
read -r GRAVITY TRUTH < <(in_image -- python -c "$PREP" meta) || die "could not read the demo scan's gravity"
ok "demo scan 3 encoded in the image ($(stat -c %s "$WORK/demo3.soar") bytes), gravity $GRAVITY"

free_port() { python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'; }
HTTP_PORT=${SOAR_CHECK_HTTP_PORT:-$(free_port)}
GRPC_PORT=${SOAR_CHECK_GRPC_PORT:-$(free_port)}
[[ $HTTP_PORT != "$GRPC_PORT" ]] || GRPC_PORT=$(free_port)
SERVE_ENV=(SOAR_HOST=127.0.0.1 "SOAR_HTTP_PORT=$HTTP_PORT" "SOAR_GRPC_PORT=$GRPC_PORT")
BASE="http://127.0.0.1:$HTTP_PORT"

say "starting '${START[*]}' (REST $HTTP_PORT, gRPC $GRPC_PORT) via $MODE"
T0=$EPOCHREALTIME
if [[ $MODE == podman ]]; then
  CONTAINER=soar-check-$$
  e=()
  for v in "${SERVE_ENV[@]}"; do e+=(-e "$v"); done
  podman run -d --name "$CONTAINER" --network=host "${e[@]}" "$IMAGE" >/dev/null
  podman logs -f "$CONTAINER" >"$WORK/server.log" 2>&1 &
  alive() { [[ $(podman inspect --format '{{.State.Running}}' "$CONTAINER" 2>/dev/null) == true ]]; }
else
  # env execs chroot, which execs tini: SERVER_PID is tini's, and SIGTERM reaches it.
  image_argv "${SERVE_ENV[@]}" -- "${START[@]}"
  "${ARGV[@]}" >"$WORK/server.log" 2>&1 &
  SERVER_PID=$!
  alive() { kill -0 "$SERVER_PID" 2>/dev/null; }
fi

deadline=$((SECONDS + ${SOAR_CHECK_READY_TIMEOUT:-180}))
until curl -sf -o /dev/null "$BASE/readyz"; do
  if ! alive; then tail -n 20 "$WORK/server.log" >&2; die "the server exited before it was ready"; fi
  if ((SECONDS > deadline)); then tail -n 20 "$WORK/server.log" >&2; die "/readyz not ready after ${SOAR_CHECK_READY_TIMEOUT:-180} s"; fi
  sleep 0.5
done
ok "/readyz answered 200 after $(awk -v a="$T0" -v b="$EPOCHREALTIME" 'BEGIN { printf "%.1f", b - a }') s"
if [[ $MODE == chroot ]]; then
  # PID 1 of the image (tini) and the service under it, by their real uids.
  uids=$({ ps -o pid=,ruid= -p "$SERVER_PID"; ps -o pid=,ruid= --ppid "$SERVER_PID"; } |
    awk '{ printf "%s%s:%s", (NR > 1 ? " " : ""), $1, $2 }')
  [[ $uids == *" "* ]] || die "could not find the service process under tini ($uids)"
  for pu in $uids; do
    [[ ${pu#*:} == "${UIDGID%%:*}" ]] || die "process ${pu%%:*} runs as uid ${pu#*:}, not the image's ${UIDGID%%:*}"
  done
  ok "tini and the service run as uid ${UIDGID%%:*} (pid:uid $uids)"
fi

curl -sS --fail-with-body -X POST -H 'Content-Type: application/x-soar-scan' \
  --data-binary @"$WORK/demo3.soar" -o "$WORK/answer.json" \
  "$BASE/v1/maps/demo/localize?gravity=$GRAVITY&gravity_sigma_deg=0.3" ||
  { cat "$WORK/answer.json" >&2 2>/dev/null || true; die "REST localize failed"; }
summary=$(python3 - "$WORK/answer.json" "$TRUTH" <<'EOF'
import json, math, sys
a = json.load(open(sys.argv[1]))
truth = [float(v) for v in sys.argv[2].split()]
t = a["pose"]["translation"]
err = math.dist(t, truth)
print(a["status"], f'map {a["map_id"]}@{a["map_version"]}, inliers {a["num_inliers"]}, '
      f'{a["timings"]["total_ms"]:.0f} ms, {err * 100:.1f} cm from the recorded pose, '
      f'gravity {a["gravity_source"]}')
EOF
) || die "the localize answer is not the expected JSON: $(head -c 300 "$WORK/answer.json")"
[[ ${summary%% *} == localized ]] || die "REST localize answered status '${summary%% *}', not localized: ${summary#* }"
ok "REST localize of the demo scan (curl): status localized, ${summary#* }"

HEALTH='
import sys, grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc
with grpc.insecure_channel(sys.argv[1]) as ch:
    r = health_pb2_grpc.HealthStub(ch).Check(health_pb2.HealthCheckRequest(service=""), timeout=10)
print(health_pb2.HealthCheckResponse.ServingStatus.Name(r.status))
'
PY=${SOAR_CHECK_PYTHON:-python3}
if "$PY" -c 'import grpc, grpc_health.v1.health_pb2' 2>/dev/null; then
  where="from outside the image ($PY)"
  status=$("$PY" -c "$HEALTH" "127.0.0.1:$GRPC_PORT") || die "gRPC Health check failed"
else
  where="with the image's own grpcio (no grpcio-health-checking in $PY)"
  status=$(in_image -- python -c "$HEALTH" "127.0.0.1:$GRPC_PORT") || die "gRPC Health check failed"
fi
[[ $status == SERVING ]] || die "gRPC Health answered $status"
ok "gRPC Health check $where: SERVING"

say "stopping the server (SIGTERM: the service drains, then exits)"
T0=$EPOCHREALTIME
if [[ $MODE == podman ]]; then
  podman stop -t 60 "$CONTAINER" >/dev/null
  rc=$(podman inspect --format '{{.State.ExitCode}}' "$CONTAINER")
  podman rm "$CONTAINER" >/dev/null
  CONTAINER=""
else
  kill -TERM "$SERVER_PID"
  deadline=$((SECONDS + 60))
  while alive && ((SECONDS < deadline)); do sleep 0.2; done
  alive && die "the server was still running 60 s after SIGTERM"
  rc=0
  wait "$SERVER_PID" || rc=$?
  SERVER_PID=""
fi
[[ $rc == 0 ]] || { tail -n 20 "$WORK/server.log" >&2; die "the server exited with status $rc after SIGTERM"; }
ok "the server stopped on SIGTERM with status 0 after $(awk -v a="$T0" -v b="$EPOCHREALTIME" 'BEGIN { printf "%.1f", b - a }') s"
