#!/usr/bin/env bash
# Everything the secure Zenoh example (configs/zenoh/*.json) reads, made fresh in DIR:
#
#   scripts/zenoh_secure_setup.sh configs/zenoh [DAYS]
#
#   DIR/pki/      ca.pem, and runtime/camera/monitor .pem + .key (scripts/zenoh_pki.sh)
#   DIR/secrets/  runtime/camera/monitor .password (random), credentials.txt (the user:password
#                 lines the runtime accepts), frame.key (the frame-authentication key, 32 random
#                 bytes as 64 hex digits)
#
# Private keys and secrets are mode 600. Existing secrets are kept (delete them to rotate).
# Copy to each machine only what its node needs: the camera gets ca.pem, camera.pem/.key,
# camera.password and frame.key; the monitor gets no frame key; ca.key stays off the vehicle.
set -euo pipefail
dir=${1:?usage: $0 DIR [DAYS]}
days=${2:-365}
here=$(cd "$(dirname "$0")" && pwd)
"$here/zenoh_pki.sh" "$dir/pki" "$days" runtime camera monitor
mkdir -p "$dir/secrets"
umask 077
rand() { od -An -N"$1" -tx1 /dev/urandom | tr -d ' \n'; }
for user in runtime camera monitor; do
  [[ -f "$dir/secrets/$user.password" ]] || rand 16 > "$dir/secrets/$user.password"
done
: > "$dir/secrets/credentials.txt"
for user in camera monitor; do
  echo "$user:$(cat "$dir/secrets/$user.password")" >> "$dir/secrets/credentials.txt"
done
[[ -f "$dir/secrets/frame.key" ]] || rand 32 > "$dir/secrets/frame.key"
chmod 600 "$dir"/secrets/*
echo "secrets in $dir/secrets (frame.key: camera and runtime only)"
