"""The fuzzer's inputs and its runner: generated layouts, rig and world tables, argument vectors
and corrupted files, run through the real CLI entry point under a time limit.

`tests/test_fuzz.py` states the property over these strategies; `benchmarks/fuzz.py` runs the
same strategies for much longer and counts what fails. The property (`check`): a generated
input ends in exit 2 with exactly one line on stderr and nothing left in the scratch folder, or
is accepted (exit 0 or a documented verdict code, or it reaches the command's real work); never
a traceback, a hang or another exit code.

Work that costs seconds to minutes (optimising, collecting, training, executing) is not run:
each expensive command's work function is replaced by `_reach_work`, which ends the run with
`Accepted`, so an example costs its validation only. Special files (a FIFO, /dev/zero) are
given to a child process with a memory limit and a time limit, since reading /dev/zero in this
process could exhaust its memory before any timer fires.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import resource
import shutil
import signal
import subprocess
import sys
import tempfile
import traceback
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from unittest import mock

import tomli_w
from bad_inputs import REPO, run_cli, snapshot
from hypothesis import strategies as st

SECONDS = 30.0  # one in-process example; validation takes well under a second
CHILD_SECONDS = 60.0  # one child process (a special file): start, imports (slow on a busy CPU), run
CHILD_MEMORY = 3 << 30  # address space of that child: /dev/zero read whole ends in MemoryError
OK_CODES = (0, 3, 4)  # success, and the documented verdicts failed_check / out_of_reach
# The work each expensive command starts once its input is accepted (module, attribute).
WORK = (
    ("toolstudio.run", "run_layout"),
    ("toolstudio.evaluate.protocol", "evaluate_layout"),
    ("toolstudio.data.session", "collect_dataset"),
    ("toolstudio.training", "train"),
    ("toolstudio.worldfit", "replay"),
    ("toolstudio.execution_record", "execute_result"),
    ("toolstudio.studio.controller", "StudioController"),
)


class Timeout(BaseException):
    """The example ran past its time limit: a hang (BaseException: no `except Exception` in the
    code under test may swallow it)."""


class Accepted(BaseException):
    """The input passed validation and the command reached its real work."""


def _reach_work(*args: object, **kwargs: object) -> None:
    raise Accepted


# -- files ----------------------------------------------------------------------------------------
SPECIAL = ("fifo", "zero")  # only in a child process (see the module docstring)


@dataclass(frozen=True)
class FileSpec:
    """A file given to a command: `kind` says how it is broken, `good` is the intact content."""

    kind: str  # good|missing|folder|empty|garbage|binary|truncated|huge|null|loop|fifo|zero
    good: bytes = b""
    cut: float = 0.5  # truncated: the fraction kept
    noise: bytes = b""  # garbage / binary content

    def make(self, where: Path) -> str:
        """Create the file at `where` (or a path that stands for it) and return its path."""
        where.parent.mkdir(parents=True, exist_ok=True)
        if self.kind == "zero":
            return "/dev/zero"
        if self.kind == "null":
            return "/dev/null"
        if self.kind == "fifo":
            os.mkfifo(where)
        elif self.kind == "folder":
            where.mkdir()
        elif self.kind == "loop":
            where.symlink_to(where.name)
        elif self.kind == "huge":  # 64 MiB of zero bytes, sparse on disk
            with where.open("wb") as f:
                f.write(self.good)
                f.truncate(64 << 20)
        elif self.kind != "missing":
            where.write_bytes(self._content())
        return str(where)

    def _content(self) -> bytes:
        if self.kind == "truncated":
            return self.good[: int(len(self.good) * self.cut)]
        if self.kind in ("garbage", "binary"):
            return self.noise
        return b"" if self.kind == "empty" else self.good


class Content(bytes):
    """A file's intact content, shown by its size: Hypothesis writes a strategy's arguments
    into its repr, and a dataset's 344 kB there cost time and a warning in every run."""

    def __repr__(self) -> str:
        return f"<{len(self)} bytes>"


def files(good: bytes, *, special: bool = True) -> st.SearchStrategy[FileSpec]:
    """A file slot: the intact content or one of the ways a file can be unusable."""
    kinds = ["good", "missing", "folder", "empty", "truncated", "huge", "null", "loop"]
    return st.builds(
        FileSpec,
        kind=st.sampled_from(kinds + (list(SPECIAL) if special else [])),
        good=st.just(Content(good)),
        cut=st.floats(0.0, 1.0),
    ) | st.builds(
        FileSpec,
        kind=st.sampled_from(["garbage", "binary"]),
        noise=st.text(max_size=200).map(str.encode) | st.binary(max_size=200),
    )


