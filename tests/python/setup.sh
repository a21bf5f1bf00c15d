#!/usr/bin/env bash
# Creates the Python environment the tests compare against (Gymnasium's own MuJoCo tasks,
# safetensors) in the download cache, reused by later runs, and prints its interpreter's path.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
cache="${PTN_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/ptn}"
venv="$cache/venv-tests"
stamp="$venv/.requirements-$(sha256sum "$here/requirements.txt" | cut -c1-16)"

command -v python3 >/dev/null || { echo "python setup: error: python3 is needed (apt-get install python3 python3-venv)" >&2; exit 1; }
if [ ! -f "$stamp" ]; then
  echo "python setup: creating $venv with $(grep -v "^#" "$here/requirements.txt" | tr "\n" " ")" >&2
  rm -rf "$venv"
  python3 -m venv "$venv" || { echo "python setup: error: python3 -m venv failed (apt-get install python3-venv)" >&2; exit 1; }
  "$venv/bin/python" -m pip install --quiet --disable-pip-version-check \
    --find-links "$cache/wheels" -r "$here/requirements.txt"
  touch "$stamp"
fi
echo "$venv/bin/python"
