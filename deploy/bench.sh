#!/usr/bin/env bash
# Deployment benchmark: the image's size (and its base's), and cold start: from
# `compose up` of a fresh project (no volume, no containers) to the learner's first published
# weights version, read from its /metrics; then `compose down -v`.
#
#   deploy/bench.sh [--image TAG] [--actors N]     (image from deploy/image.sh)
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")"
image=ptn:latest actors=2
while [ $# -gt 0 ]; do
    case "$1" in
        --image) image=$2; shift 2 ;;
        --actors) actors=$2; shift 2 ;;
        *) echo "bench.sh: unknown argument '$1' (use --image TAG, --actors N)" >&2; exit 2 ;;
    esac
done
if command -v docker-compose >/dev/null; then compose=(docker-compose); else compose=(docker compose); fi
docker image inspect "$image" >/dev/null 2>&1 || { echo "bench.sh: no image $image; run deploy/image.sh" >&2; exit 1; }

mb() { docker image inspect --format '{{.Size}}' "$1" | awk '{printf "%.0f", $1/1e6}'; }
base=$(docker image inspect --format '{{index .Config.Labels "ptn.base"}}' "$image" 2>/dev/null || true)
echo "machine: $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | sed 's/^ //'), $(nproc) cores"
echo "image $image: $(mb "$image") MB"
if [ -n "$base" ] && docker image inspect "$base" >/dev/null 2>&1; then
    echo "  base $base: $(mb "$base") MB; PTN layers: $(( $(mb "$image") - $(mb "$base") )) MB"
fi

free_port() { python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])'; }
export COMPOSE_PROJECT_NAME="ptnbench$$" PTN_IMAGE="$image"
export PTN_LEARNER_METRICS_PORT=$(free_port) PTN_EVALUATOR_PORT=$(free_port) PTN_EVALUATOR_METRICS_PORT=$(free_port)
trap '"${compose[@]}" down -v --remove-orphans --timeout 20 >/dev/null 2>&1 || true' EXIT

version() {
    curl -s --max-time 2 "http://127.0.0.1:$PTN_LEARNER_METRICS_PORT/metrics" |
        awk '$1 == "ptn_learner_weights_version" { print $2 }'
}
start=$(date +%s.%N)
"${compose[@]}" up -d --scale "actor=$actors" >/dev/null 2>&1
up=$(date +%s.%N)
first_metrics=""
while :; do
    v=$(version || true)
    now=$(date +%s.%N)
    if [ -n "$v" ] && [ -z "$first_metrics" ]; then first_metrics=$now; fi
    if [ -n "$v" ] && [ "${v%.*}" -ge 1 ]; then break; fi
    if (( $(echo "$now - $start > 300" | bc) )); then echo "bench.sh: no weights version after 300 s" >&2; exit 1; fi
    sleep 0.2
done
printf 'cold start, %s actors: compose up returned after %.1f s; learner answering after %.1f s; first weights version after %.1f s\n' \
    "$actors" "$(echo "$up - $start" | bc)" "$(echo "$first_metrics - $start" | bc)" "$(echo "$now - $start" | bc)"
