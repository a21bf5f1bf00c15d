#!/usr/bin/env bash
# Makes a local base image equivalent to debian:bookworm-slim, for machines that reach no image
# registry: a minimal Debian bookworm from debootstrap (Debian's package mirror is enough),
# trimmed as the slim image is, imported with `docker import`. Does nothing if it exists.
#
#   deploy/base-image.sh [IMAGE]        (default ptn-base:bookworm; DEBIAN_MIRROR to override)
set -euo pipefail
image=${1:-ptn-base:bookworm}
mirror=${DEBIAN_MIRROR:-http://deb.debian.org/debian}

if docker image inspect "$image" >/dev/null 2>&1; then
    echo "base image $image exists"
    exit 0
fi
if ! command -v debootstrap >/dev/null; then
    echo "base-image.sh: debootstrap is needed (apt-get install debootstrap)" >&2
    exit 1
fi
root=$(mktemp -d /tmp/ptn-base.XXXXXX)
trap 'rm -rf "$root"' EXIT
echo "debootstrap bookworm (minbase) from $mirror ..."
debootstrap --variant=minbase bookworm "$root" "$mirror" > "$root.log" 2>&1 || {
    tail -20 "$root.log" >&2
    echo "base-image.sh: debootstrap failed (full log $root.log)" >&2
    exit 1
}
rm -f "$root.log"
# What the slim image leaves out: documentation, manuals, translations, package lists.
rm -rf "$root"/usr/share/doc/* "$root"/usr/share/man/* "$root"/usr/share/info/* \
    "$root"/usr/share/locale/* "$root"/var/lib/apt/lists/* "$root"/var/cache/apt/*.bin \
    "$root"/var/log/*.log "$root"/tmp/*
tar -C "$root" --numeric-owner -c . |
    docker import --change 'CMD ["bash"]' --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' - "$image" >/dev/null
echo "base image $image: $(docker image inspect --format '{{.Size}}' "$image" | awk '{printf "%.0f MB", $1/1e6}')"
