"""Which functions are too long to hold in one's head? Every one over the limit, longest first.

    python benchmarks/long_functions.py [--limit 60] [--root toolstudio]

A function's length is its lines from `def` (decorators left out) to its last line, nested
functions counted inside their parent and listed on their own too. A function long for a good
reason says so in a `# long: <reason>` comment on its `def` line or the line above it (a flat
list of flags, a table, an emulator's dispatch); those are listed apart, under "with_reason",
so "functions" holds only the unexplained ones. Modules over 500 lines are listed beside.
JSON on stdout: {"limit", "functions": [{"name", "file", "line", "lines"}], "with_reason":
[{..., "reason"}], "modules": [{"file", "lines"}]}. Reads files only (well under a second).
"""

from __future__ import annotations

import argparse
import ast
import json
import re
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
MODULE_LIMIT = 500
REASON = re.compile(r"#\s*long:\s*(.+?)\s*$")


def reason_of(lines: list[str], node: ast.FunctionDef | ast.AsyncFunctionDef) -> str | None:
    """The `# long: <reason>` written beside `node`'s def: on the line above it (below any
    decorators) or at the end of the def's own lines up to its first body line."""
    first_body = node.body[0].lineno if node.body else node.lineno
    for number in range(node.lineno - 1, first_body):  # 1-based: the line above, the def's
        match = REASON.search(lines[number - 1]) if number >= 1 else None
        if match:
            return match.group(1)
    return None


def long_functions(root: Path, limit: int) -> list[dict[str, object]]:
    """Every function or method under `root` whose body spans more than `limit` lines."""
    found: list[dict[str, object]] = []
    for path in sorted(root.rglob("*.py")):
        text = path.read_text()
        source = text.splitlines()
        for node in ast.walk(ast.parse(text, filename=str(path))):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                lines = (node.end_lineno or node.lineno) - node.lineno + 1
                if lines > limit:
                    entry: dict[str, object] = {
                        "name": node.name,
                        "file": str(path.relative_to(REPO)),
                        "line": node.lineno,
                        "lines": lines,
                    }
                    reason = reason_of(source, node)
                    if reason is not None:
                        entry["reason"] = reason
                    found.append(entry)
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
    found = long_functions(root, args.limit)
    report = {
        "limit": args.limit,
        "functions": [f for f in found if "reason" not in f],
        "with_reason": [f for f in found if "reason" in f],
        "modules": long_modules(root),
    }
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
