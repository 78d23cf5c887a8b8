"""A small mutation run over the rules a verdict rests on (JSON on stdout).

A test suite can pass and still not pin a rule: a comparison, a constant or a precedence can
change without any test failing. This flips one thing at a time in the code that decides what
a person is told (the verdict and the check's rule, the Dynamixel arm's start-pose and servo
limits, the dataset's content hash), runs the tests that own that file, and reports every
mutant no test killed. What is flipped, one per mutant, chosen through the AST:
`<`↔`<=`, `>`↔`>=`, `==`↔`!=`, `is`↔`is not`, `in`↔`not in`, `and`↔`or`, `not x`→`x`, a
number (an int +1, a float ×1.5, 0.0→1.0), a bare call statement dropped, and two adjacent
early-return `if`s swapped (their precedence).

The worktree is never edited: the tree is copied to a temporary directory, which goes first on
PYTHONPATH and is the tests' working directory; each mutant is written there, tested, and the
original put back (whatever happens), and the copy is removed at the end. A mutant counts as
killed when its tests fail or error (a module that no longer imports included) or run past
`--timeout`. Mutants are limited per file (`--per-file`, spread evenly over the candidates) to
keep a run near ten minutes on two loaded cores. Survivors are written down in
docs/developing.md ("Mutation run") with a reason each.

    nice python benchmarks/mutation.py [--per-file 12] [--only results] [--timeout 180]
"""

from __future__ import annotations

import argparse
import ast
import json
import os
import platform
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Target:
    """A file, the functions and module constants of it that are mutated, and the tests that
    own them (pytest arguments)."""

    path: str
    functions: tuple[str, ...]
    tests: tuple[str, ...]
    constants: tuple[str, ...] = ()


# The slow end-to-end tests (a CLI run, a closed loop, baud-rate scans) are left out: each
# mutant reruns its tests, and these rules have fast tests of their own.
TARGETS = {
    "results": Target(
        "toolstudio/results.py",
        (
            "wilson_interval",
            "Confirmation.successes",
            "Confirmation.rate",
            "Confirmation.passed",
            "verdict_of",
            "TaskCheck.passed",
            "TaskCheck.successes",
            "task_checks",
        ),
        (
            "tests/test_verdict_confirmation.py",
            "tests/test_check.py",
            "-k",
            "not words_are_the_same and not loop_stops",
        ),
        ("CHECK_SUCCESS_RATE", "CONFIRM_TRIALS", "INTERVAL_Z"),
    ),
    "arm": Target(
        "toolstudio/rig/dynamixel/arm.py",
        ("DynamixelArm._check_start_pose", "DynamixelArm.check_servo_limits"),
        ("tests/test_dynamixel.py", "-k", "not baud and not missing_id and not silent_bus"),
        ("START_LIMIT_MARGIN",),
    ),
    "dataset": Target(
        "toolstudio/data/dataset.py",
        ("hash_content", "Dataset.records_by_tool", "Dataset._decompose"),
        ("tests/test_dataset.py",),
    ),
    "check": Target(
        "toolstudio/optimize/check.py",
        ("check_rank", "TaskTrials.extend", "TaskTrials.stats", "CheckRun.trials"),
        ("tests/test_check.py", "-k", "not loop_stops"),
    ),
    # the verdict's own check: the made wire on its confirmation trials
    "confirm": Target(
        "toolstudio/run/confirm.py",
        ("confirm", "made_problem"),
        (
            "tests/test_verdict_confirmation.py",
            "tests/test_one_wire.py::test_a_changed_designed_wire_is_an_optimizer_bug_and_fails",
            "-k",
            "not words_are_the_same",
        ),
    ),
}

_SWAPS: dict[type, type] = {
    ast.Lt: ast.LtE,
    ast.LtE: ast.Lt,
    ast.Gt: ast.GtE,
    ast.GtE: ast.Gt,
    ast.Eq: ast.NotEq,
    ast.NotEq: ast.Eq,
    ast.Is: ast.IsNot,
    ast.IsNot: ast.Is,
    ast.In: ast.NotIn,
    ast.NotIn: ast.In,
}
_SYMBOL = {
    ast.Lt: "<",
    ast.LtE: "<=",
    ast.Gt: ">",
    ast.GtE: ">=",
    ast.Eq: "==",
    ast.NotEq: "!=",
    ast.Is: "is",
    ast.IsNot: "is not",
    ast.In: "in",
    ast.NotIn: "not in",
}


@dataclass(frozen=True)
class Mutant:
    """The k-th candidate of a file: where it is and what it does (applied to a fresh parse)."""

    index: int
    line: int
    what: str


