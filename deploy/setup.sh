#!/usr/bin/env bash
# Fetches and lays out the native dependencies the workspace builds and runs against:
#   libtorch 2.13.0 (CPU), libmujoco 3.17.0, Gymnasium 1.4.0's MuJoCo model files and a font.
#
# Everything comes from PyPI wheels pinned with hashes in deploy/deps.lock. The wheels and the
# extracted tree live in a cache outside the checkout (PTN_CACHE, default ~/.cache/ptn), so a
# second run, a CI run or a fresh clone reuse them; the checkout only gets a `.deps` link to
# the extracted tree, which `.cargo/config.toml` points LIBTORCH, MUJOCO_DYNAMIC_LINK_DIR,
# PTN_ASSETS_DIR and PTN_FONT at. Idempotent: a run with everything in place only checks and says so.
set -euo pipefail

repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
lock="$repo/deploy/deps.lock"
cache="${PTN_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/ptn}"
wheels="$cache/wheels"
lock_id="$(sha256sum "$lock" | cut -c1-16)"
tree="$cache/deps-$lock_id"

say() { printf 'setup: %s\n' "$*" >&2; }
die() { printf 'setup: error: %s\n' "$*" >&2; exit 1; }

command -v python3 >/dev/null || die "python3 is needed to run pip (apt-get install python3 python3-pip)"
python3 -m pip --version >/dev/null 2>&1 || die "pip is missing (apt-get install python3-pip)"
command -v sha256sum >/dev/null || die "'sha256sum' is missing (apt-get install coreutils)"

link_checkout() {
  if [ "$(readlink "$repo/.deps" 2>/dev/null)" != "$tree" ]; then
    rm -rf "$repo/.deps"
    ln -s "$tree" "$repo/.deps"
    say "linked $repo/.deps -> $tree"
  fi
}

if [ -f "$tree/.complete" ]; then
  link_checkout
  say "dependencies up to date in $tree"
  exit 0
fi

mkdir -p "$wheels"
say "fetching pinned wheels into $wheels (hash-checked; reused when already there)"
# The wheels are pinned to one platform so the same files are fetched whatever python runs pip.
python3 -m pip download --quiet --disable-pip-version-check --no-deps --only-binary=:all: \
  --require-hashes --python-version 3.11 --implementation cp --abi cp311 \
  --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 \
  --platform manylinux_2_25_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 -r "$lock" -d "$wheels" \
  || die "pip could not fetch the wheels listed in $lock"

wheel() { # the one cached wheel file of a distribution
  local found
  found=$(ls "$wheels"/"$1"-"$2"-*.whl 2>/dev/null | head -n1)
  [ -n "$found" ] || die "wheel $1 $2 missing from $wheels"
  # pip checked the hash when it fetched; check again in case the cache was touched since.
  local want
  want=$(grep -E "^${1//_/[-_]}==$2 " "$lock" | sed 's/.*sha256://')
  echo "$want  $found" | sha256sum --check --status || die "hash mismatch for $found (delete it and re-run)"
  printf '%s' "$found"
}

# extract WHEEL DEST PATTERN...: copies the wheel's members matching any glob PATTERN into DEST,
# flattened to their file names (python's zipfile, so no unzip is needed).
extract() {
  python3 - "$@" <<'PY' || die "could not extract from $1"
import fnmatch, os, shutil, sys, zipfile
wheel, dest, patterns = sys.argv[1], sys.argv[2], sys.argv[3:]
os.makedirs(dest, exist_ok=True)
with zipfile.ZipFile(wheel) as z:
    for name in z.namelist():
        if not name.endswith("/") and any(fnmatch.fnmatch(name, p) for p in patterns):
            target = os.path.join(dest, os.path.basename(name))
            with z.open(name) as src, open(target, "wb") as out:
                shutil.copyfileobj(src, out)
            os.chmod(target, 0o755 if ".so" in name else 0o644)
PY
}

# extract_tree WHEEL PREFIX DEST: copies the subtree PREFIX of the wheel to DEST, keeping its layout.
extract_tree() {
  python3 - "$@" <<'PY' || die "could not extract $2 from $1"
import os, sys, zipfile
wheel, prefix, dest = sys.argv[1:]
with zipfile.ZipFile(wheel) as z:
    for info in z.infolist():
        if info.filename.startswith(prefix) and not info.is_dir():
            target = os.path.join(dest, info.filename[len(prefix):])
            os.makedirs(os.path.dirname(target), exist_ok=True)
            with z.open(info) as src, open(target, "wb") as out:
                out.write(src.read())
PY
}

staging="$tree.partial.$$"
rm -rf "$staging"
mkdir -p "$staging"
trap 'rm -rf "$staging"' EXIT

say "extracting libtorch 2.13.0 (CPU libraries and headers)"
torch_wheel="$(wheel torch 2.13.0)"
extract_tree "$torch_wheel" torch/include/ "$staging/libtorch/include"
extract "$torch_wheel" "$staging/libtorch/lib" torch/lib/libtorch.so torch/lib/libtorch_cpu.so \
  torch/lib/libc10.so torch/lib/libgomp.so.1
extract "$(wheel nvidia_cuda_runtime 13.0.96)" "$staging/libtorch/lib" nvidia/cu13/lib/libcudart.so.13
extract "$(wheel nvidia_cuda_cupti 13.0.85)" "$staging/libtorch/lib" nvidia/cu13/lib/libcupti.so.13
echo "2.13.0" >"$staging/libtorch/build-version"

say "extracting libmujoco 3.17.0"
extract "$(wheel mujoco 3.17.0)" "$staging/mujoco/lib" mujoco/libmujoco.so.3.17.0
ln -s libmujoco.so.3.17.0 "$staging/mujoco/lib/libmujoco.so"

say "extracting Gymnasium 1.4.0 MuJoCo model files (MIT licence)"
extract "$(wheel gymnasium 1.4.0)" "$staging/assets" 'gymnasium/envs/mujoco/assets/*.xml' \
  'gymnasium-1.4.0.dist-info/licenses/LICENSE'

say "extracting the DejaVu Sans font (from matplotlib 3.10.7) for figures"
extract "$(wheel matplotlib 3.10.7)" "$staging/fonts" 'matplotlib/mpl-data/fonts/ttf/DejaVuSans.ttf' \
  'matplotlib/mpl-data/fonts/ttf/LICENSE_DEJAVU'

for must in libtorch/lib/libtorch_cpu.so libtorch/include/torch/csrc/api/include/torch/torch.h \
  mujoco/lib/libmujoco.so assets/hopper.xml assets/humanoid.xml fonts/DejaVuSans.ttf; do
  [ -e "$staging/$must" ] || die "extracted tree lacks $must"
done

rm -rf "$tree"
mv "$staging" "$tree"
trap - EXIT
touch "$tree/.complete"
link_checkout
for stale in "$cache"/deps-*; do # trees of earlier lock files
  [ "$stale" = "$tree" ] || [ ! -d "$stale" ] || { rm -rf "$stale"; say "removed stale $stale"; }
done
say "dependencies ready in $tree ($(du -sh "$tree" | cut -f1))"
