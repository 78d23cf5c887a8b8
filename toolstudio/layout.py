"""Task layouts (TOML files in `layouts/`): where the object is and where it should go.

```toml
name = "reach-far"
[[task]]
name = "a"
start  = [0.10, 0.40]   # object centre, metres, arm base frame
target = [0.00, 0.28]
```
Several `[[task]]` make a multi-task layout (one shared tool, one trajectory per task). An
optional `[rig]` table overrides the default rig. Mistakes are refused with a message naming the
key and the fix, before anything expensive runs.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w

from toolstudio.collision import clearance
from toolstudio.config import DEFAULT_RIG, ConfigError, RigConfig, load_toml
from toolstudio.geometry import task_frame
from toolstudio.inputs import echo
from toolstudio.limits import TASKS


class LayoutError(ConfigError):
    """A layout that cannot be optimised as written."""


class StartOnArmError(LayoutError):
    """A task's start under the resting arm: the object cannot be placed there (the studio
    answers a drag onto the arm with its own words)."""


_TASK_KEYS = {"name", "start", "target"}
_LAYOUT_KEYS = {"name", "task", "rig", "description", "schema_version"}
SCHEMA_VERSION = 1  # of the layout keys; files without one are version 1


@dataclass(frozen=True)
class Task:
    name: str
    start: tuple[float, float]
    target: tuple[float, float]


@dataclass(frozen=True)
class Layout:
    name: str
    tasks: tuple[Task, ...]
    rig: RigConfig = field(default_factory=RigConfig)
    description: str = ""

    @classmethod
    def load(cls, path: str | Path, rig: RigConfig | None = None) -> Layout:
        path = Path(path)
        if not path.exists():
            raise LayoutError(f"layout {path} does not exist (shipped ones are in layouts/)")
        data = load_toml(path, "layout", LayoutError)
        return cls.from_dict(data, rig, where=str(path))

    @classmethod
    def from_dict(
        cls, data: dict[str, Any], rig: RigConfig | None = None, where: str = "layout"
    ) -> Layout:
        """A layout from its TOML table; every problem is one `LayoutError` naming the fix."""
        unknown = sorted(set(data) - _LAYOUT_KEYS)
        if unknown:
            raise LayoutError(
                f"{where}: unknown key(s) {', '.join(unknown)}; a layout has "
                f"{', '.join(sorted(_LAYOUT_KEYS))}"
            )
        _check_version(data.get("schema_version", SCHEMA_VERSION), where)
        if "rig" in data:
            try:
                rig = RigConfig.from_dict(data["rig"])
            except ConfigError as exc:
                raise LayoutError(f"{where}: {exc}") from None
        rig = rig or DEFAULT_RIG
        raw_tasks = data.get("task", [])
        if not raw_tasks:
            raise LayoutError(
                f"{where}: no [[task]]; add one with name, start = [x, y], target = [x, y]"
            )
        if not isinstance(raw_tasks, list) or not all(isinstance(t, dict) for t in raw_tasks):
            raise LayoutError(f"{where}: 'task' must be [[task]] tables, got {echo(raw_tasks)}")
        if len(raw_tasks) > (TASKS.high or 0):
            raise LayoutError(
                f"{where}: {len(raw_tasks)} tasks, more than a layout may hold ({TASKS.high}: "
                f"{TASKS.why}); split it into several layouts"
            )
        tasks = [_task_from_dict(t, i, f"{where}: task {i + 1}") for i, t in enumerate(raw_tasks)]
        layout = cls(
            str(data.get("name", Path(where).stem)),
            tuple(tasks),
            rig,
            str(data.get("description", "")),
        )
        layout.validate(where)
        return layout

    def validate(self, where: str = "layout") -> None:
        names = [t.name for t in self.tasks]
        if len(set(names)) != len(names):
            raise LayoutError(f"{where}: task names must be unique, got {echo(names)}")
        frame = task_frame(self.rig)
        r = self.rig.object.radius
        zero = np.zeros(self.rig.arm.n_joints)
        for t in self.tasks:
            for key in ("start", "target"):
                xy = getattr(t, key)
                if not frame.contains(xy, margin=r):
                    raise LayoutError(
                        f"{where}: task '{t.name}' {key} {list(xy)} is outside the workspace "
                        f"x {list(frame.x_range)}, y {list(frame.y_range)} (keep the object "
                        f"{r * 1000:.0f} mm inside the edges)"
                    )
                # The object is placed at `start` with the arm at rest (θ = 0) as in the paper's
                # procedure; a target under the resting arm is fine, the arm is elsewhere then.
                if key == "start" and clearance(self.rig, None, zero, xy) < 0:
                    raise StartOnArmError(
                        f"{where}: task '{t.name}' start {list(xy)} overlaps the arm at θ = 0; "
                        "move it away from the arm's links"
                    )

    def to_toml(self) -> str:
        """The layout as TOML, written by a TOML writer: any name or description round-trips
        (a quote or a line break in it is escaped, never read back as another key or task)."""
        data: dict[str, Any] = {"schema_version": SCHEMA_VERSION, "name": self.name}
        if self.description:
            data["description"] = self.description
        data["task"] = [
            {
                "name": t.name,
                "start": [round(float(v), 4) for v in t.start],
                "target": [round(float(v), 4) for v in t.target],
            }
            for t in self.tasks
        ]
        return tomli_w.dumps(data)


def _check_version(version: Any, where: str) -> None:
    """A schema_version this toolstudio reads: a whole number, not newer than its own."""
    if not isinstance(version, int) or isinstance(version, bool) or version < 1:
        raise LayoutError(
            f"{where}: schema_version must be a whole number (this toolstudio reads "
            f"{SCHEMA_VERSION}), got {echo(version)}; write schema_version = {SCHEMA_VERSION}"
        )
    if version > SCHEMA_VERSION:
        raise LayoutError(
            f"{where}: schema_version {version!r} is newer than this toolstudio reads "
            f"({SCHEMA_VERSION}); upgrade toolstudio"
        )


def _task_from_dict(t: dict[str, Any], i: int, tw: str) -> Task:
    """Task i of a layout's [[task]] tables (named a, b, ... when it has no name)."""
    unknown = sorted(set(t) - _TASK_KEYS)
    if unknown:
        raise LayoutError(
            f"{tw}: unknown key(s) {', '.join(unknown)}; a task has name, start, target"
        )
    for key in ("start", "target"):
        if key not in t:
            raise LayoutError(f"{tw}: missing '{key} = [x, y]' (object centre in metres)")
        if not (isinstance(t[key], list) and len(t[key]) == 2) or not all(
            isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
            for v in t[key]
        ):
            raise LayoutError(
                f"{tw}: '{key}' must be [x, y], two numbers in metres, got {echo(t[key])}"
            )
    return Task(
        str(t.get("name", chr(ord("a") + i))),
        (float(t["start"][0]), float(t["start"][1])),
        (float(t["target"][0]), float(t["target"][1])),
    )


