#!/usr/bin/env bash
# Make headless Chromium available for the dashboard browser test (Debian's chromium package):
# prints its path and exits 0, or prints why not to stderr and exits 1. Installs it when missing
# and this user may (root, or passwordless sudo) — as .ci/run always did.
set -uo pipefail
if [ -n "${CADE_CHROMIUM:-}" ]; then
  [ -x "$CADE_CHROMIUM" ] && { echo "$CADE_CHROMIUM"; exit 0; }
  echo "CADE_CHROMIUM=$CADE_CHROMIUM is not an executable" >&2; exit 1
fi
found() { command -v chromium || command -v chromium-browser; }
found && exit 0
command -v apt-get >/dev/null 2>&1 || { echo "chromium is not installed and there is no apt-get" >&2; exit 1; }
install='apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium'
if [ "$(id -u)" = 0 ]; then
  sh -c "$install" >/dev/null 2>&1 || { echo "apt-get install chromium failed" >&2; exit 1; }
elif sudo -n true 2>/dev/null; then
  sudo -n sh -c "$install" >/dev/null 2>&1 || { echo "sudo apt-get install chromium failed" >&2; exit 1; }
else
  echo "chromium is not installed and this user cannot install it (not root, no passwordless sudo)" >&2
  exit 1
fi
found || { echo "chromium is still missing after apt-get install" >&2; exit 1; }
