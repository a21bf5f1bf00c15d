#!/usr/bin/env bash
# Makes a self-signed CA and, signed by it, a server certificate for the learner and the
# evaluator and a client certificate for actors and the evaluator (mutual TLS), for a test or
# a first deployment. Keep ca.key off the hosts that run services; replace the lot with your
# own PKI's certificates in production.
#
#   deploy/certs.sh [--out DIR] [--name NAME]... [--ip ADDR]... [--days N] [--force]
#     --out    folder to write (default deploy/secrets)
#     --name   a DNS name the server certificate carries (repeat; default: learner,
#              evaluator, localhost)
#     --ip     an IP address it carries (repeat; default 127.0.0.1 and ::1)
#     --days   validity (default 825)
#     --force  replace certificates that exist
#
# Writes ca.pem, ca.key, server.pem, server.key, client.pem, client.key. Existing files are
# kept unless --force, so that running it again does not break running services.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
out=deploy/secrets days=825 force=0 names=() ips=()
while [ $# -gt 0 ]; do
    case "$1" in
        --out) out=$2; shift 2 ;;
        --name) names+=("$2"); shift 2 ;;
        --ip) ips+=("$2"); shift 2 ;;
        --days) days=$2; shift 2 ;;
        --force) force=1; shift ;;
        *) echo "certs.sh: unknown argument '$1' (use --out DIR, --name NAME, --ip ADDR, --days N, --force)" >&2; exit 2 ;;
    esac
done
command -v openssl >/dev/null || { echo "certs.sh: openssl is not installed (apt-get install openssl)" >&2; exit 1; }
[ ${#names[@]} -gt 0 ] || names=(learner evaluator localhost)
[ ${#ips[@]} -gt 0 ] || ips=(127.0.0.1 ::1)
if [ -s "$out/server.pem" ] && [ "$force" = 0 ]; then
    echo "certs.sh: $out/server.pem exists; kept (--force to replace)"
    exit 0
fi
mkdir -p "$out"
chmod 700 "$out"
work=$(mktemp -d /tmp/ptn-certs.XXXXXX)
trap 'rm -rf "$work"' EXIT
san=""
for n in "${names[@]}"; do san+="DNS:$n,"; done
for i in "${ips[@]}"; do san+="IP:$i,"; done
san=${san%,}

openssl req -x509 -new -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -days "$days" \
    -subj "/CN=PTN test CA" -keyout "$work/ca.key" -out "$work/ca.pem" \
    -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" 2>/dev/null
issue() { # name, common name, extensions
    openssl req -new -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -subj "/CN=$2" \
        -keyout "$work/$1.key" -out "$work/$1.csr" 2>/dev/null
    printf '%s\n' "$3" > "$work/$1.ext"
    openssl x509 -req -in "$work/$1.csr" -CA "$work/ca.pem" -CAkey "$work/ca.key" -CAcreateserial \
        -days "$days" -extfile "$work/$1.ext" -out "$work/$1.pem" 2>/dev/null
}
issue server "PTN server" "basicConstraints=CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=serverAuth
subjectAltName=$san"
issue client "PTN actor" "basicConstraints=CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=clientAuth"
for f in ca.pem ca.key server.pem server.key client.pem client.key; do
    cp "$work/$f" "$out/$f"
    # Readable by the containers' user; the folder keeps them from other users of this host.
    chmod 644 "$out/$f"
done
chmod 600 "$out/ca.key"
echo "certs.sh: CA and certificates in $out (server names: $san)"
