#!/usr/bin/env bash
# Build the quadnav image (deploy/Dockerfile) on any machine with a Docker engine, with or
# without a container registry (docs/deployment.md, "Building the image").
#
#   deploy/build-image.sh [options] [-- DOCKER-BUILD-ARGS...]
#
# 1. The base image: --base-image IMAGE if given (pulled if not here). Otherwise
#    python:3.11-slim if it is here or can be pulled, else a Debian bookworm image made
#    locally with debootstrap (quadnav-base:bookworm; made once, then reused). --debootstrap
#    goes straight to the local one.
# 2. torch: the project pins torch==V; pip's index has its multi-GB CUDA build. If this
#    machine's pip can get the CPU-only wheel V+cpu (its find-links, an index it is
#    configured with, or --torch-wheel FILE), the script serves it to the build on 127.0.0.1
#    and pip in the build takes it.
# 3. docker build --network host (pip in the build reaches the package index as this machine
#    does, and the local wheel server), tagged quadnav:latest (--tag).
#
# Options:
#   --base-image IMAGE   build on IMAGE (a Python 3.11 image with pip)
#   --debootstrap        build on the local debootstrap image, never try a registry
#   --rebuild-base       make the debootstrap image again even if it exists
#   --mirror URL         Debian mirror for debootstrap (default: this machine's apt sources,
#                        else http://deb.debian.org/debian; or QUADNAV_DEBIAN_MIRROR)
#   --torch-wheel FILE   the CPU-only torch wheel to serve to the build
#   --no-torch-wheel     serve no wheel: the build takes torch from pip's index
#   --tag TAG            image name (default quadnav:latest)
#   -h, --help           this text
# Everything after `--` goes to `docker build` (e.g. --build-arg PIP_EXTRA_INDEX_URL=...).
# Environment: DOCKER_HOST (which engine), QUADNAV_CACHE (where the wheel is kept; default
# ${XDG_CACHE_HOME:-~/.cache}/quadnav), QUADNAV_WHEEL_PORT (the wheel server's port on
# 127.0.0.1, 47470; another free one if it is taken).
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
PYTHON_IMAGE="python:3.11-slim"
LOCAL_BASE="quadnav-base:bookworm"
SUITE="bookworm"   # Python 3.11, the version the image's wheels are for
TAG="quadnav:latest"
BASE_IMAGE=""
MODE="auto"        # auto | given | debootstrap
REBUILD_BASE=0
MIRROR="${QUADNAV_DEBIAN_MIRROR:-}"
TORCH_WHEEL=""
SERVE_TORCH=1
CACHE="${QUADNAV_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/quadnav}"
WHEEL_PORT="${QUADNAV_WHEEL_PORT:-47470}"
BUILD_ARGS=()

say() { printf 'build-image: %s\n' "$*" >&2; }
die() { printf 'build-image: error: %s\n' "$*" >&2; exit 1; }
usage() { sed -n '2,/^set -euo/p' "${BASH_SOURCE[0]}" | sed '$d' | sed 's/^# \{0,1\}//'; }

while [ $# -gt 0 ]; do
    case "$1" in
        --base-image) [ $# -ge 2 ] || die "--base-image needs an image name"
                      BASE_IMAGE="$2"; MODE="given"; shift 2 ;;
        --debootstrap) MODE="debootstrap"; shift ;;
        --rebuild-base) REBUILD_BASE=1; shift ;;
        --mirror) [ $# -ge 2 ] || die "--mirror needs a URL"; MIRROR="$2"; shift 2 ;;
        --torch-wheel) [ $# -ge 2 ] || die "--torch-wheel needs a file"
                       TORCH_WHEEL="$2"; shift 2 ;;
        --no-torch-wheel) SERVE_TORCH=0; shift ;;
        --tag) [ $# -ge 2 ] || die "--tag needs a name"; TAG="$2"; shift 2 ;;
        -h|--help) usage; exit 0 ;;
        --) shift; BUILD_ARGS=("$@"); break ;;
        *) die "unknown option $1 (see --help)" ;;
    esac
done

command -v docker >/dev/null || die "the docker command is not installed (Debian: apt-get install docker.io)"
command -v python3 >/dev/null || die "python3 is not installed (Debian: apt-get install python3)"
docker version --format '{{.Server.Version}}' >/dev/null 2>&1 \
    || die "no Docker engine answers at ${DOCKER_HOST:-unix:///var/run/docker.sock}: start dockerd, or set DOCKER_HOST"

