#!/usr/bin/env bash
# The whole test suite: sets up the native dependencies and the Python environment the parity
# test compares against (both cached outside the checkout), then runs every test.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
deploy/setup.sh
# Debian packages the tests use: debootstrap (the container tests' base image), iproute2,
# iptables and curl (the multi-host test's namespaces, packet loss and metrics), openssl
# (certificates), EGL, Mesa and ffmpeg (rendering), from Debian's package mirror when missing.
missing=()
if command -v docker >/dev/null && ! command -v debootstrap >/dev/null; then missing+=(debootstrap); fi
command -v ip >/dev/null || missing+=(iproute2)
command -v iptables >/dev/null || missing+=(iptables)
command -v curl >/dev/null || missing+=(curl)
command -v openssl >/dev/null || missing+=(openssl)
# Rendering: EGL with Mesa's software rasteriser, and ffmpeg for MP4.
ldconfig -p | grep -q 'libEGL.so.1 ' || missing+=(libegl1)
ldconfig -p | grep -q 'libEGL_mesa.so.0 ' || missing+=(libegl-mesa0 libgl1-mesa-dri)
command -v ffmpeg >/dev/null || missing+=(ffmpeg)
if [ ${#missing[@]} -gt 0 ]; then
    sudo=""; [ "$(id -u)" = 0 ] || sudo=sudo
    $sudo apt-get install -y -q "${missing[@]}" >/dev/null ||
        { $sudo apt-get update -q >/dev/null && $sudo apt-get install -y -q "${missing[@]}" >/dev/null; }
fi
tests/python/setup.sh >/dev/null
cargo test --release --workspace "$@"
