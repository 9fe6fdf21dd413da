"""Print (or ``--write`` into docs/environment.md) the table of every SyncConfig field, its default and its
docstring, read from quatsync_env/config.py, so the documented defaults are the code's (tests/test_docs.py)."""

from __future__ import annotations

import ast
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
BEGIN, END = "<!-- config-table:begin -->", "<!-- config-table:end -->"


def table() -> str:
    tree = ast.parse((ROOT / "quatsync_env" / "config.py").read_text())
    cls = next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == "SyncConfig")
    rows = ["| argument | default | meaning |", "|---|---|---|"]
    body = cls.body
    for k, node in enumerate(body):
        if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            default = ast.unparse(node.value) if node.value is not None else ""
            if default.startswith("field("):
                call = node.value
                kw = {k.arg: k.value for k in call.keywords}  # type: ignore[union-attr]
                default = ast.unparse(kw["default"]) if "default" in kw else "(factory)"
            doc = ""
            nxt = body[k + 1] if k + 1 < len(body) else None
            if isinstance(nxt, ast.Expr) and isinstance(getattr(nxt, "value", None), ast.Constant):
                doc = " ".join(str(nxt.value.value).split())
            rows.append(f"| `{node.target.id}` | `{default}` | {doc.replace('|', '/')} |")
    return "\n".join(rows)


def write(path: Path = ROOT / "docs" / "environment.md") -> None:
    text = path.read_text()
    a, b = text.index(BEGIN) + len(BEGIN), text.index(END)
    path.write_text(text[:a] + "\n" + table() + "\n" + text[b:])


if __name__ == "__main__":
    write() if "--write" in sys.argv else print(table())
