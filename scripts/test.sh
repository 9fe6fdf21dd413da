#!/usr/bin/env bash
# Set up .venv (the test extras) and .venv-rllib if needed, lint, run the whole test suite (slow tests
# included) in .venv (gymnasium 1.4), then the RLlib tests and the environment tests in .venv-rllib
# (gymnasium 1.2, as Ray pins).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh test
bash scripts/setup.sh rllib
.venv/bin/python -m ruff check .
.venv/bin/python -m pytest -q "$@"
.venv-rllib/bin/python -m pytest -q -p no:cacheprovider "$@" tests/test_rllib.py tests/test_parallel_env.py \
    tests/test_gym_env.py tests/test_vec_env.py tests/test_dynamics.py tests/test_config.py tests/test_scenarios.py
