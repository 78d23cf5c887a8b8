"""README.md of every output directory: its verdict, the command that made it, each file and
what opens it.

A result, a fabrication, an evaluation is often opened by someone who never ran toolstudio (a
zip from a colleague, a folder on the bench PC), so each directory says for itself what it is.
One writer for all of them (`write_readme`), so every README reads the same way; the caller
gives what only it knows (the heading, a summary, a file's specific description) and the
writer lists what is actually in the directory, with how to open each kind of file
(`OPENERS`). The command line is the one `toolstudio` was started with (`record_command`, from
the CLI), else the process's own argv: it says how to make the directory again.
"""

from __future__ import annotations

import json
import os
import shlex
import sys
from collections.abc import Iterable, Mapping, Sequence
from datetime import UTC, datetime
from fnmatch import fnmatch
from pathlib import Path

README = "README.md"
# What a file is, by name (first match wins; a caller's own description overrides these).
CATALOG: tuple[tuple[str, str], ...] = (
    (README, "this file"),
    (
        "result.json",
        "the answer: its verdict, each task's figures, rig, layout and settings "
        "(what fabricate, execute and the studio read)",
    ),
    ("tool.png", "the optimized 64 × 64 tool image"),
    ("task-*.png", "one task: start | predicted | target | overlay (predicted green, target red)"),
    ("wire.json", "the wire as a polyline from the mount (a toolstudio wire)"),
    ("execution.json", "the record of `toolstudio execute`: every trial and its verdict"),
    ("*.rrd", "the Rerun recording of the run"),
    ("fabrication", "everything to bend and print the wire (see its own README.md)"),
    ("bend_table.csv", "feed and bend steps from the mount end"),
    ("template*.svg", "the 1:1 template; print at 100 % and check the 100 mm bar"),
    ("template.pdf", "the template's pages in one PDF at true size: print at Actual size"),
    ("guide.stl", "the bending guide as a mesh"),
    ("guide.3mf", "the bending guide with its print settings (layer height, infill)"),
    ("preview.png", "everything above on one picture"),
    ("mujoco.xml", "the rig with this wire as MJCF, for MuJoCo"),
    (
        "rig.urdf",
        "the arm with this wire as URDF (the robot only: the table and object are in mujoco.xml)",
    ),
    ("evaluate.json", "the evaluation: every method on every task, and its verdict"),
    ("report.md", "the evaluation's report (tables and figures)"),
    ("settings.toml", "the run's effective settings (`--config settings.toml` runs it again)"),
    ("*.png", "a figure"),
    ("tools", "the optimized tools, one result directory each"),
    ("tasks", "each task's runs, one directory per method"),
    ("random-tools", "the random tools' executions"),
    ("FAILED-CHECK.txt", "marks a wire whose answer failed its check"),
)
# How to open a file, by name pattern (first match wins).
OPENERS: tuple[tuple[str, str], ...] = (
    ("mujoco.xml", "MuJoCo: `python -m mujoco.viewer --mjcf mujoco.xml`"),
    (
        "rig.urdf",
        "MuJoCo: `python -m mujoco.viewer --mjcf rig.urdf`; ROS: `check_urdf rig.urdf`, RViz",
    ),
    ("*.rrd", "Rerun: `toolstudio view FILE` (the native viewer, or the web viewer's address)"),
    ("*.svg", "a web browser; print at 100 % (the PDF is easier to print)"),
    ("*.pdf", "any PDF viewer; print at Actual size / 100 %, not Fit to page"),
    ("*.3mf", "PrusaSlicer (opens ready to slice); other slicers read the mesh"),
    ("*.stl", "any slicer or mesh viewer"),
    ("*.png", "any image viewer"),
    ("*.csv", "a spreadsheet"),
    ("*.json", "a text editor (or `python -m json.tool FILE`)"),
    ("*.md", "a text editor or Markdown viewer"),
    ("*.toml", "a text editor"),
    ("*.txt", "a text editor"),
)
_command: list[str] | None = None


