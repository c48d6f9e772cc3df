#!/usr/bin/env bash
# The figures the documentation shows, made by the project's own commands (about 20 s).
# Usage: bash scripts/make-doc-figures.sh [OUT] [DURATION]
#   OUT       where the figures go (default docs/figures)
#   DURATION  simulated seconds (default: the whole paper path; the tests pass 2)
set -euo pipefail
cd "$(dirname "$0")/.."
OUT="${1:-docs/figures}"
PY="${PYTHON:-.venv/bin/python}"
ARGS=(--scenario all --out "$OUT/simulate" --quiet)
if [ -n "${2:-}" ]; then ARGS+=(--duration "$2"); fi
"$PY" -m rtalloc simulate "${ARGS[@]}" >/dev/null
cp "$OUT"/simulate/fig*.png "$OUT"/
rm -rf "$OUT/simulate"
ls "$OUT"/*.png