TMP="$(mktemp -d "${TMPDIR:-/tmp}/quadnav-build.XXXXXX")"
SERVER_PID=""
cleanup() {
    if [ -n "$SERVER_PID" ]; then kill "$SERVER_PID" 2>/dev/null || true; wait "$SERVER_PID" 2>/dev/null || true; fi
    rm -rf "$TMP"
}
trap cleanup EXIT
trap 'exit 130' INT TERM

have_image() { docker image inspect "$1" >/dev/null 2>&1; }

debian_mirror() {  # this machine's Debian mirror (its apt sources), else deb.debian.org
    local url
    url="$(cat /etc/apt/sources.list.d/*.sources 2>/dev/null | sed -n 's/^URIs:[[:space:]]*//p' \
           | tr ' ' '\n' | grep -v -e security -e '^$' | head -n1 || true)"
    if [ -z "$url" ]; then
        url="$(cat /etc/apt/sources.list /etc/apt/sources.list.d/*.list 2>/dev/null \
               | awk '$1 == "deb" { for (i = 2; i <= NF; i++) if ($i ~ /^(https?|file):/) { print $i; break } }' \
               | grep -v security | head -n1 || true)"
    fi
    echo "${url:-http://deb.debian.org/debian}"
}

make_local_base() {  # quadnav-base:bookworm: Debian minbase, python3, pip, venv
    [ "$(id -u)" = 0 ] || die "making the base image with debootstrap needs root (or give --base-image IMAGE)"
    command -v debootstrap >/dev/null || die "debootstrap is not installed (Debian: apt-get install debootstrap)"
    local mirror="${MIRROR:-$(debian_mirror)}" rootfs="$TMP/rootfs" started=$SECONDS
    say "making $LOCAL_BASE with debootstrap from $mirror (about a minute)"
    debootstrap --variant=minbase --include=python3,python3-pip,python3-venv,hostname,ca-certificates \
        "$SUITE" "$rootfs" "$mirror" >"$TMP/debootstrap.log" 2>&1 \
        || { tail -n 20 "$TMP/debootstrap.log" >&2; die "debootstrap failed (log above)"; }
    # pip may install into the system Python: the image is the environment.
    rm -f "$rootfs"/usr/lib/python3*/EXTERNALLY-MANAGED
    ln -sf python3 "$rootfs/usr/bin/python"
    [ -e "$rootfs/usr/bin/pip" ] || ln -s pip3 "$rootfs/usr/bin/pip"
    # This machine's CA bundle, so that pip in the build trusts what pip here trusts.
    if [ -f /etc/ssl/certs/ca-certificates.crt ]; then
        cp /etc/ssl/certs/ca-certificates.crt "$rootfs/etc/ssl/certs/ca-certificates.crt"
    fi
    rm -rf "$rootfs"/var/cache/apt/archives/*.deb "$rootfs"/var/lib/apt/lists/* "$rootfs"/tmp/*
    tar -C "$rootfs" -c . | docker import \
        --change 'ENV PIP_CERT=/etc/ssl/certs/ca-certificates.crt' \
        --change 'ENV LANG=C.UTF-8' \
        --change 'CMD ["python3"]' - "$LOCAL_BASE" >/dev/null
    rm -rf "$rootfs"
    say "made $LOCAL_BASE in $((SECONDS - started)) s"
}

case "$MODE" in
    given)
        if ! have_image "$BASE_IMAGE"; then
            say "pulling $BASE_IMAGE"
            docker pull "$BASE_IMAGE" >/dev/null || die "cannot pull $BASE_IMAGE (no registry? leave out --base-image to make a local one)"
        fi ;;
    auto)
        if have_image "$PYTHON_IMAGE" || docker pull "$PYTHON_IMAGE" >/dev/null 2>&1; then
            BASE_IMAGE="$PYTHON_IMAGE"
        else
            say "$PYTHON_IMAGE cannot be pulled (no registry reachable): using $LOCAL_BASE"
            MODE="debootstrap"
        fi ;;
esac
if [ "$MODE" = debootstrap ]; then
    BASE_IMAGE="$LOCAL_BASE"
    if [ "$REBUILD_BASE" = 1 ] || ! have_image "$LOCAL_BASE"; then
        make_local_base
    else
        say "reusing $LOCAL_BASE (--rebuild-base makes it again)"
    fi
fi

# torch: the CPU-only wheel of the pinned version, for the image's Python (3.11) and machine.
FIND_LINKS=""
if [ "$SERVE_TORCH" = 1 ]; then
    torch_version="$(sed -n 's/^[[:space:]]*"torch==\([^"+]*\)".*/\1/p' "$ROOT/pyproject.toml" | head -n1)"
    [ -n "$torch_version" ] || die "no torch==VERSION pin in $ROOT/pyproject.toml"
    wheels="$TMP/wheels"
    mkdir -p "$wheels" "$CACHE/wheels"
    if [ -n "$TORCH_WHEEL" ]; then
        [ -f "$TORCH_WHEEL" ] || die "--torch-wheel $TORCH_WHEEL: no such file"
        ln -s "$(cd "$(dirname "$TORCH_WHEEL")" && pwd)/$(basename "$TORCH_WHEEL")" "$wheels/"
    else
        arch="$(uname -m)"
        cached="$(ls "$CACHE/wheels"/torch-"$torch_version"+cpu-cp311-cp311-*_"$arch".whl 2>/dev/null | head -n1 || true)"
        if [ -z "$cached" ]; then
            say "looking for torch $torch_version+cpu with this machine's pip"
            if python3 -m pip download --quiet --no-deps --only-binary=:all: --dest "$CACHE/wheels" \
                    --python-version 3.11 --implementation cp --abi cp311 \
                    --platform "manylinux_2_28_$arch" "torch==$torch_version+cpu" >"$TMP/pip.log" 2>&1; then
                cached="$(ls "$CACHE/wheels"/torch-"$torch_version"+cpu-*.whl | head -n1)"
            fi
        fi
        if [ -n "$cached" ]; then
            ln -s "$cached" "$wheels/"
        else
            say "warning: this machine's pip has no torch $torch_version+cpu wheel; the build takes torch"
            say "  from pip's index (the CUDA build, several GB). For the CPU build: --torch-wheel FILE,"
            say "  or -- --build-arg PIP_EXTRA_INDEX_URL=https://download.pytorch.org/whl/cpu"
            SERVE_TORCH=0
        fi
    fi
fi
if [ "$SERVE_TORCH" = 1 ]; then
    # A file server on 127.0.0.1, for the build only. Its address is a build argument, part of
    # the dependencies layer's cache key: the same port every time (another one if it is taken).
    python3 - "$wheels" "$TMP/port" "$WHEEL_PORT" >"$TMP/server.log" 2>&1 <<'EOF' &
import functools, http.server, os, sys
handler = functools.partial(http.server.SimpleHTTPRequestHandler, directory=sys.argv[1])
try:
    server = http.server.ThreadingHTTPServer(("127.0.0.1", int(sys.argv[3])), handler)
except OSError:
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
with open(sys.argv[2] + ".tmp", "w") as f:
    f.write(str(server.server_address[1]))
os.rename(sys.argv[2] + ".tmp", sys.argv[2])
server.serve_forever()
EOF
    SERVER_PID=$!
    for _ in $(seq 100); do [ -s "$TMP/port" ] || ! kill -0 "$SERVER_PID" 2>/dev/null && break; sleep 0.1; done
    [ -s "$TMP/port" ] || { cat "$TMP/server.log" >&2; die "the wheel server did not start"; }
    FIND_LINKS="http://127.0.0.1:$(cat "$TMP/port")/"
    say "serving $(ls "$wheels") at $FIND_LINKS"
fi

# The build context: what the Dockerfile copies, nothing else (no virtual environment, no runs).
mapfile -t sources < <(sed -n 's/^COPY[[:space:]]\+//p' "$ROOT/deploy/Dockerfile" | grep -v -e '--from=' \
                       | awk '{ NF--; print }' | tr ' ' '\n' | grep -v -e '^--' -e '^$' | sort -u)
printf '%s\n' "${sources[@]}" | grep -qx deploy || sources+=(deploy/Dockerfile)
started=$SECONDS
say "building $TAG on $BASE_IMAGE"
tar -C "$ROOT" -c --exclude=__pycache__ --exclude='*.pyc' --exclude='*.egg-info' \
        "${sources[@]}" \
    | docker build --network host -f deploy/Dockerfile -t "$TAG" \
        --build-arg "BASE_IMAGE=$BASE_IMAGE" --build-arg "PIP_FIND_LINKS=$FIND_LINKS" \
        ${BUILD_ARGS[@]+"${BUILD_ARGS[@]}"} - \
    || die "docker build failed (output above)"
# The images this tag had before, now untagged (not the layers a next build reuses).
docker image prune --force --filter label=org.opencontainers.image.title=quadnav >/dev/null || true
size="$(docker image inspect --format '{{.Size}}' "$TAG")"
say "built $TAG in $((SECONDS - started)) s: $((size / 1000000)) MB, base $BASE_IMAGE"
