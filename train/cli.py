"""The command lines of the training scripts: a CleanRL-style ``Args`` dataclass -> argparse.

Field ``foo_bar`` becomes ``--foo-bar``, its help text comes from ``field(metadata={"help": ...})`` and its
default is shown. ``bool`` fields take an optional value (``--flag``, ``--flag false``), ``int`` fields also
accept ``2e6`` and ``2_000_000``, ``list`` fields take any number of values; every script also has
``--list-scenarios``. :func:`parse_args` turns a ``validate`` ``ValueError`` into a usage error (exit status 2).
"""

from __future__ import annotations

import argparse
import dataclasses
from typing import Any

from quatsync_env.scenarios import SCENARIOS

from . import common


def _parse_bool(s: str) -> bool:
    v = s.strip().lower()
    if v in ("1", "true", "yes", "y", "on"):
        return True
    if v in ("0", "false", "no", "n", "off"):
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


def build_parser(args_cls: type, description: str) -> argparse.ArgumentParser:
    """An argparse parser from a CleanRL-style ``Args`` dataclass: field ``foo_bar`` -> ``--foo-bar``;
    the docstring attribute comments are not available at runtime, so help text comes from
    ``field(metadata={"help": ...})``."""
    p = argparse.ArgumentParser(
        description=common.plain_roles(description),  # the module docstring, its Sphinx roles as plain text
        formatter_class=_HelpFormatter,
        epilog="scenarios:\n" + scenario_lines(),
    )
    p.add_argument("--list-scenarios", action=_ListScenarios, help="print the scenario names and descriptions")
    for f in dataclasses.fields(args_cls):
        flag = "--" + f.name.replace("_", "-")
        help_ = f.metadata.get("help", "")
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]
        kind = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))
        if kind == "bool":
            p.add_argument(flag, type=_parse_bool, nargs="?", const=True, default=default, help=help_)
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
        else:
            p.add_argument(flag, type=str, default=default, help=help_)
    return p


def parse_args(args_cls: type, argv: list[str] | None, description: str, validate: Any = None):
    """Parse ``argv`` into ``args_cls``; ``validate(args)`` raising ``ValueError`` becomes a usage error
    (the parser's usage line and the message, exit status 2), as a bad type does."""
    parser = build_parser(args_cls, description)
    ns = parser.parse_args(argv)
    if validate is not None:
        try:
            validate(args_cls(**vars(ns)))
        except (ValueError, TypeError) as e:  # TypeError: an unknown SyncConfig key in --override
            parser.error(str(e))
    return args_cls(**vars(ns))