def _early_return(node: ast.stmt) -> bool:
    return (
        isinstance(node, ast.If)
        and not node.orelse
        and len(node.body) == 1
        and isinstance(node.body[0], ast.Return)
    )


def _number(value: object) -> object | None:
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    if isinstance(value, int):
        return value + 1
    return 1.0 if value == 0 else value * 1.5


def _candidates(tree: ast.Module, target: Target) -> Iterator[tuple[int, str, Callable]]:
    """(line, description, apply) for every mutation inside the target's functions and
    constants, in a fixed order; `apply()` mutates the tree it was found in."""
    for node in tree.body:
        names = [t.id for t in getattr(node, "targets", ()) if isinstance(t, ast.Name)]
        if isinstance(node, ast.Assign) and set(names) & set(target.constants):
            for c in ast.walk(node.value):
                if isinstance(c, ast.Constant) and _number(c.value) is not None:
                    text = f"{names[0]}: {c.value!r} → {_number(c.value)!r}"
                    yield c.lineno, text, _attr(c, "value", _number(c.value))
    for qualname, func in _functions(tree):
        if qualname in target.functions:
            yield from _in_function(func, qualname)


def _functions(tree: ast.Module) -> Iterator[tuple[str, ast.FunctionDef]]:
    for node in tree.body:
        if isinstance(node, ast.FunctionDef):
            yield node.name, node
        elif isinstance(node, ast.ClassDef):
            for item in node.body:
                if isinstance(item, ast.FunctionDef):
                    yield f"{node.name}.{item.name}", item


def _in_function(func: ast.FunctionDef, qualname: str) -> Iterator[tuple[int, str, Callable]]:
    skip = {id(n) for s in ast.walk(func) if isinstance(s, ast.JoinedStr) for n in ast.walk(s)}
    if func.body and isinstance(func.body[0], ast.Expr):  # the docstring
        skip.add(id(func.body[0].value))
    for node in ast.walk(func):
        if id(node) in skip:
            continue
        where = f"{qualname}: "
        if isinstance(node, ast.Compare):
            for i, op in enumerate(node.ops):
                if type(op) in _SWAPS:
                    new = _SWAPS[type(op)]
                    text = f"{_SYMBOL[type(op)]} → {_SYMBOL[new]}"
                    yield node.lineno, where + text, _setter(node.ops, i, new())
        elif isinstance(node, ast.BoolOp):
            new_op = ast.Or() if isinstance(node.op, ast.And) else ast.And()
            text = "and → or" if isinstance(node.op, ast.And) else "or → and"
            yield node.lineno, where + text, _attr(node, "op", new_op)
        elif isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.Not):
            yield node.lineno, where + "not x → x", _not_dropped(node)
        elif isinstance(node, ast.Constant) and _number(node.value) is not None:
            text = f"{node.value!r} → {_number(node.value)!r}"
            yield node.lineno, where + text, _attr(node, "value", _number(node.value))
        if hasattr(node, "body") and isinstance(node.body, list):
            yield from _in_body(node.body, where)


def _in_body(body: list[ast.stmt], where: str) -> Iterator[tuple[int, str, Callable]]:
    for i, stmt in enumerate(body):
        if isinstance(stmt, ast.Expr) and isinstance(stmt.value, ast.Call):
            text = f"drop `{ast.unparse(stmt)[:60]}`"
            yield stmt.lineno, where + text, _setter(body, i, ast.Pass())
        if i + 1 < len(body) and _early_return(stmt) and _early_return(body[i + 1]):
            yield stmt.lineno, where + "swap two early returns (precedence)", _swap(body, i)


def _setter(items: list, i: int, value: object) -> Callable[[], None]:
    def apply() -> None:
        items[i] = value

    return apply


def _attr(node: ast.AST, name: str, value: object) -> Callable[[], None]:
    def apply() -> None:
        setattr(node, name, value)

    return apply


def _not_dropped(node: ast.UnaryOp) -> Callable[[], None]:
    """`not x` → `not not x` (that is, `x` as a truth value): no parent needed."""

    def apply() -> None:
        node.operand = ast.UnaryOp(ast.Not(), node.operand)

    return apply


def _swap(body: list[ast.stmt], i: int) -> Callable[[], None]:
    def apply() -> None:
        body[i], body[i + 1] = body[i + 1], body[i]

    return apply


def mutants(source: str, target: Target) -> list[Mutant]:
    """Every candidate, in the order of the lines."""
    found = _candidates(ast.parse(source), target)
    return sorted(
        (Mutant(k, line, what) for k, (line, what, _) in enumerate(found)), key=lambda m: m.line
    )