# -- values of TOML and JSON tables ---------------------------------------------------------------
EDGE_FLOATS = (0.0, -0.0, -1.0, 1e-300, 1e300, math.inf, -math.inf, math.nan)
NUMBERS = st.one_of(
    st.integers(-3, 3),
    st.integers(),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from(EDGE_FLOATS),
)
SCALARS = NUMBERS | st.booleans() | st.text(max_size=8)
LEAVES = SCALARS | st.lists(SCALARS, max_size=4)
VALUES = st.recursive(LEAVES, lambda inner: st.lists(inner, max_size=3), max_leaves=6)


def near(value: Any) -> st.SearchStrategy[Any]:
    """A value like `value` (the rig's default for a key): itself, scaled, its sign flipped, a
    list of the wrong length, or anything else."""
    if isinstance(value, list | tuple):
        return st.lists(st.one_of(*(near(v) for v in value[:1])), max_size=4) | VALUES
    if isinstance(value, bool):
        return st.booleans() | VALUES
    if isinstance(value, int | float):
        scaled = st.sampled_from((1, -1, 0, 0.5, 2, 1e6)).map(lambda k: type(value)(value * k))
        return st.just(value) | scaled | NUMBERS | VALUES
    if isinstance(value, str):  # a name: itself, another known one, or anything
        return st.sampled_from((value, "circle", "triangle", "")) | VALUES
    return VALUES


def _rig_defaults() -> dict[str, dict[str, Any]]:
    from toolstudio.config import DEFAULT_RIG

    defaults = DEFAULT_RIG.to_dict()
    # a circle's rig data leaves out the shape keys: draw a square's too (its shape and side)
    defaults["object"] = {**defaults["object"], "shape": "square", "side": 0.04}
    return defaults


def rig_tables(sections: tuple[str, ...] | None = None) -> st.SearchStrategy[dict[str, Any]]:
    """A rig table ([arm], [object], ...): known keys with values near their defaults, and now
    and then an unknown key or section or a value that is no table at all."""
    defaults = _rig_defaults()
    names = sections or tuple(defaults)

    @st.composite
    def build(draw: st.DrawFn) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for name in draw(st.lists(st.sampled_from(names), max_size=3, unique=True)):
            keys = draw(st.lists(st.sampled_from(sorted(defaults[name])), max_size=3, unique=True))
            out[name] = {k: draw(near(defaults[name][k])) for k in keys}
        if draw(st.integers(0, 9)) == 0:
            out[draw(st.sampled_from(["gripper", "links", "arm"]))] = draw(VALUES)
        return out

    return build()


def worlds() -> st.SearchStrategy[dict[str, Any]]:
    """A world file's tables (toolstudio/world.py): rig tables, [errors], name, engine."""
    from toolstudio.world import _ERRORS, _RIG_TABLES

    errors = st.dictionaries(st.sampled_from([*sorted(_ERRORS), "wind"]), VALUES, max_size=3)
    extra = st.fixed_dictionaries(
        {},
        optional={
            "name": st.text(max_size=8) | VALUES,
            "description": st.text(max_size=8),
            "engine": st.sampled_from(["pymunk", "bullet"]) | VALUES,
            "errors": errors | VALUES,
        },
    )
    return st.builds(lambda rig, top: {**rig, **top}, rig_tables(_RIG_TABLES), extra)


def points() -> st.SearchStrategy[Any]:
    """A task's start or target: inside the workspace, near its edges, or not a point."""
    inside = st.tuples(st.floats(-0.2, 0.2), st.floats(0.05, 0.45)).map(list)
    return inside | st.lists(NUMBERS, min_size=0, max_size=3) | VALUES


def tasks() -> st.SearchStrategy[dict[str, Any]]:
    return st.fixed_dictionaries(
        {},
        optional={
            "name": st.sampled_from(["a", "b", ""]) | VALUES,
            "start": points(),
            "target": points(),
            "speed": VALUES,
        },
    )


def layouts() -> st.SearchStrategy[dict[str, Any]]:
    """A layout's TOML tree (toolstudio/layout.py): tasks, an optional [rig], other keys."""
    return st.fixed_dictionaries(
        {"task": st.lists(tasks(), min_size=0, max_size=4) | VALUES},
        optional={
            "name": st.text(max_size=12),
            "description": st.text(max_size=12),
            "schema_version": st.integers(-1, 3) | VALUES,
            "rig": rig_tables() | VALUES,
            "colour": VALUES,
        },
    )


