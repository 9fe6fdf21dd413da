"""The command lines of every ``python -m train.*`` script: one style, one parser helper.

A dataclass script: a CleanRL-style ``Args`` dataclass -> argparse (:func:`build_parser`, :func:`parse_args`).
Field ``foo_bar`` becomes ``--foo-bar``, its help text comes from ``field(metadata={"help": ...})`` and its
default is shown. ``bool`` fields are ``--flag`` / ``--no-flag`` (``argparse.BooleanOptionalAction``; the
older spelling ``--flag false`` is still read), ``int`` fields also accept ``2e6`` and ``2_000_000``,
``list`` fields take any number of values; every script also has ``--list-scenarios``. A hand-written
parser starts from :func:`parser`, which gives the same usage line (``usage: python -m train.NAME``) and
help layout.

:func:`run` is every script's ``__main__``: it turns a user mistake (``ValueError``, a missing or
unwritable file) into one usage-style line on stderr (``python -m train.NAME: error: ...``, exit status 2)
instead of a traceback, and Ctrl-C into one line (exit status 130; a training run saves a checkpoint
first and says how to resume, :class:`Interrupted`); warnings print as one line each. ``QUATSYNC_TRACEBACK=1``
shows the traceback (and the warnings' source lines).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
from collections.abc import Callable, Sequence
from typing import Any

from quatsync_env.scenarios import SCENARIOS

from . import common

_TRUE = ("1", "true", "yes", "y", "on")
_FALSE = ("0", "false", "no", "n", "off")


class Interrupted(Exception):
    """Ctrl-C during training, after the run saved a checkpoint: the message says where and how to resume.
    :func:`run` prints it as one line (exit status 130)."""


def _parse_bool(s: str) -> bool:
    v = s.strip().lower()
    if v in _TRUE:
        return True
    if v in _FALSE:
        return False
    raise argparse.ArgumentTypeError(f"expected a boolean, got {s!r}")


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """Defaults in the flag help; the description (a module docstring) keeps its paragraphs."""


def _parse_int(s: str) -> int:
    """An integer count, also written ``2e6`` or ``2_000_000``."""
    try:
        return int(s.replace("_", ""))
    except ValueError:
        pass
    try:
        v = float(s.replace("_", ""))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {s!r}") from None
    if not (v == v and abs(v) != float("inf") and v.is_integer()):
        raise argparse.ArgumentTypeError(f"expected an integer, got {s!r}")
    return int(v)


def scenario_lines() -> str:
    """``name: first line of its docstring`` for every named scenario."""
    out = []
    for name, fn in SCENARIOS.items():
        doc = common.plain_text((fn.__doc__ or "").split("\n\n")[0])  # plain text: no Sphinx roles
        out.append(f"  {name}: {doc}")
    return "\n".join(out)


class _ListScenarios(argparse.Action):
    def __init__(self, option_strings, dest, **kwargs):
        super().__init__(option_strings, dest, nargs=0, default=argparse.SUPPRESS, **kwargs)

    def __call__(self, parser, namespace, values, option_string=None):
        print(scenario_lines())
        parser.exit()


def module_name(module: str) -> str:
    """``train.ppo`` for a module's ``__name__`` (also when it runs as ``python -m train.ppo``, ``__main__``)."""
    if module == "__main__":
        spec = getattr(sys.modules.get("__main__"), "__spec__", None)
        if spec is not None and spec.name:
            return spec.name.removesuffix(".__main__")
    return module


def prog(module: str) -> str:
    """The usage line's program: ``python -m train.ppo``."""
    return f"python -m {module_name(module)}"


def parser(module: str, description: str | None, epilog: str | None = None, **kw: Any) -> argparse.ArgumentParser:
    """An ``ArgumentParser`` in the scripts' style: ``usage: python -m train.NAME``, defaults shown, the
    description's paragraphs kept. Boolean flags: ``add_argument("--x", action=argparse.BooleanOptionalAction)``
    (and :func:`parse_known_bools` for the older ``--x false`` spelling)."""
    return argparse.ArgumentParser(
        prog=prog(module),
        description=None if description is None else common.plain_roles(description),  # Sphinx roles as plain text
        epilog=None if epilog is None else common.plain_roles(epilog),
        formatter_class=_HelpFormatter,
        **kw,
    )


def bool_flags(p: argparse.ArgumentParser) -> set[str]:
    """The ``--x`` spellings of the parser's ``BooleanOptionalAction`` flags."""
    return {
        o
        for a in p._actions
        if isinstance(a, argparse.BooleanOptionalAction)
        for o in a.option_strings
        if not o.startswith("--no-")
    }


def legacy_bools(argv: Sequence[str], flags: set[str]) -> list[str]:
    """Rewrite the older boolean spelling to ``--x`` / ``--no-x``: ``--x false`` and ``--x=false`` (any of
    1/0, true/false, yes/no, on/off); ``--no-x VALUE`` and a value that is no boolean are left for argparse."""
    out: list[str] = []
    it = list(argv)
    k = 0
    while k < len(it):
        a = it[k]
        name, eq, val = a.partition("=")
        if name in flags and eq and val.strip().lower() in _TRUE + _FALSE:
            out.append(name if _parse_bool(val) else "--no-" + name[2:])
        elif a in flags and k + 1 < len(it) and it[k + 1].strip().lower() in _TRUE + _FALSE:
            out.append(a if _parse_bool(it[k + 1]) else "--no-" + a[2:])
            k += 1
        else:
            out.append(a)
        k += 1
    return out


