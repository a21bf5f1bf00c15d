#!/usr/bin/env bash
# Builds the services' image from the release binary: stages the binary, the native libraries
# it loads (found with ldd in the set-up's .deps), the task models and the font, then
# `docker build`s deploy/Dockerfile over that folder. Also makes the shared-secret file and the
# TLS certificates the compose files mount (deploy/secrets/) where there are none.
#
#   deploy/image.sh [--base IMAGE] [--tag TAG] [--binary PATH]
#     --base    base image (default debian:bookworm-slim if present locally, else the local
#               equivalent from deploy/base-image.sh, made on demand)
#     --tag     image name (default ptn:latest)
#     --binary  a release `ptn` already built (default: cargo build --release)
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
base="" tag="ptn:latest" binary=""
while [ $# -gt 0 ]; do
    case "$1" in
        --base) base=$2; shift 2 ;;
        --tag) tag=$2; shift 2 ;;
        --binary) binary=$2; shift 2 ;;
        *) echo "image.sh: unknown argument '$1' (use --base IMAGE, --tag TAG, --binary PATH)" >&2; exit 2 ;;
    esac
done
if [ -z "$base" ]; then
    if docker image inspect debian:bookworm-slim >/dev/null 2>&1; then
        base=debian:bookworm-slim
    else
        base=ptn-base:bookworm
        deploy/base-image.sh "$base"
    fi
fi

deploy/setup.sh
if [ -z "$binary" ]; then
    cargo build --release --locked -p ptn
    binary=target/release/ptn
fi
[ -x "$binary" ] || { echo "image.sh: no executable at $binary" >&2; exit 1; }
stage=$(mktemp -d /tmp/ptn-image.XXXXXX)
trap 'rm -rf "$stage"' EXIT
opt="$stage/opt/ptn"
mkdir -p "$opt/bin" "$opt/lib" "$opt/share/assets" "$opt/share/fonts"
# Line tables are kept in the build for backtraces; the image does without.
objcopy --strip-debug "$binary" "$opt/bin/ptn"
# Every library the binary loads from the set-up (not the system's), by its soname.
deps=$(readlink -f .deps)
ldd "$binary" |
    awk -v deps="$deps" -v link="$PWD/.deps" 'index($3, deps) == 1 || index($3, link) == 1 { print $1, $3 }' |
    while read -r soname path; do
        cp -L "$path" "$opt/lib/$soname"
        strip --strip-unneeded "$opt/lib/$soname" 2>/dev/null || true
    done
if ! [ -e "$opt/lib/libtorch_cpu.so" ] || ! [ -e "$opt/lib/libmujoco.so.3.17.0" ]; then
    echo "image.sh: the binary does not load libtorch_cpu/libmujoco from .deps" >&2
    exit 1
fi
cp .deps/assets/*.xml .deps/assets/LICENSE "$opt/share/assets/"
cp .deps/fonts/DejaVuSans.ttf .deps/fonts/LICENSE_DEJAVU "$opt/share/fonts/"
cp deploy/NOTICE "$opt/NOTICE"

docker build --quiet -f deploy/Dockerfile --build-arg "BASE=$base" -t "$tag" "$stage" >/dev/null
echo "image $tag (base $base): $(docker image inspect --format '{{.Size}}' "$tag" | awk '{printf "%.0f MB", $1/1e6}')"

secret=deploy/secrets/ptn_token
if ! [ -s "$secret" ]; then
    mkdir -p deploy/secrets
    chmod 700 deploy/secrets
    head -c 32 /dev/urandom | od -An -tx1 | tr -d ' \n' > "$secret"
    # Readable by the containers' user; the folder keeps it from other users of this host.
    chmod 644 "$secret"
    echo "made the shared secret $secret"
fi
# A first CA and certificates for TLS (kept if there are some already).
deploy/certs.sh --out deploy/secrets
