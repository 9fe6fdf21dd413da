"""The one switch between compiled and plain-Python execution of the step's stages.

Every stage of the step (:mod:`quatsync_env.pipeline`) is a plain Python function over
``(B, N, ...)`` float64 arrays, written once with scalar loops, and decorated with :func:`njit`.
With numba importable (a declared dependency) the stages are compiled and cached on disk (only the
first run after installation, or after an edit, compiles); without it, or with ``NUMBA_DISABLE_JIT=1``
in the environment, the very same functions run as ordinary Python, about three orders of magnitude
slower and with the same results (``tests/test_pipeline.py`` runs them both ways).

The cache is keyed on the source of every module a compiled function can reach. numba's own
``cache=True`` checks only the file that defines the function, so a kernel of ``pipeline.py`` loaded
from the cache would keep the previously compiled copy of a stage edited in ``dynamics.py`` (after an
edit, a ``git pull`` or a revert). Here the cache's source stamp also holds a hash of the defining
module and of every module of the package it imports, transitively (:func:`source_closure`), so any
change to them recompiles. numba still picks the cache directory (``NUMBA_CACHE_DIR``, the package's
``__pycache__`` or the user-wide cache); only the freshness check is extended
(``tests/test_jit_cache.py`` edits a stage in a copy of the package and sees the change).
"""

from __future__ import annotations

import ast
import functools
import hashlib
import os
import warnings
from pathlib import Path
from typing import TypeGuard

try:  # numba is a declared dependency, but the plain-Python execution must keep working without it
    from numba import __version__ as _numba_version
    from numba import njit as _numba_njit
    from numba.core import caching as _caching
    from numba.core.dispatcher import Dispatcher as _Dispatcher

    AVAILABLE = True
except ImportError:  # pragma: no cover - exercised only in environments without numba
    AVAILABLE = False

COMPILED = AVAILABLE and os.environ.get("NUMBA_DISABLE_JIT", "0") in ("", "0")
"""True when the stages run compiled (numba importable and not disabled)."""

_PACKAGE_DIR = Path(__file__).resolve().parent
_PACKAGE = _PACKAGE_DIR.name


def _local_imports(path: Path) -> frozenset[Path]:
    st = path.stat()
    return _parse_imports(path, st.st_mtime_ns, st.st_size)


def _is_type_checking(node: ast.AST) -> TypeGuard[ast.If]:
    t = node.test if isinstance(node, ast.If) else None
    return (isinstance(t, ast.Name) and t.id == "TYPE_CHECKING") or (
        isinstance(t, ast.Attribute) and t.attr == "TYPE_CHECKING"
    )


def _runtime_nodes(node: ast.AST):
    """Every node below ``node`` except the bodies of ``if TYPE_CHECKING:`` (never executed)."""
    for child in ast.iter_child_nodes(node):
        if _is_type_checking(child):
            for sub in child.orelse:
                yield sub
                yield from _runtime_nodes(sub)
            continue
        yield child
        yield from _runtime_nodes(child)


@functools.cache
def _parse_imports(path: Path, mtime_ns: int, size: int) -> frozenset[Path]:
    """The source files of the package modules that ``path`` imports when it runs: relative imports and
    absolute ones of this package, at module level or inside functions (a superset of what compiled
    code can reach only costs a recompile), but not those under ``if TYPE_CHECKING:``. ``from . import
    so3`` names ``so3.py``, not the package's ``__init__.py`` (whose code no compiled function reads)."""
    tree = ast.parse(path.read_bytes(), filename=str(path))
    here = path.parent
    out: set[Path] = set()

    def add(folder: Path, dotted: str) -> None:
        base = folder.joinpath(*dotted.split("."))
        for candidate in (base.with_suffix(".py"), base / "__init__.py"):
            if candidate.is_file():
                out.add(candidate.resolve())
                return

    for node in _runtime_nodes(tree):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                folder = here.parents[node.level - 2] if node.level > 1 else here
                module = node.module or ""
            elif node.module and (node.module == _PACKAGE or node.module.startswith(_PACKAGE + ".")):
                folder, module = _PACKAGE_DIR.parent, node.module
            else:
                continue
            if module:
                add(folder, module)
            for alias in node.names:  # ``from . import so3``: the names may be modules themselves
                add(folder, f"{module}.{alias.name}" if module else alias.name)
        elif isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name == _PACKAGE or alias.name.startswith(_PACKAGE + "."):
                    add(_PACKAGE_DIR.parent, alias.name)
    return frozenset(out)


def source_closure(path: str | Path) -> list[Path]:
    """``path`` and every package module it imports, directly or through others, sorted."""
    todo = [Path(path).resolve()]
    seen: set[Path] = set()
    while todo:
        p = todo.pop()
        if p in seen:
            continue
        seen.add(p)
        todo.extend(_local_imports(p) - seen)
    return sorted(seen)


