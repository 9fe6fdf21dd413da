"""Build the API reference (HTML, from the docstrings) with pdoc: ``python scripts/api_docs.py [OUT_DIR]``.

Every module of quatsync_env, baselines and train is documented (quatsync_env's ``__all__`` hides most of
its submodules from pdoc's own walk, so they are named explicitly, each once), except the RLlib training modules,
which import Ray (it lives in .venv-rllib). Default output: ``api/``. The docstrings' Sphinx roles
(``:func:`x```, ``:class:`~a.b.C```, ...) are rendered as pdoc's linked inline code. A pdoc warning is an
error here (``tests/test_docs.py`` builds the reference).
"""

from __future__ import annotations

import pkgutil
import re
import sys
import warnings
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # this checkout's packages, not another installed copy
PACKAGES = ("quatsync_env", "baselines", "train")
SKIP = ("train.rllib", "train.rllib_bench")
ROLE = re.compile(r":(?:py:)?(?:func|class|meth|mod|data|attr|obj|exc|const):`~?([^`<]+?)(?:\s*<([^>]+)>)?`")


def plain_roles(text: str) -> str:
    """``:func:`~a.b.c``` -> ```a.b.c``` (Markdown inline code, which pdoc links to the object's page)."""
    return ROLE.sub(lambda m: f"`{(m.group(2) or m.group(1)).strip()}`", text)


def modules() -> list[str]:
    """The module specs for pdoc: each package, and each submodule its walk would not reach."""
    import pdoc.extract

    specs: list[str] = []
    seen: set[str] = set()
    for pkg in PACKAGES:
        mod = __import__(pkg)
        names = [] if pkg == "train" else [pkg]  # the train package page would import the RLlib modules too
        names += [m.name for m in pkgutil.walk_packages(mod.__path__, pkg + ".") if m.name not in SKIP]
        for name in names:
            if name in seen:
                continue
            specs.append(name)
            seen.update(pdoc.extract.walk_specs([name]))
    return specs


def _namedtuple_annotations(specs: list[str]) -> None:
    # typing.NamedTuple builds __new__ in a module of its own ("namedtuple_X"), where pdoc cannot resolve
    # the class's string annotations: give __new__ the class's module
    for name in specs:
        mod = sys.modules.get(name) or __import__(name, fromlist=["_"])
        for obj in vars(mod).values():
            if isinstance(obj, type) and issubclass(obj, tuple) and hasattr(obj, "_fields"):
                if getattr(obj.__new__, "__module__", "").startswith("namedtuple_"):
                    obj.__new__.__module__ = obj.__module__


def main(out: str = "api") -> Path:
    import pdoc
    import pdoc.docstrings

    convert = pdoc.docstrings.convert
    pdoc.docstrings.convert = lambda doc, fmt, src: convert(plain_roles(doc), fmt, src)
    path = Path(out)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # zero warnings: each one fails the build
        warnings.filterwarnings("ignore", category=DeprecationWarning)  # third-party imports
        # the batched TorchRL env inherits EnvBase's members, whose annotations name torchrl's own optional
        # collector classes (imported only for its type checker): those two warnings are torchrl's, not ours
        warnings.filterwarnings("ignore", message=r"Error parsing type annotation .* Import of \w*Collector failed")
        specs = modules()
        _namedtuple_annotations(specs)
        pdoc.pdoc(*specs, output_directory=path)
    return path


if __name__ == "__main__":
    print(main(*sys.argv[1:2]))
