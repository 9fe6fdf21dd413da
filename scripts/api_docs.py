"""Build the API reference (HTML, from the docstrings) with pdoc: ``python scripts/api_docs.py [OUT_DIR]``.

Every module of quatsync_env, baselines and train is listed explicitly (quatsync_env's ``__all__`` would
otherwise hide its submodules from pdoc), except the RLlib training modules, which import Ray (it lives in
.venv-rllib). Default output: ``api/``.
"""

from __future__ import annotations

import pkgutil
import sys
from pathlib import Path

PACKAGES = ("quatsync_env", "baselines", "train")
SKIP = ("train.rllib", "train.rllib_bench")


def modules() -> list[str]:
    out = []
    for pkg in PACKAGES:
        mod = __import__(pkg)
        if pkg != "train":  # the train package page would import every submodule, the RLlib ones too
            out.append(pkg)
        out += [m.name for m in pkgutil.walk_packages(mod.__path__, pkg + ".") if m.name not in SKIP]
    return out


def main(out: str = "api") -> Path:
    import pdoc

    path = Path(out)
    pdoc.pdoc(*modules(), output_directory=path)
    return path


if __name__ == "__main__":
    print(main(*sys.argv[1:2]))