def parse(p: argparse.ArgumentParser, argv: Sequence[str] | None) -> argparse.Namespace:
    """``p.parse_args`` after :func:`legacy_bools` (``argv`` None: ``sys.argv[1:]``)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    return p.parse_args(legacy_bools(argv, bool_flags(p)))


def build_parser(args_cls: type, description: str) -> argparse.ArgumentParser:
    """An argparse parser from a CleanRL-style ``Args`` dataclass: field ``foo_bar`` -> ``--foo-bar``;
    the docstring attribute comments are not available at runtime, so help text comes from
    ``field(metadata={"help": ...})``."""
    p = parser(args_cls.__module__, description, epilog="scenarios:\n" + scenario_lines())
    p.add_argument("--list-scenarios", action=_ListScenarios, help="print the scenario names and descriptions")
    for f in dataclasses.fields(args_cls):
        flag = "--" + f.name.replace("_", "-")
        help_ = f.metadata.get("help", "")
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]
        kind = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))
        if kind == "bool":
            p.add_argument(flag, action=argparse.BooleanOptionalAction, default=default, help=help_)
        elif kind == "int":
            p.add_argument(flag, type=_parse_int, default=default, help=help_)
        elif kind == "float":
            p.add_argument(flag, type=float, default=default, help=help_)
        elif kind.startswith("list"):
            p.add_argument(flag, nargs="*", default=list(default), help=help_)
        elif kind in ("str | None", "Optional[str]"):
            p.add_argument(flag, type=str, default=default, help=help_)
        elif kind in ("int | None", "Optional[int]"):
            p.add_argument(flag, type=_parse_int, default=default, help=help_)
        elif kind in ("float | None", "Optional[float]"):
            p.add_argument(flag, type=float, default=default, help=help_)
        else:
            p.add_argument(flag, type=str, default=default, help=help_)
    return p


def parse_args(args_cls: type, argv: list[str] | None, description: str, validate: Any = None):
    """Parse ``argv`` into ``args_cls``; ``validate(args)`` raising ``ValueError`` becomes a usage error
    (the parser's usage line and the message, exit status 2), as a bad type does."""
    p = build_parser(args_cls, description)
    ns = parse(p, argv)
    if validate is not None:
        try:
            validate(args_cls(**vars(ns)))
        except (ValueError, TypeError) as e:  # TypeError: an unknown SyncConfig key in --override
            p.error(str(e))
    return args_cls(**vars(ns))


USER_ERRORS: tuple[type[BaseException], ...] = (ValueError, OSError)
"""What :func:`run` reports as a one-line error: bad values, missing, existing or unwritable files."""


def run(main: Callable[[list[str] | None], Any], argv: list[str] | None = None) -> Any:
    """A script's ``__main__``: ``main(argv)``, with a user mistake reported as one line on stderr,
    ``python -m train.NAME: error: MESSAGE`` (exit status 2), and Ctrl-C as one line (exit status 130);
    :class:`Interrupted` carries the training scripts' where-to-resume message. ``QUATSYNC_TRACEBACK=1``
    lets the exception through (with its traceback)."""
    import warnings

    name = prog(main.__module__)
    shown = warnings.showwarning
    if not os.environ.get("QUATSYNC_TRACEBACK"):

        def one_line(message, category, filename, lineno, file=None, line=None):  # no source line under it
            print(f"{name}: {category.__name__}: {message}", file=sys.stderr if file is None else file, flush=True)

        warnings.showwarning = one_line
    try:
        return main(sys.argv[1:] if argv is None else argv)
    except Interrupted as e:
        if os.environ.get("QUATSYNC_TRACEBACK"):
            raise
        print(f"{name}: interrupted: {e}", file=sys.stderr, flush=True)
        raise SystemExit(130) from None
    except KeyboardInterrupt:
        if os.environ.get("QUATSYNC_TRACEBACK"):
            raise
        print(f"{name}: interrupted (Ctrl-C)", file=sys.stderr, flush=True)
        raise SystemExit(130) from None
    except USER_ERRORS as e:
        if os.environ.get("QUATSYNC_TRACEBACK"):
            raise
        msg = str(e) if not isinstance(e, OSError) or not e.filename else _os_message(e)
        print(f"{name}: error: {msg}", file=sys.stderr, flush=True)
        raise SystemExit(2) from None
    finally:
        warnings.showwarning = shown


def _os_message(e: OSError) -> str:
    """``[Errno 13] Permission denied: 'x'`` -> ``'x': permission denied``."""
    what = (e.strerror or type(e).__name__).lower()
    return f"{e.filename!r}: {what}" + (f" ({e.filename2!r})" if e.filename2 else "")
