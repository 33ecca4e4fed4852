#!/usr/bin/env bash
# The main job on a bare CPU machine: scripted demos -> lerobot-train (jepa_wam) -> lerobot-eval.
# Usage: examples/quickstart.sh [--output_dir=DIR] [--smoke] [--overwrite] [--steps=N] ...
set -euo pipefail
cd "$(dirname "$0")/.."
[ -x .venv/bin/jepawam-quickstart ] || { python3.12 -m venv .venv && .venv/bin/pip install -e .; }
exec .venv/bin/jepawam-quickstart "$@"
