#!/usr/bin/env bash
# Quick start: set up .venv, generate a ScanNet-format scene, complete its most hidden object
# with every stage of O2-Recon on the default settings, and score it against ground truth.
# Extra arguments go to `o2recon demo` (e.g. --small for a small scene in a few minutes).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec .venv/bin/o2recon demo demo "$@"
