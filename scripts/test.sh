#!/usr/bin/env bash
# Sets up .venv if needed and runs the test suite (fast subset; add `-m ""` for all tests).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec .venv/bin/python -m pytest "$@"