def toml_text(tree: st.SearchStrategy[dict[str, Any]]) -> st.SearchStrategy[bytes]:
    """A TOML document of `tree`, sometimes cut or with bytes spliced in (a broken file)."""

    @st.composite
    def build(draw: st.DrawFn) -> bytes:
        try:
            text = tomli_w.dumps(draw(tree)).encode()
        except (TypeError, ValueError):  # a mixed-type array tomli_w refuses: write a table
            text = b"task = 1\n"
        how = draw(st.sampled_from(["whole", "whole", "whole", "cut", "splice"]))
        at = draw(st.integers(0, len(text)))
        if how == "cut":
            return text[:at]
        if how == "splice":
            return text[:at] + draw(st.binary(max_size=8) | st.sampled_from([b"[", b"=", b'"']))
        return text

    return build()


def json_edits(doc: Any) -> st.SearchStrategy[Any]:
    """`doc` (a result.json) with one value somewhere inside replaced, or a key removed."""
    paths: list[tuple[Any, ...]] = []

    def walk(node: Any, at: tuple[Any, ...]) -> None:
        paths.append(at)
        if isinstance(node, dict | list):
            for key, child in node.items() if isinstance(node, dict) else enumerate(node):
                walk(child, (*at, key))

    walk(doc, ())

    @st.composite
    def build(draw: st.DrawFn) -> Any:
        edited = json.loads(json.dumps(doc))
        path = draw(st.sampled_from(paths[1:]))
        parent = edited
        for key in path[:-1]:
            parent = parent[key]
        if isinstance(parent, dict) and draw(st.booleans()):
            del parent[path[-1]]
        else:
            parent[path[-1]] = draw(near(parent[path[-1]]) | st.none())
        return edited

    return build()


# -- argument vectors -----------------------------------------------------------------------------
INT_ARGS = st.one_of(
    st.integers(-2, 4).map(str),
    st.sampled_from(["1000000000", "99999999999999999999", "1.5", "abc", "", "0x10", "1e3"]),
)
FLOAT_ARGS = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.sampled_from(["0", "-1", "1e400", "nan", "inf", "abc", ""]),
)


PLACE = "@@"  # an argv item "@@name" is the path of the case's file `name`


@dataclass
class Case:
    """One generated command line: its argv with "@@name" items for the files it needs, and
    those files; `dirs` are copies of a shared folder with some files inside replaced."""

    argv: list[str]
    files: dict[str, FileSpec] = field(default_factory=dict)
    dirs: dict[str, tuple[Path, dict[str, FileSpec]]] = field(default_factory=dict)

    @property
    def specs(self) -> list[FileSpec]:
        return [*self.files.values(), *(f for _, fs in self.dirs.values() for f in fs.values())]

    @property
    def special(self) -> bool:
        return any(f.kind in SPECIAL for f in self.specs)

    def argv_in(self, folder: Path) -> list[str]:
        """Create the files in `folder`; the argv with their paths filled in."""
        paths = {name: spec.make(folder / name) for name, spec in self.files.items()}
        for name, (source, inside) in self.dirs.items():
            copy = folder / name
            shutil.copytree(source, copy)
            for inner, spec in inside.items():
                (copy / inner).unlink(missing_ok=True)
                spec.make(copy / inner)
            paths[name] = str(copy)
        return [paths.get(a[len(PLACE) :], a) if a.startswith(PLACE) else a for a in self.argv]


# -- running one example --------------------------------------------------------------------------
@dataclass(frozen=True)
class Outcome:
    kind: str  # refused | accepted | ok | traceback | hang | exit | lines | left-behind
    code: object = None
    err: str = ""

    @property
    def failed(self) -> bool:
        return self.kind not in ("refused", "accepted", "ok")


