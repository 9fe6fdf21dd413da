#!/usr/bin/env bash
# Type-check quatsync_env and baselines with mypy ([tool.mypy] in pyproject.toml) in .venv, set up with the
# test extras (mypy comes with the dev extra; jax, matplotlib and gymnasium are needed for their types).
#
#   bash scripts/typecheck.sh            # the packages listed in [tool.mypy] files
#   bash scripts/typecheck.sh quatsync_env/render.py
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh test
.venv/bin/python -m mypy "$@"
