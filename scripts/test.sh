#!/usr/bin/env bash
# The README's test command: bootstrap .venv with every extra, lint (ruff, with the complexity
# limit C901 15), type-check (mypy over cade/, runtime/, shield/, server/, sim/, export/:
# scripts/typecheck.py),
# then run the default test set.
# Extra arguments go to pytest (e.g. scripts/test.sh -m slow).
#
# The dashboard browser test needs headless Chromium: scripts/chromium.sh installs it when it can
# (root or passwordless sudo); when it cannot, that one test is skipped and the reason is printed
# here and in pytest's summary. CADE_REQUIRE_CHROMIUM=1 (set by .ci/run) makes that an error.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/bootstrap.sh train,dev,cluster
.venv/bin/ruff check .
.venv/bin/python scripts/typecheck.py
err="$(mktemp)"
trap 'rm -f "$err"' EXIT
if path="$(scripts/chromium.sh 2>"$err")"; then
  export CADE_CHROMIUM="$path"
elif [ -n "${CADE_REQUIRE_CHROMIUM:-}" ]; then
  echo "scripts/test.sh: error: headless Chromium is required: $(cat "$err")" >&2
  exit 2
else
  export CADE_SKIP_BROWSER_TEST="headless Chromium unavailable: $(cat "$err")"
  echo "scripts/test.sh: $CADE_SKIP_BROWSER_TEST; skipping the dashboard browser test" >&2
fi
.venv/bin/python -m pytest -q "$@"