@contextlib.contextmanager
def time_limit(seconds: float) -> Iterator[None]:
    """Raise `Timeout` in the main thread after `seconds` (a blocking read included: Python
    runs the handler between its retries of an interrupted system call)."""

    def expire(signum: int, frame: object) -> None:
        raise Timeout

    previous = signal.signal(signal.SIGALRM, expire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


@contextlib.contextmanager
def work_stubbed(lazy: bool = False) -> Iterator[None]:
    """Every expensive command's work replaced by `_reach_work` (see the module docstring).

    `lazy` (the child process): a work module is stubbed when it is first imported, not
    imported up front: importing them all (torch, viser, ...) takes seconds on a loaded CPU.
    """
    import importlib

    if lazy:
        sys.meta_path.insert(0, _StubOnImport())
        yield
        return
    with contextlib.ExitStack() as stack:
        for module, name in WORK:
            stack.enter_context(
                mock.patch.object(importlib.import_module(module), name, _reach_work)
            )
        yield


class _StubOnImport:
    """A meta-path finder that lets a work module load, then stubs its work attribute."""

    def find_spec(self, fullname: str, path: object, target: object = None) -> object:
        names = [n for m, n in WORK if m == fullname]
        if not names:
            return None
        import importlib.machinery

        spec = importlib.machinery.PathFinder.find_spec(fullname, path)  # type: ignore[arg-type]
        if spec is None or spec.loader is None:
            return spec
        load = spec.loader.exec_module

        def exec_module(module: object) -> None:
            load(module)  # type: ignore[arg-type]
            for name in names:
                setattr(module, name, _reach_work)

        spec.loader.exec_module = exec_module  # type: ignore[method-assign]
        return spec


def in_process(
    argv: list[str], seconds: float = SECONDS, lazy: bool = False
) -> tuple[object, str, str | None]:
    """(exit code, stderr, failure) of `argv` run by `run_cli` here, work stubbed."""
    out, err = io.StringIO(), io.StringIO()
    failure = None
    code: object = None
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            with work_stubbed(lazy), time_limit(seconds):
                code = run_cli(argv)
        except Accepted:
            code = "accepted"
        except Timeout:
            failure = "hang"
        except BaseException as exc:  # anything escaping main is the finding
            failure = f"traceback: {type(exc).__name__}: {str(exc)[:120]}"
            err.write("".join(traceback.format_exception(exc))[-2000:])
    return code, err.getvalue(), failure


def in_child(argv: list[str], cwd: Path) -> tuple[object, str, str | None]:
    """The same in a child process with a memory and a time limit (for special files)."""

    def limits() -> None:
        resource.setrlimit(resource.RLIMIT_AS, (CHILD_MEMORY, CHILD_MEMORY))

    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), str(REPO / "tests")])}
    cmd = [sys.executable, "-c", "import fuzz_cases, sys; fuzz_cases.child(sys.argv[1:])", *argv]
    try:
        done = subprocess.run(
            cmd,
            cwd=cwd,
            env=env,
            capture_output=True,
            text=True,
            timeout=CHILD_SECONDS,
            preexec_fn=limits,
            stdin=subprocess.DEVNULL,
        )
    except subprocess.TimeoutExpired:
        return None, "", "hang"
    code: object = "accepted" if done.returncode == 99 else done.returncode
    failure = f"traceback: {_last_line(done.stderr)}" if "Traceback" in done.stderr else None
    return code, done.stderr, failure


def _last_line(text: str) -> str:
    lines = text.strip().splitlines()
    return lines[-1][:140] if lines else ""


def child(argv: list[str]) -> None:
    """The child's side of `in_child`: exit 99 when the work is reached."""
    code, err, failure = in_process(argv, CHILD_SECONDS - 5, lazy=True)
    sys.stderr.write(err)
    sys.exit(99 if code == "accepted" else (1 if failure else code))  # type: ignore[arg-type]


def run_case(case: Case, shared_root: Path) -> tuple[Outcome, list[str]]:
    """Run one generated case in a fresh scratch folder (the cwd); judge it by `judge`."""
    folder = Path(tempfile.mkdtemp(prefix="fuzz-"))
    cwd = os.getcwd()
    try:
        argv = case.argv_in(folder)
        before = snapshot(folder, shared_root)
        os.chdir(folder)
        if case.special:
            code, err, failure = in_child(argv, folder)
        else:
            code, err, failure = in_process(argv)
        os.chdir(cwd)
        touched = code == 2 and failure is None and snapshot(folder, shared_root) != before
        return judge(code, err, failure, touched), argv
    finally:
        os.chdir(cwd)
        shutil.rmtree(folder, ignore_errors=True)


def judge(code: object, err: str, failure: str | None, touched: bool) -> Outcome:
    if failure is not None:
        return Outcome(failure if failure == "hang" else "traceback", code, err or failure)
    if code == "accepted":
        return Outcome("accepted", code, err)
    if code in OK_CODES:
        return Outcome("ok", code, err)
    if code != 2:
        return Outcome("exit", code, err)
    lines = err.strip().splitlines()
    one = len(lines) == 1 and lines[0].startswith("toolstudio") and "error:" in lines[0]
    if not one or "Traceback" in err:
        return Outcome("lines", code, err)
    return Outcome("left-behind" if touched else "refused", code, err)


def signature(outcome: Outcome) -> str:
    """What a failure is, for grouping: its kind and the exception or first line."""
    if outcome.kind == "traceback":
        return _last_line(outcome.err)
    return f"{outcome.kind}: {_last_line(outcome.err)[:100]}"


Builder = Callable[..., Case]
