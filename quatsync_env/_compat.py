"""Compatibility with configurations saved by earlier versions, kept apart from :mod:`quatsync_env.config`.

``SyncConfig`` once held the controller's settings (:data:`MOVED_FIELDS`); a saved config that still has
them loads with them dropped (a warning when they were not the defaults), and passing them to
``SyncConfig`` names where they went. This module goes in version :data:`REMOVAL_VERSION`: a config saved
with those fields will then be refused as any unknown key is.
"""

from __future__ import annotations

import functools
import warnings
from typing import Any

import numpy as np

REMOVAL_VERSION = "0.3.0"
"""The package version that removes this module."""

MOVED_FIELDS = {
    "aux_quat0": "baselines.VelocityFreeController(config, aux_quat0=...)",
    "controller_gains": "baselines.VelocityFreeController(config, gains=...) (the paper's: "
    "baselines.Gains.paper(mode); a named scenario's: baselines.Gains.for_scenario(name))",
}
"""Controller settings that were ``SyncConfig`` fields (the environment never read them), and where they are now."""


def refuse_moved(keys: Any) -> None:
    moved = [k for k in MOVED_FIELDS if k in keys]
    if moved:
        raise TypeError(
            "; ".join(f"{k} moved to {MOVED_FIELDS[k]}: SyncConfig holds no controller state" for k in moved)
        )


def refusing_moved(init: Any) -> Any:
    """``SyncConfig.__init__`` that names the new place of a moved field instead of Python's bare
    "unexpected keyword argument" (``functools.wraps`` keeps the signature the dataclass wrote)."""

    @functools.wraps(init)
    def __init__(self: Any, *args: Any, **kwargs: Any) -> None:
        refuse_moved(kwargs)
        init(self, *args, **kwargs)

    return __init__


def drop_moved(d: dict[str, Any]) -> None:
    """Remove the :data:`MOVED_FIELDS` from a saved config dict, warning when one held a non-default value."""
    from .config import _plain
    from .scenarios import PAPER_GAINS  # both import config, which imports this module

    for k in MOVED_FIELDS:
        if k not in d:
            continue
        v = d.pop(k)
        if k == "aux_quat0":
            default = v is None or np.allclose(np.asarray(v, dtype=float), [0.0, 0.0, 0.0, 1.0], rtol=0, atol=1e-12)
        else:
            ref = PAPER_GAINS.get(d.get("mode", "leaderless"), {})
            default = v is None or _plain(v) == _plain(ref)
        if not default:
            warnings.warn(f"ignored {k} = {v!r} of a saved config: it moved to {MOVED_FIELDS[k]}", stacklevel=3)
