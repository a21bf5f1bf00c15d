#!/usr/bin/env bash
# The whole test suite: sets up the native dependencies and the Python environment the parity
# test compares against (both cached outside the checkout), then runs every test.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
deploy/setup.sh
tests/python/setup.sh >/dev/null
cargo test --release --workspace "$@"
