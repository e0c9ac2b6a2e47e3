"""Checks that docs/architecture.md lists every module of imupose/ and no module that does not exist.

    python tools/check_architecture_doc.py          # exit 1 with the differences; .ci/run runs it
    python tools/check_architecture_doc.py --rows   # table rows for missing modules, from their docstrings

A module is listed when its path under imupose/ appears in backquotes in a table row (`| \`io/bvh.py\` | ...`).
"""

from __future__ import annotations

import ast
import pathlib
import re
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "architecture.md"
PKG = ROOT / "imupose"


def modules() -> set[str]:
    """Paths of the subpackages' modules relative to imupose/ (the package's own __init__/__main__ excluded)."""
    return {str(p.relative_to(PKG)) for p in PKG.glob("*/*.py") if p.name != "__init__.py"}


def listed(text: str) -> set[str]:
    return set(re.findall(r"^\| `([a-z_]+/[a-z_0-9]+\.py)` \|", text, flags=re.M))


def summary(rel: str) -> str:
    doc = ast.get_docstring(ast.parse((PKG / rel).read_text())) or ""
    return doc.split("\n\n")[0].replace("\n", " ")


def main(argv: list[str]) -> int:
    have, doc = modules(), listed(DOC.read_text())
    missing, stale = sorted(have - doc), sorted(doc - have)
    if "--rows" in argv:
        for m in missing:
            print(f"| `{m}` | {summary(m)} |")
        return 0
    for m in missing:
        print(f"docs/architecture.md: module imupose/{m} is not listed (`--rows` prints a row for it)")
    for m in stale:
        print(f"docs/architecture.md: lists imupose/{m}, which does not exist")
    if not (missing or stale):
        print(f"docs/architecture.md: all {len(have)} modules listed")
    return 1 if missing or stale else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
