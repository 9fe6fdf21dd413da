#!/usr/bin/env bash
# Create a virtual environment (when missing), install quatsync with the extras a command needs, and compile
# the simulator's numba kernels once (they are cached on disk, so the first run does not pay for it).
#
#   bash scripts/setup.sh          # .venv: the train extra only, what `python -m train.main` uses (scripts/main.sh)
#   bash scripts/setup.sh test     # .venv: train, dev, torchrl, benchmarl, tianshou, jax and video (scripts/test.sh)
#   bash scripts/setup.sh rllib    # .venv-rllib: rllib, train and dev (Ray RLlib pins gymnasium 1.2.x)
#
# A later `setup.sh test` on a main .venv adds the missing extras; nothing is reinstalled while pyproject.toml
# and constraints.txt are unchanged. torch is pinned by constraints.txt to the CPU build.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null 2>&1 || PY=python3
case "${1:-main}" in
    main) venv=.venv; extras="train" ;;
    test) venv=.venv; extras="train,dev,torchrl,benchmarl,tianshou,jax,video" ;;
    rllib) venv=.venv-rllib; extras="rllib,train,dev" ;;
    *) echo "usage: bash scripts/setup.sh [main|test|rllib]" >&2; exit 2 ;;
esac
if [ ! -x "$venv/bin/python" ]; then
    "$PY" -m venv "$venv"
fi
# one stamp per set of extras: a test set-up after a main one installs what is missing
stamp=$venv/.quatsync-installed-${extras//,/-}
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ] || [ constraints.txt -nt "$stamp" ]; then
    echo "[setup] installing quatsync[$extras] into $venv ..." >&2
    "$venv/bin/python" -m pip install -q --upgrade pip
    "$venv/bin/python" -m pip install -q -c constraints.txt torch==2.13.0
    "$venv/bin/python" -m pip install -q -c constraints.txt -e ".[$extras]"
    echo "[setup] compiling the numba kernels (cached on disk) ..." >&2
    "$venv/bin/python" scripts/warm_kernels.py
    touch "$stamp"
fi
# warm the numba disk cache (one reset and step compile the step's stages), so a new user's first step is fast
"$venv/bin/python" -c "import quatsync_env as q; e = q.parallel_env(); e.reset(seed=0); e.step({a: e.action_space(a).sample() for a in e.agents})"
