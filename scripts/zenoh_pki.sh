#!/usr/bin/env bash
# Make a certificate authority and one TLS certificate per Zenoh node (EC P-256, openssl).
#
#   scripts/zenoh_pki.sh OUT_DIR [DAYS] NAME...      e.g. scripts/zenoh_pki.sh pki 365 runtime camera monitor
#
# Writes OUT_DIR/ca.pem (+ ca.key: keep it off the vehicle) and OUT_DIR/NAME.pem, NAME.key for
# each NAME. The certificate's common name is NAME: the identity `access_control` matches
# (cert_common_names). Every certificate names localhost and 127.0.0.1; set ZENOH_PKI_SAN to
# add more, e.g. ZENOH_PKI_SAN="DNS:uav0.local,IP:10.0.0.5". Private keys are mode 600.
set -euo pipefail
if [[ $# -lt 3 ]]; then
  echo "usage: $0 OUT_DIR DAYS NAME..." >&2
  exit 2
fi
out=$1 days=$2
shift 2
command -v openssl >/dev/null || { echo "$0: openssl is not installed" >&2; exit 2; }
mkdir -p "$out"
umask 077
san="DNS:localhost,IP:127.0.0.1${ZENOH_PKI_SAN:+,$ZENOH_PKI_SAN}"
if [[ ! -f "$out/ca.pem" ]]; then
  openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -days "$days" \
    -keyout "$out/ca.key" -out "$out/ca.pem" -subj "/CN=cade-zenoh-ca" 2>/dev/null
fi
for name in "$@"; do
  openssl req -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes \
    -keyout "$out/$name.key" -out "$out/$name.csr" -subj "/CN=$name" 2>/dev/null
  printf 'subjectAltName=%s\nextendedKeyUsage=serverAuth,clientAuth\n' "$san" > "$out/$name.ext"
  openssl x509 -req -in "$out/$name.csr" -CA "$out/ca.pem" -CAkey "$out/ca.key" \
    -CAcreateserial -days "$days" -extfile "$out/$name.ext" -out "$out/$name.pem" 2>/dev/null
  rm -f "$out/$name.csr" "$out/$name.ext"
  chmod 644 "$out/$name.pem"
done
chmod 644 "$out/ca.pem"
echo "certificates for $* in $out (CA: $out/ca.pem)"
