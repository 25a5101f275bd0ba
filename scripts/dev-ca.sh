#!/usr/bin/env bash
# A development CA for scipad's mutual TLS (not for production: the CA key sits beside the
# certificates).
#
#   scripts/dev-ca.sh OUT_DIR [NAME...]
#
# Writes OUT_DIR/ca.pem (and ca-key.pem), and for each NAME (default: coord worker)
# OUT_DIR/NAME.pem and OUT_DIR/NAME-key.pem: a certificate signed by the CA, valid for TLS
# servers and clients, with subject alternative names localhost, 127.0.0.1, ::1 and NAME
# itself (so a Kubernetes Service or host name can be a NAME). Extra names for one
# certificate: NAME=dns1,dns2 (e.g. worker=scipad-workers-0.scipad-workers).
# An existing CA in OUT_DIR is reused, so certificates can be added later. Keys are mode 0600.
#
#   scipad-coord  --tls-cert OUT/coord.pem  --tls-key OUT/coord-key.pem  --tls-ca OUT/ca.pem ...
#   scipad-worker --tls-cert OUT/worker.pem --tls-key OUT/worker-key.pem --tls-ca OUT/ca.pem ...
set -euo pipefail

if [[ $# -lt 1 || $1 == -h || $1 == --help ]]; then
  sed -n '2,15p' "$0" | sed 's/^# \{0,1\}//'
  exit 2
fi
command -v openssl >/dev/null || { echo "dev-ca.sh: openssl is not installed" >&2; exit 1; }

out=$1
shift
names=("$@")
[[ ${#names[@]} -gt 0 ]] || names=(coord worker)
mkdir -p "$out"
umask 077

if [[ ! -f $out/ca.pem || ! -f $out/ca-key.pem ]]; then
  openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -days 365 \
    -subj "/CN=scipad development CA" \
    -addext "basicConstraints=critical,CA:TRUE" \
    -addext "keyUsage=critical,keyCertSign,cRLSign" \
    -keyout "$out/ca-key.pem" -out "$out/ca.pem" 2>/dev/null
fi

for spec in "${names[@]}"; do
  name=${spec%%=*}
  extra=
  [[ $spec == *=* ]] && extra=${spec#*=}
  [[ $name =~ ^[A-Za-z0-9._-]+$ ]] || { echo "dev-ca.sh: bad name: $name" >&2; exit 1; }
  san="DNS:localhost,IP:127.0.0.1,IP:::1,DNS:$name"
  if [[ -n $extra ]]; then
    IFS=, read -r -a more <<<"$extra"
    for d in "${more[@]}"; do san+=",DNS:$d"; done
  fi
  ext=$(mktemp)
  trap 'rm -f "$ext"' EXIT
  printf '%s\n' \
    "basicConstraints=critical,CA:FALSE" \
    "keyUsage=critical,digitalSignature,keyEncipherment" \
    "extendedKeyUsage=serverAuth,clientAuth" \
    "subjectAltName=$san" >"$ext"
  openssl req -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -subj "/CN=$name" \
    -keyout "$out/$name-key.pem" -out "$out/$name.csr" 2>/dev/null
  openssl x509 -req -in "$out/$name.csr" -CA "$out/ca.pem" -CAkey "$out/ca-key.pem" \
    -CAcreateserial -days 365 -extfile "$ext" -out "$out/$name.pem" 2>/dev/null
  rm -f "$out/$name.csr" "$ext"
  chmod 600 "$out/$name-key.pem"
  echo "$out/$name.pem $out/$name-key.pem ($san)"
done
chmod 644 "$out/ca.pem" "$out"/*.pem 2>/dev/null || true
chmod 600 "$out/ca-key.pem" "$out"/*-key.pem
echo "$out/ca.pem: the CA (--tls-ca)"
