"""Which functions are too long to hold in one's head? Every one over the limit, longest first.

    python benchmarks/long_functions.py [--limit 60] [--root toolstudio]

A function's length is its lines from `def` (decorators left out) to its last line, nested
functions counted inside their parent and listed on their own too. Modules over 500 lines are
listed beside. JSON on stdout: {"limit", "functions": [{"name", "file", "line", "lines"}],
"modules": [{"file", "lines"}]}. Reads files only (well under a second for the package).
"""

from __future__ import annotations

import argparse
import ast
import json
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
MODULE_LIMIT = 500


def long_functions(root: Path, limit: int) -> list[dict[str, object]]:
    """Every function or method under `root` whose body spans more than `limit` lines."""
    found: list[dict[str, object]] = []
    for path in sorted(root.rglob("*.py")):
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                lines = (node.end_lineno or node.lineno) - node.lineno + 1
                if lines > limit:
                    name = node.name
                    found.append(
                        {
                            "name": name,
                            "file": str(path.relative_to(REPO)),
                            "line": node.lineno,
                            "lines": lines,
                        }
                    )
    return sorted(found, key=lambda f: (-int(str(f["lines"])), str(f["file"])))


def long_modules(root: Path, limit: int = MODULE_LIMIT) -> list[dict[str, object]]:
    """Every module under `root` over `limit` lines, longest first."""
    sizes = [(len(p.read_text().splitlines()), p) for p in root.rglob("*.py")]
    return [
        {"file": str(p.relative_to(REPO)), "lines": n}
        for n, p in sorted(sizes, key=lambda s: -s[0])
        if n > limit
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--limit", type=int, default=60, help="longest length allowed (lines)")
    parser.add_argument("--root", type=Path, default=REPO / "toolstudio")
    args = parser.parse_args()
    root = args.root.resolve()
    report = {
        "limit": args.limit,
        "functions": long_functions(root, args.limit),
        "modules": long_modules(root),
    }
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
