"""List the benchmarks in bench/: name, the first line of each script's docstring, and how
long it takes from the docstring's ``Takes:`` line (``make bench``).

A script states its duration as one docstring line, e.g. ``Takes: about 6 min on 2 cores
(measured: time .venv/bin/python bench/client.py)``; a script without one is listed as
"duration not stated" rather than guessed. Modules that only serve another benchmark say
so in their first line and are listed too.
"""

from __future__ import annotations

import ast
import re
import sys
from pathlib import Path

TAKES = re.compile(r"^\s*Takes:\s*(.+)$", re.MULTILINE)


def describe(path: Path) -> tuple[str, str]:
    doc = ast.get_docstring(ast.parse(path.read_text())) or ""
    first = doc.strip().splitlines()[0] if doc.strip() else "(no docstring)"
    takes = TAKES.search(doc)
    return first, takes.group(1).strip() if takes else "duration not stated"


def main(root: Path) -> int:
    rows = [(p.stem, *describe(p)) for p in sorted(root.glob("*.py")) if not p.name.startswith("_")]
    width = max(len(name) for name, _, _ in rows)
    for name, first, takes in rows:
        print(f"{name:<{width}}  {first}")
        print(f"{'':<{width}}  takes: {takes}   (.venv/bin/python bench/{name}.py)")
    return 0


if __name__ == "__main__":
    sys.exit(main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).resolve().parents[1] / "bench"))
