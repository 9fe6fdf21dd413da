"""A JAX twin of the step (optional extra ``jax``): pure, jit-, vmap- and grad-able functions.

:mod:`quatsync_env.jax.twin` holds the stages of :mod:`quatsync_env.pipeline` as JAX functions over a
pytree state; :mod:`quatsync_env.jax.func_env` wraps them as a Gymnasium functional environment and
:mod:`quatsync_env.jax.marl` as a JaxMARL-style multi-agent environment. ``docs/jax.md`` describes
them and what differs from the numba path.
"""

from __future__ import annotations

from .twin import (
    Draws,
    TwinParams,
    TwinState,
    draw_reset,
    draw_step,
    observation,
    reference_error,
    reset,
    reset_batch,
    reset_core,
    step,
    step_batch,
    step_core,
)

__all__ = [
    "Draws",
    "TwinParams",
    "TwinState",
    "draw_reset",
    "draw_step",
    "observation",
    "reference_error",
    "reset",
    "reset_batch",
    "reset_core",
    "step",
    "step_batch",
    "step_core",
]