@functools.cache
def _closure_hash(path: str, stamp: tuple[tuple[str, int, int], ...]) -> str:
    # ``stamp`` (mtimes and sizes) is part of the memoisation key, so an edit while running re-hashes
    h = hashlib.sha256()
    for p in source_closure(path):
        # named relative to the package's parent, so a copy of the package elsewhere hashes the same
        h.update(str(p.relative_to(_PACKAGE_DIR.parent) if p.is_relative_to(_PACKAGE_DIR.parent) else p).encode())
        h.update(b"\0")
        h.update(p.read_bytes())
        h.update(b"\0")
    return h.hexdigest()


def source_hash(path: str | Path) -> str:
    """SHA-256 over the sources of :func:`source_closure` of ``path`` (the part of the compile cache's
    source stamp that numba lacks)."""
    files = source_closure(path)
    stamp = tuple((str(p), p.stat().st_mtime_ns, p.stat().st_size) for p in files)
    return _closure_hash(str(Path(path).resolve()), stamp)


if AVAILABLE:

    class _ClosureStampedLocator(_caching._CacheLocator):
        """The locator numba chose for a function, with the source stamp extended by
        :func:`source_hash` of the function's file (the cache path and file names unchanged)."""

        def __init__(self, inner, py_file: str) -> None:
            self._inner = inner
            self._py_file = py_file

        def ensure_cache_path(self):
            return self._inner.ensure_cache_path()

        def get_cache_path(self):
            return self._inner.get_cache_path()

        def get_source_stamp(self):
            return (self._inner.get_source_stamp(), "quatsync-source-closure", source_hash(self._py_file))

        def get_disambiguator(self):
            return self._inner.get_disambiguator()

        @classmethod
        def from_function(cls, py_func, py_file):  # pragma: no cover - built by _ClosureCacheImpl only
            raise NotImplementedError

    class _ClosureCacheImpl(_caching.CompileResultCacheImpl):
        def __init__(self, py_func) -> None:
            super().__init__(py_func)
            py_file = py_func.__code__.co_filename
            if os.path.isfile(py_file):  # a placeholder file name (an interactive cell) keeps numba's stamp
                self._locator = _ClosureStampedLocator(self._locator, py_file)

    class _ClosureFunctionCache(_caching.FunctionCache):
        """numba's per-function disk cache, fresh only while every module the function reaches is
        unchanged (see the module docstring)."""

        _impl_class = _ClosureCacheImpl


def _enable_cache(dispatcher):
    if not isinstance(dispatcher, _Dispatcher):  # NUMBA_DISABLE_JIT=1: numba returned the function
        return dispatcher
    if not isinstance(getattr(dispatcher, "_cache", None), _caching.NullCache):  # pragma: no cover
        # a numba whose dispatcher no longer keeps its cache there: without a cache the stages would
        # recompile in every process, so use numba's own (fresh only while the defining file is unchanged)
        warnings.warn(
            f"numba {_numba_version}: cannot key the compile cache on the imported modules' sources; edits to a "
            "stage in another module need the package's __pycache__/*.nbi removed",
            RuntimeWarning,
            stacklevel=3,
        )
        dispatcher.enable_caching()
        return dispatcher
    dispatcher._cache = _ClosureFunctionCache(dispatcher.py_func)  # what Dispatcher.enable_caching sets
    return dispatcher


def njit(func=None, /, *, cache: bool = True, **kwargs):
    """``numba.njit(**kwargs)`` with the disk cache keyed on :func:`source_closure` (``cache=True``)
    when numba is importable, else the identity decorator. Use as ``@njit`` or ``@njit(inline="always")``
    (no eager signatures: they would compile before the cache is attached)."""
    if func is not None and not callable(func):
        raise TypeError(f"njit takes the function to compile or keyword options only, got {func!r}")
    if not AVAILABLE:
        return func if func is not None else (lambda f: f)

    def decorate(f):
        d = _numba_njit(**kwargs)(f)
        return _enable_cache(d) if cache else d

    return decorate(func) if func is not None else decorate


def rows(container, block):
    """The named tuple class ``container`` built from the rows of the array ``block``, in field order
    (``block[k]`` is field ``k``; ``block.shape[0] == len(container._fields)``). A block of rows crosses
    into compiled code as one array; compiled, this is resolved at compile time (no loop, no list)."""
    return container(*block)


if AVAILABLE:
    from numba.extending import overload as _overload

    @_overload(rows)
    def _rows(container, block):
        cls = container.instance_class
        fields = ", ".join(f"block[{k}]" for k in range(len(cls._fields)))
        namespace = {"cls": cls}
        exec(f"def impl(container, block):\n    return cls({fields})\n", namespace)  # one line per arity
        return namespace["impl"]
