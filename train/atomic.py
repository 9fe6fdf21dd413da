"""Atomic file writes: a file is either its complete old version, its complete new one, or absent.

Every writer in ``train/`` (models, checkpoints, VecNormalize statistics, results, config.json)
writes to a temporary file in the target's folder, flushes it to disk and renames it over the
target with ``os.replace`` (atomic on POSIX and Windows within one file system). A process killed
mid-write leaves at most a ``.<name>.tmp-<pid>-<n><suffix>`` file behind, which no reader picks up.
"""

from __future__ import annotations

import itertools
import os
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any

_counter = itertools.count()
TMP_MARK = ".tmp-"


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:  # pragma: no cover - e.g. Windows cannot open folders
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover
        pass
    finally:
        os.close(fd)


@contextmanager
def atomic_path(target: str | os.PathLike, overwrite: bool = True) -> Iterator[Path]:
    """Yield a temporary path next to ``target`` (same suffix, so SB3 adds no ``.zip``); on success it
    is renamed over ``target``, on error it is deleted. ``overwrite=False`` refuses an existing target
    (``FileExistsError``), before and after writing."""
    target = Path(target)
    if not overwrite and target.exists():
        raise FileExistsError(f"{str(target)!r} already exists; refusing to overwrite it")
    tmp = target.with_name(f".{target.name}{TMP_MARK}{os.getpid()}-{next(_counter)}{target.suffix}")
    try:
        yield tmp
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        if not overwrite and target.exists():
            raise FileExistsError(f"{str(target)!r} appeared while it was written; refusing to overwrite it")
        os.replace(tmp, target)
        _fsync_dir(target.parent)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_atomic(
    target: str | os.PathLike, write: Callable[[IO[Any]], Any], mode: str = "w", overwrite: bool = True, **kw: Any
) -> Path:
    """Open a temporary file with ``open(tmp, mode, **kw)``, call ``write(fh)``, then rename it over ``target``."""
    with atomic_path(target, overwrite=overwrite) as tmp:
        with open(tmp, mode, **kw) as fh:
            write(fh)
    return Path(target)


def save_atomic(target: str | os.PathLike, save: Callable[[str], Any], overwrite: bool = True) -> Path:
    """``save(tmp_path)`` (e.g. ``model.save``, ``vecnormalize.save``, ``fig.savefig``), then rename."""
    with atomic_path(target, overwrite=overwrite) as tmp:
        save(str(tmp))
    return Path(target)
