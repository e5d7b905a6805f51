#!/usr/bin/env bash
# The README's main job: install the torch-free runtime into .venv and run the open-loop
# evaluation of the shipped default bundle on the shipped sample video.
# Outputs go to out/demo/ (decisions.jsonl, summary.json, annotated.mp4, contact_sheet.png).
# Extra arguments go to cade-runtime (e.g. scripts/demo.sh --shield off).
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/bootstrap.sh
exec .venv/bin/cade-runtime --video sim/assets/sample_river.mp4 --out out/demo "$@"
