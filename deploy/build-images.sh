#!/usr/bin/env bash
# Builds the two images of the Dockerfile with podman, on a machine that can reach a Debian
# mirror and PyPI but no container registry:
#   1. base      a Debian bookworm root made with debootstrap (python3, pip, venv), imported as
#                $SOAR_BASE_IMAGE; skipped when that image exists (--rebuild makes it again)
#   2. runtime   the Dockerfile's runtime target on that base   -> $SOAR_IMAGE
#   3. mapbuild  the Dockerfile's mapbuild target on that base  -> $SOAR_MAPBUILD_IMAGE
# and prints each image's size and how long each step took. Check the results with
# deploy/check-image.sh. Run from anywhere, as root (debootstrap, chroot, rootful podman).
set -euo pipefail

usage() {
  cat <<'EOF'
Usage: deploy/build-images.sh [--rebuild] [--skip-mapbuild] [--help]

  --rebuild        make the debootstrap base again even if $SOAR_BASE_IMAGE exists
  --skip-mapbuild  build the base and the runtime image only
  --help           this text

Environment (defaults in brackets):
  SOAR_IMAGE           runtime image tag            [localhost/soar:dev]
  SOAR_MAPBUILD_IMAGE  map-build image tag          [localhost/soar-mapbuild:dev]
  SOAR_BASE_IMAGE      the debootstrap base's tag   [localhost/pybase:bookworm]
  SOAR_DEBIAN_MIRROR   Debian mirror for the base   [the first .../debian URI apt uses here,
                                                     else http://deb.debian.org/debian]
  SOAR_DEBIAN_SECURITY security mirror              [the .../debian-security URI apt uses,
                                                     else http://deb.debian.org/debian-security]
  SOAR_CA_BUNDLE       CA bundle pip and apt trust during the build, mounted, never copied
                       into an image               [/etc/ssl/certs/ca-certificates.crt]
  SOAR_WHEELS_DIR      a directory of wheels pip may take packages from during the build
                       (find-links), mounted read-only; the map-build image needs it when
                       https://download.pytorch.org (the CPU torch index) cannot be reached:
                       put torch's CPU wheel there                              [none]
  TMPDIR               where the base's root directory is made, then removed   [/var/tmp]

The podman builds use --isolation=chroot and --network=host (the default isolation needs
cgroups v2 or a container runtime that can start here), and --layers=false: both targets
install the wheels stage's output through RUN --mount=type=bind,from=wheels, and podman's
layer cache mishandles such a mount (podman 4.3 fails when the wheels stage comes from the
cache, and a cached RUN step is reused even when the mounted stage changed), so each build
runs every step. The base carries Debian's own CA
bundle; the build machine's bundle is only mounted while the images build.
EOF
}

REBUILD=0
MAPBUILD=1
while (($#)); do
  case "$1" in
    --rebuild) REBUILD=1 ;;
    --skip-mapbuild) MAPBUILD=0 ;;
    -h | --help) usage; exit 0 ;;
    *) echo "build-images: unknown argument '$1' (see --help)" >&2; exit 2 ;;
  esac
  shift
done

REPO=$(cd "$(dirname "$0")/.." && pwd)
SOAR_IMAGE=${SOAR_IMAGE:-localhost/soar:dev}
SOAR_MAPBUILD_IMAGE=${SOAR_MAPBUILD_IMAGE:-localhost/soar-mapbuild:dev}
SOAR_BASE_IMAGE=${SOAR_BASE_IMAGE:-localhost/pybase:bookworm}
SOAR_CA_BUNDLE=${SOAR_CA_BUNDLE:-/etc/ssl/certs/ca-certificates.crt}
SOAR_WHEELS_DIR=${SOAR_WHEELS_DIR:-}

say() { echo "build-images: $*"; }
die() { echo "build-images: error: $*" >&2; exit 1; }

[[ $(id -u) == 0 ]] || die "run as root: debootstrap, chroot and rootful podman need it"
for cmd in podman curl; do
  command -v "$cmd" >/dev/null || die "$cmd is not installed (apt-get install -y podman buildah debootstrap curl)"
done
[[ -r $SOAR_CA_BUNDLE ]] || die "SOAR_CA_BUNDLE=$SOAR_CA_BUNDLE cannot be read"
if [[ -n $SOAR_WHEELS_DIR ]]; then
  [[ -d $SOAR_WHEELS_DIR ]] || die "SOAR_WHEELS_DIR=$SOAR_WHEELS_DIR is not a directory"
  SOAR_WHEELS_DIR=$(cd "$SOAR_WHEELS_DIR" && pwd)
fi

