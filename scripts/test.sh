#!/usr/bin/env bash
# The README's test command: bootstrap .venv with every extra, then run the default test set.
# Extra arguments go to pytest (e.g. scripts/test.sh -m slow).
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/bootstrap.sh train,dev,cluster
exec .venv/bin/python -m pytest -q "$@"
