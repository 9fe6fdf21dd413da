#!/usr/bin/env bash
# Create .venv (when missing) and install quatsync with its training, development, MARL-library and JAX extras.
# `bash scripts/setup.sh rllib` creates .venv-rllib instead: Ray RLlib pins gymnasium 1.2.x, so it gets a
# virtual environment of its own (quatsync with the rllib, train and dev extras).
# torch is pinned by constraints.txt to the CPU build that lies on this machine's disk.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null 2>&1 || PY=python3
case "${1:-main}" in
    main) venv=.venv; extras="train,dev,torchrl,benchmarl,tianshou,jax" ;;
    rllib) venv=.venv-rllib; extras="rllib,train,dev" ;;
    *) echo "usage: $0 [main|rllib]" >&2; exit 2 ;;
esac
if [ ! -x "$venv/bin/python" ]; then
    "$PY" -m venv "$venv"
fi
stamp=$venv/.quatsync-installed
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ] || [ constraints.txt -nt "$stamp" ]; then
    "$venv/bin/python" -m pip install -q --upgrade pip
    "$venv/bin/python" -m pip install -q -c constraints.txt torch==2.13.0
    "$venv/bin/python" -m pip install -q -c constraints.txt -e ".[$extras]"
    touch "$stamp"
fi
# warm the numba disk cache (one reset and step compile the step's stages), so a new user's first step is fast
"$venv/bin/python" -c "import quatsync_env as q; e = q.parallel_env(); e.reset(seed=0); e.step({a: e.action_space(a).sample() for a in e.agents})"