# The Debian mirrors apt uses on this machine: deb822 "URIs:" fields and one-line "deb" entries.
apt_uri() {  # $1: a regex the URI's path must match
  local files=(/etc/apt/sources.list /etc/apt/sources.list.d/*.list /etc/apt/sources.list.d/*.sources)
  local f
  for f in "${files[@]}"; do [[ -r $f ]] && cat "$f"; done 2>/dev/null |
    sed -n -E -e 's/^[[:space:]]*URIs:[[:space:]]*//p' \
      -e 's/^[[:space:]]*deb[[:space:]]+(\[[^]]*\][[:space:]]+)?([^[:space:]]+).*/\2/p' |
    tr ' ' '\n' | grep -E "^https?://[^[:space:]]+$1/?$" | head -n 1 | sed 's:/*$::' || true
}
MIRROR=${SOAR_DEBIAN_MIRROR:-$(apt_uri '/debian')}
MIRROR=${MIRROR:-http://deb.debian.org/debian}
SECURITY=${SOAR_DEBIAN_SECURITY:-$(apt_uri '/debian-security')}
SECURITY=${SECURITY:-http://deb.debian.org/debian-security}

declare -a STEP_NAMES=() STEP_SECONDS=()
since() { awk -v a="$1" -v b="$EPOCHREALTIME" 'BEGIN { printf "%.0f", b - a }'; }
timed() {  # $1: step name; the rest: the command
  local name=$1 t0 secs
  shift
  say "== $name"
  t0=$EPOCHREALTIME
  "$@"
  secs=$(since "$t0")
  STEP_NAMES+=("$name")
  STEP_SECONDS+=("$secs")
  say "== $name: done in ${secs} s"
}

ROOTFS=""
PIPDIR=""
remove_rootfs() {
  if [[ -n $ROOTFS && -d $ROOTFS ]]; then
    if mountpoint -q "$ROOTFS/proc"; then umount "$ROOTFS/proc"; fi
    # --one-file-system: never descend into anything still mounted inside it.
    rm -rf --one-file-system "$ROOTFS"
  fi
  ROOTFS=""
}
cleanup() {
  remove_rootfs
  if [[ -n $PIPDIR ]]; then rm -rf "$PIPDIR"; fi
}
trap cleanup EXIT
trap "exit 130" INT
trap "exit 143" TERM

make_base() {
  command -v debootstrap >/dev/null || die "debootstrap is not installed (apt-get install -y debootstrap)"
  local t
  say "debootstrap bookworm (minbase) from $MIRROR"
  t=$EPOCHREALTIME
  ROOTFS=$(mktemp -d "${TMPDIR:-/var/tmp}/soar-rootfs.XXXXXX")
  chmod 0755 "$ROOTFS"  # it becomes the image's /: mktemp's 0700 would lock out every user
  debootstrap --variant=minbase bookworm "$ROOTFS" "$MIRROR"
  say "debootstrap: $(since "$t") s"
  cat >"$ROOTFS/etc/apt/sources.list" <<EOF
deb $MIRROR bookworm main
deb $MIRROR bookworm-updates main
deb $SECURITY bookworm-security main
EOF
  cp /etc/resolv.conf "$ROOTFS/etc/resolv.conf"
  # Trusted for https mirrors during this install only; removed before the import.
  cp "$SOAR_CA_BUNDLE" "$ROOTFS/tmp/build-ca.crt"
  mount -t proc proc "$ROOTFS/proc"
  say "installing python3, pip, venv and ca-certificates in the base"
  t=$EPOCHREALTIME
  chroot "$ROOTFS" /usr/bin/env -i PATH=/usr/sbin:/usr/bin:/sbin:/bin DEBIAN_FRONTEND=noninteractive \
    sh -euc 'apt-get -o Acquire::https::CAInfo=/tmp/build-ca.crt update
             apt-get -o Acquire::https::CAInfo=/tmp/build-ca.crt install -y --no-install-recommends \
               python3 python3-pip python3-venv ca-certificates
             apt-get clean
             rm -rf /var/lib/apt/lists/* /tmp/build-ca.crt
             ln -sf /usr/bin/python3 /usr/local/bin/python
             ln -sf /usr/bin/pip3 /usr/local/bin/pip
             # The mount point of the build'"'"'s pip settings (below): empty, so pip reads nothing.
             : >/etc/pip.conf
             chmod 0644 /etc/pip.conf'
  umount "$ROOTFS/proc"
  : >"$ROOTFS/etc/resolv.conf"
  say "apt-get install: $(since "$t") s"
  say "importing the root directory as $SOAR_BASE_IMAGE"
  t=$EPOCHREALTIME
  local old=""
  old=$(podman image inspect --format '{{.Id}}' "$SOAR_BASE_IMAGE" 2>/dev/null) || true
  # Debian's pip refuses to install outside a venv unless told (PEP 668): the images install
  # into the system Python, as they do on the python:*-slim images.
  tar -C "$ROOTFS" --numeric-owner -c . | podman import \
    --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
    --change 'ENV LANG=C.UTF-8' \
    --change 'ENV PIP_BREAK_SYSTEM_PACKAGES=1' \
    --change 'CMD ["python3"]' \
    - "$SOAR_BASE_IMAGE" >/dev/null
  say "import: $(since "$t") s"
  remove_rootfs
  # The base it replaces, now untagged, unless images built on it still use its layer.
  if [[ -n $old ]]; then podman rmi "$old" >/dev/null 2>&1 || true; fi
}

# The map-build target installs torch with --extra-index-url https://download.pytorch.org/whl/cpu.
TORCH_INDEX=reachable
if [[ $MAPBUILD == 1 ]] &&
  ! curl -sS -o /dev/null --max-time 20 https://download.pytorch.org/whl/cpu/torch/ 2>/dev/null; then
  TORCH_INDEX=unreachable
  [[ -n $SOAR_WHEELS_DIR ]] || die "https://download.pytorch.org cannot be reached, so pip would install
  torch's multi-GB CUDA build from PyPI into the map-build image. Set SOAR_WHEELS_DIR to a
  directory holding torch's CPU wheel (the version pyproject.toml pins), or pass --skip-mapbuild."
fi

# pip inside the build: the build machine's CA bundle (a TLS-inspecting proxy's CA, say) and
# optional local wheels, mounted into every RUN step over paths the base already has (the
# system CA bundle, the empty /etc/pip.conf and /mnt), so no layer gets a file of this machine
# nor an empty mount point of its own. Debian's pip reads /etc/pip.conf; each target gets its
# own. (A RUN step that rewrote the CA bundle, update-ca-certificates, would fail on the
# read-only mount: none does.)
PIPDIR=$(mktemp -d "${TMPDIR:-/var/tmp}/soar-pip.XXXXXX")
chmod 0755 "$PIPDIR"
pip_conf() {  # $1: Dockerfile target; prints the path of its pip.conf
  local conf="$PIPDIR/$1.conf"
  {
    echo "[global]"
    echo "cert = /etc/ssl/certs/ca-certificates.crt"
    if [[ -n $SOAR_WHEELS_DIR ]]; then echo "find-links = /mnt"; fi
    # pip retries each index 5 times with back-off for every package it looks up: on the CPU
    # torch index that cannot be reached, that adds minutes. One retry, then it goes on.
    if [[ $1 == mapbuild && $TORCH_INDEX == unreachable ]]; then echo "retries = 1"; fi
  } >"$conf"
  chmod 0644 "$conf"
  echo "$conf"
}

build_target() {  # $1: Dockerfile target, $2: tag
  local mounts=(-v "$(pip_conf "$1"):/etc/pip.conf:ro" -v "$SOAR_CA_BUNDLE:/etc/ssl/certs/ca-certificates.crt:ro")
  if [[ -n $SOAR_WHEELS_DIR ]]; then mounts+=(-v "$SOAR_WHEELS_DIR:/mnt:ro"); fi
  podman build --isolation=chroot --network=host --layers=false \
    --build-arg "PYTHON_IMAGE=$SOAR_BASE_IMAGE" "${mounts[@]}" \
    --target "$1" -t "$2" -f "$REPO/Dockerfile" "$REPO"
}

size_of() {  # "<MB> MB (<bytes> bytes)", MB = 10^6 bytes as `podman images` counts
  local bytes
  bytes=$(podman image inspect --format '{{.Size}}' "$1")
  # awk's %d stops at 2^31 - 1 in mawk: the byte count is printed as podman gave it.
  awk -v b="$bytes" 'BEGIN { printf "%.0f MB (%s bytes)", b / 1e6, b }'
}

say "repository $REPO"
say "tags: base $SOAR_BASE_IMAGE, runtime $SOAR_IMAGE, map build $SOAR_MAPBUILD_IMAGE"
[[ -n $SOAR_WHEELS_DIR ]] && say "local wheels: $SOAR_WHEELS_DIR"
[[ $TORCH_INDEX == unreachable ]] && say "download.pytorch.org cannot be reached: torch comes from the local wheels, pip retries once on the map-build image"
if [[ $REBUILD == 0 ]] && podman image exists "$SOAR_BASE_IMAGE"; then
  say "base $SOAR_BASE_IMAGE exists: not made again (--rebuild to force)"
else
  timed "base ($SOAR_BASE_IMAGE)" make_base
fi
timed "runtime ($SOAR_IMAGE)" build_target runtime "$SOAR_IMAGE"
if [[ $MAPBUILD == 1 ]]; then
  timed "mapbuild ($SOAR_MAPBUILD_IMAGE)" build_target mapbuild "$SOAR_MAPBUILD_IMAGE"
fi

say "summary ($(nproc) cores):"
for i in "${!STEP_NAMES[@]}"; do
  printf 'build-images:   step %-45s %6s s\n' "${STEP_NAMES[$i]}" "${STEP_SECONDS[$i]}"
done
images=("$SOAR_BASE_IMAGE" "$SOAR_IMAGE")
[[ $MAPBUILD == 1 ]] && images+=("$SOAR_MAPBUILD_IMAGE")
for img in "${images[@]}"; do
  printf 'build-images:   size %-45s %s\n' "$img" "$(size_of "$img")"
done
say "check them with: deploy/check-image.sh $SOAR_IMAGE; deploy/check-image.sh --mapbuild $SOAR_MAPBUILD_IMAGE"
