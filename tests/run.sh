#!/usr/bin/env bash
# The whole test suite: sets up the native dependencies and the Python environment the parity
# test compares against (both cached outside the checkout), then runs every test.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
deploy/setup.sh
# Debian packages the tests use: debootstrap (the container tests' base image), iproute2,
# iptables and curl (the multi-host test's namespaces, packet loss and metrics), openssl
# (certificates), from Debian's package mirror when missing.
missing=()
if command -v docker >/dev/null && ! command -v debootstrap >/dev/null; then missing+=(debootstrap); fi
command -v ip >/dev/null || missing+=(iproute2)
command -v iptables >/dev/null || missing+=(iptables)
command -v curl >/dev/null || missing+=(curl)
command -v openssl >/dev/null || missing+=(openssl)
if [ ${#missing[@]} -gt 0 ]; then
    sudo=""; [ "$(id -u)" = 0 ] || sudo=sudo
    $sudo apt-get install -y -q "${missing[@]}" >/dev/null ||
        { $sudo apt-get update -q >/dev/null && $sudo apt-get install -y -q "${missing[@]}" >/dev/null; }
fi
tests/python/setup.sh >/dev/null
cargo test --release --workspace "$@"
