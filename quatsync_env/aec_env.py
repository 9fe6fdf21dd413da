"""The AEC form of :class:`~quatsync_env.parallel_env.QuatSyncParallelEnv`: PettingZoo's
``parallel_to_aec`` wrapper, with each agent's action checked when it is given.

PettingZoo's wrapper stores every agent's action and hands them all to the parallel env's ``step`` when
the last agent of the cycle acts. A bad action of an earlier agent was then refused only at that point,
and stayed stored: the cycle could not go on (every retry of the last agent raised again). Here an action
is checked (:func:`~quatsync_env.checks.check_action`: shape (3,), real, finite) before it is stored, so
the agent whose action was refused is still the one to act and a corrected action continues the cycle.
"""

from __future__ import annotations

from typing import Any

from pettingzoo.utils.conversions import parallel_to_aec_wrapper
from pettingzoo.utils.wrappers import OrderEnforcingWrapper

from .checks import check_action


class QuatSyncAECEnv(parallel_to_aec_wrapper):
    """``parallel_to_aec_wrapper`` of a ``QuatSyncParallelEnv`` that refuses a bad action at once (by the
    agent's name), leaving the cycle where it was."""

    def step(self, action: Any) -> None:
        agent = self.agent_selection
        if not (self.terminations[agent] or self.truncations[agent]):  # a dead agent's step passes None
            action = check_action(f"action for {agent}", action, (3,))
        super().step(action)


def aec_env(parallel_env: Any) -> OrderEnforcingWrapper:
    """``parallel_env`` in the AEC form, wrapped in PettingZoo's ``OrderEnforcingWrapper`` as
    ``pettingzoo.utils.parallel_to_aec`` does."""
    return OrderEnforcingWrapper(QuatSyncAECEnv(parallel_env))
