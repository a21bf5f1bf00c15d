#!/usr/bin/env bash
# The whole test suite: sets up the native dependencies and the Python environment the parity
# test compares against (both cached outside the checkout), then runs every test.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
deploy/setup.sh
# The container tests make their base image with debootstrap (from Debian's package mirror).
if command -v docker >/dev/null && ! command -v debootstrap >/dev/null; then
    sudo=""; [ "$(id -u)" = 0 ] || sudo=sudo
    $sudo apt-get install -y -q debootstrap >/dev/null ||
        { $sudo apt-get update -q >/dev/null && $sudo apt-get install -y -q debootstrap >/dev/null; }
fi
tests/python/setup.sh >/dev/null
cargo test --release --workspace "$@"