def record_command(argv: Sequence[str]) -> None:
    """Remember the `toolstudio` command line being run (the CLI calls this first)."""
    global _command
    _command = ["toolstudio", *argv]


def command_line() -> str:
    """The command that is making the outputs, as a shell line a person can paste."""
    argv = _command or [Path(sys.argv[0]).name, *sys.argv[1:]]
    return shlex.join(argv)


def _first(patterns: Iterable[tuple[str, str]], name: str) -> str:
    return next((text for pattern, text in patterns if fnmatch(name, pattern)), "")


def file_line(name: str, is_dir: bool, what: str = "") -> str:
    """One list item: the file, what it is, what opens it."""
    what = what or _first(CATALOG, name)
    opener = "" if is_dir else _first(OPENERS, name)
    shown = f"`{name}/`" if is_dir else f"`{name}`"
    parts = [p for p in (what, f"open with {opener}" if opener else "") if p]
    return f"- {shown}: {'; '.join(parts)}" if parts else f"- {shown}"


def write_readme(
    directory: str | Path,
    heading: str,
    *,
    summary: Sequence[str] = (),
    files: Mapping[str, str] | None = None,
    expected: Iterable[str] = (),
    made_by: Sequence[str] | None = None,
    sections: Mapping[str, Sequence[str]] | None = None,
) -> Path:
    """README.md of `directory`: the heading (the verdict), the summary, how it was made, then
    every file in it (and the `expected` ones written after the README) with its description
    (`files` overrides the catalogue) and what opens it, then any further `sections`."""
    directory = Path(directory)
    names = {p.name: p.is_dir() for p in directory.iterdir() if not p.name.startswith(".")}
    names |= {n: names.get(n, False) for n in expected}
    names[README] = False
    commands = list(made_by) if made_by is not None else [command_line()]
    when = datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC")
    lines = [f"# {heading}", "", *summary]
    if summary:
        lines.append("")
    lines += ["## Made by", "", *[f"    {c}" for c in commands], "", f"on {when}.", ""]
    lines += ["## Files", ""]
    lines += [file_line(n, names[n], (files or {}).get(n, "")) for n in sorted(names)]
    for title, body in (sections or {}).items():
        if body:
            lines += ["", f"## {title}", "", *body]
    path = directory / README
    tmp = path.with_name(f".{README}.tmp-{os.getpid()}")  # rewritten whole (execute's update)
    try:
        tmp.write_text("\n".join(lines) + "\n")
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


EXECUTION_FILE = (
    "execution.json"  # execute's record in a result directory (execution_record.write_execution)
)
# 2: one record for `toolstudio execute`, the studio's Execute and the evaluation's methods
# (here, below both execute and the data exports, so the exports can check a record's version)
EXECUTION_SCHEMA_VERSION = 2


def write_result_readme(
    directory: str | Path, verdict_text: str, command: str | None, expected: Iterable[str] = ()
) -> Path:
    """README.md of an optimisation result: its verdict, the optimize command (recorded in
    result.json) and, once `toolstudio execute` has written its record beside it, that
    record's verdict and command too (execute calls this again after writing it)."""
    directory = Path(directory)
    made_by = [command or "(not recorded: a result written before toolstudio recorded it)"]
    summary = []
    record = _execution(directory / EXECUTION_FILE)
    if record is not None:
        made_by.append(f"{record.get('command') or 'toolstudio execute'}  # {EXECUTION_FILE}")
        summary.append(f"Executed (`{EXECUTION_FILE}`): {record.get('verdict_text', '?')}")
    return write_readme(
        directory, verdict_text, summary=summary, expected=expected, made_by=made_by
    )


def _execution(path: Path) -> dict | None:
    """An execution record's JSON, None where there is none (or it cannot be read)."""
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None
