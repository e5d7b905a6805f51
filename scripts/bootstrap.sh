#!/usr/bin/env bash
# Create (or refresh) the project's virtual environment in .venv.
#   scripts/bootstrap.sh            runtime only (no torch)
#   scripts/bootstrap.sh train,dev  with extras; torch is installed first, pinned,
#                                   so that no newer (CUDA) build is pulled in.
set -euo pipefail
cd "$(dirname "$0")/.."
extras="${1:-}"
py="${PYTHON:-python3}"
if [ ! -x .venv/bin/python ]; then
  "$py" -m venv .venv
  .venv/bin/python -m pip install -q --upgrade pip
fi
stamp=".venv/.cade-installed-${extras:-runtime}"
want="$(cat pyproject.toml | sha256sum | cut -c1-16)"
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  if [[ ",$extras," == *",train,"* ]]; then
    .venv/bin/python -m pip install -q "torch==2.13.0"
  fi
  target="."
  [ -n "$extras" ] && target=".[$extras]"
  .venv/bin/python -m pip install -q -e "$target"
  echo "$want" > "$stamp"
fi