def mutated(source: str, target: Target, index: int) -> str:
    """The source with mutant `index` applied (to a fresh parse, so mutants never add up)."""
    tree = ast.parse(source)
    for k, (_, _, apply) in enumerate(_candidates(tree, target)):
        if k == index:
            apply()
            return ast.unparse(ast.fix_missing_locations(tree))
    raise IndexError(index)


def spread(items: list[Mutant], n: int) -> list[Mutant]:
    """At most `n` of `items`, evenly spaced (every part of the functions gets its mutants)."""
    if len(items) <= n:
        return items
    return [items[round(i * (len(items) - 1) / (n - 1))] for i in range(n)] if n > 1 else items[:1]


def run_tests(tree: Path, tests: tuple[str, ...], timeout: float) -> str:
    """'passed', 'failed' (a test failed, or collection did: the module no longer imports),
    'timeout', or 'error <rc>' (pytest could not run what it was given)."""
    env = dict(os.environ, PYTHONPATH=str(tree), PYTHONHASHSEED="0")
    cmd = [sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", *tests]
    try:
        proc = subprocess.run(cmd, cwd=tree, env=env, capture_output=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return "timeout"
    return {0: "passed", 1: "failed", 2: "failed"}.get(proc.returncode, f"error {proc.returncode}")


def copy_tree(dest: Path) -> Path:
    shutil.copytree(
        ROOT, dest, ignore=shutil.ignore_patterns(".git", "__pycache__", ".venv", "*.egg-info")
    )
    return dest


def _write(path: Path, text: str) -> None:
    """The file, and no cached bytecode of it: a same-sized mutant in the same second as the
    last would otherwise run the last one's bytecode."""
    path.write_text(text)
    for pyc in (path.parent / "__pycache__").glob(f"{path.stem}.*.pyc"):
        pyc.unlink()


def run_target(
    tree: Path, target: Target, per_file: int, timeout: float, at: frozenset[str] = frozenset()
) -> dict:
    path = tree / target.path
    original = path.read_text()
    baseline = run_tests(tree, target.tests, timeout)
    if baseline != "passed":
        return {"error": f"the unmutated tests did not pass: {baseline}"}
    chosen = spread(mutants(original, target), per_file)
    if at:  # only the mutants at these lines (e.g. to see a survivor killed)
        chosen = [m for m in chosen if f"{target.path}:{m.line}" in at]
    killed, survivors, errors = 0, [], []
    for m in chosen:
        try:
            _write(path, mutated(original, target, m.index))
            outcome = run_tests(tree, target.tests, timeout)
        finally:
            _write(path, original)
        where = f"{target.path}:{m.line}"
        if outcome == "passed":
            survivors.append({"where": where, "mutation": m.what})
        elif outcome.startswith("error"):
            errors.append({"where": where, "mutation": m.what, "outcome": outcome})
        else:
            killed += 1
    return {"mutants": len(chosen), "killed": killed, "survivors": survivors, "errors": errors}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--per-file", type=int, default=12, help="mutants per file at most")
    ap.add_argument("--only", action="append", choices=sorted(TARGETS), help="these files only")
    ap.add_argument("--timeout", type=float, default=180.0, help="seconds per test run")
    ap.add_argument("--list", action="store_true", help="list the candidates, run nothing")
    ap.add_argument("--at", action="append", default=[], help="only mutants at PATH:LINE")
    args = ap.parse_args()
    names = args.only or list(TARGETS)
    if args.list:
        for name in names:
            t = TARGETS[name]
            for m in mutants((ROOT / t.path).read_text(), t):
                print(f"{t.path}:{m.line}  {m.what}")
        return
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="toolstudio-mutation-") as tmp:
        tree = copy_tree(Path(tmp) / "tree")
        at = frozenset(args.at)
        files = {
            TARGETS[n].path: run_target(tree, TARGETS[n], args.per_file, args.timeout, at)
            for n in names
        }
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    ok = [f for f in files.values() if "error" not in f]
    print(
        json.dumps(
            {
                "mutants": sum(f["mutants"] for f in ok),
                "killed": sum(f["killed"] for f in ok),
                "survivors": [s for f in ok for s in f["survivors"]],
                "files": files,
                "wall_s": round(time.perf_counter() - t0, 1),
                "cpu_s": round(children.ru_utime + children.ru_stime, 1),
                "load_1min": round(os.getloadavg()[0], 2),
                "machine": f"{platform.machine()}, {os.cpu_count()} CPUs",
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
