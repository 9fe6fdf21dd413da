#!/usr/bin/env bash
# Set up .venv if needed, then run the main job: a short train-and-compare on the default scenario.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
.venv/bin/python -m train.main "$@"