def confine(path: str | Path, roots: Sequence[str | Path], what: str) -> Path:
    """`path` resolved (symlinks and `..` followed), refused unless it lies inside one of `roots`.

    For paths that come from a browser or any other less trusted source: the check is made on
    the resolved path before anything is read or written, and the refusal does not depend on
    whether the file exists, so it tells nothing about the rest of the disk.
    """
    resolved = Path(path).expanduser().resolve()
    bases = [Path(r).expanduser().resolve() for r in roots]
    if not any(resolved == b or resolved.is_relative_to(b) for b in bases):
        where = " or ".join(f"{Path(r)}/" for r in roots)
        raise LayoutError(f"{what} {str(path)!r} is outside {where}; put the file there")
    return resolved


def layout_to_dict(layout: Layout) -> dict[str, Any]:
    """The TOML structure of a layout (rig included), as stored inside result.json."""
    return {
        "name": layout.name,
        "description": layout.description,
        "task": [
            {"name": t.name, "start": list(t.start), "target": list(t.target)} for t in layout.tasks
        ],
        "rig": layout.rig.to_dict(),
    }


def slug(name: str) -> str:
    """A name (a layout's, a task's, an evaluation key) as a file-name part: letters, digits
    and `._-`, every other run of characters one `-`. One definition, so a run's directory and
    its recording share their stem."""
    text = re.sub(r"[^A-Za-z0-9._-]+", "-", name).strip("-.")
    return text or "layout"
