"""The studio's layout editor: tasks, their START/TARGET poses, the selection, layout files.

Pure: no rig, no viser, no threads. The controller calls it under its own lock and decides what
else a change means (the object moves on the rig, the views redraw); a notebook or a test can
edit a layout with it alone. Every refusal is a `StudioError` naming the problem and the fix.

Files: layouts are listed from, loaded from and saved to one folder, `layouts_dir`. A name that
comes from a browser is resolved inside that folder and checked before anything is read
(`open`); a save never replaces a file it did not write itself in this session (a shipped
layout, or one saved earlier), it takes the next free name instead and says so.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike

from toolstudio.atomic import write_text
from toolstudio.config import ConfigError, RigConfig
from toolstudio.geometry import task_frame
from toolstudio.layout import Layout, LayoutError, StartOnArmError, Task, confine, slug
from toolstudio.optimize.reach import (
    Reach,
    ReachScreen,
    check_task,
    nearest_target,
    screen_layout,
)
from toolstudio.studio.state import StudioError

DEFAULT_LAYOUT = Layout(
    "studio",
    (Task("a", (0.10, 0.38), (-0.04, 0.40)),),
    description="a lateral push across the front of the arm",
)
NEW_TASK_SHIFT = (0.0, 0.04)  # an added task copies the selected one this far further out [m]


class LayoutEditor:
    """The layout being edited and the layout files of one folder."""

    def __init__(self, config: RigConfig, layouts_dir: str | Path) -> None:
        self.config = config
        self.layouts_dir = Path(layouts_dir)
        self.layout = replace(DEFAULT_LAYOUT, rig=config)
        self.selected = self.layout.tasks[0].name
        self._reach_cache: dict[tuple, Reach] = {}
        self._nearest_cache: dict[tuple, tuple[float, float] | None] = {}
        self._written: set[Path] = set()  # files saved by this editor: only these are saved over

    # -- the current layout ------------------------------------------------------------------------
    def task(self, name: str | None = None) -> Task:
        name = self.selected if name is None else name
        for t in self.layout.tasks:
            if t.name == name:
                return t
        names = ", ".join(t.name for t in self.layout.tasks)
        raise StudioError(f"no task '{name}' in layout '{self.layout.name}' (tasks: {names})")

    def use(self, layout: Layout) -> Layout:
        """Make `layout` current (checked against the rig) and select its first task."""
        if layout.rig != self.config:
            diff = "; ".join(layout.rig.differences(self.config)[:4])
            raise StudioError(
                f"layout '{layout.name}' is for another rig ({diff}); the studio runs the default "
                "rig: remove the layout's [rig] table or start the studio with that rig"
            )
        self.layout = layout
        self.selected = layout.tasks[0].name
        return layout

    def new(self, name: str, tasks: list[dict] | None = None) -> Layout:
        """A layout from scratch: `tasks` as in TOML ([{name, start, target}, ...])."""
        data = {
            "name": check_name(name, "layout"),
            "task": tasks or [task_dict(DEFAULT_LAYOUT.tasks[0])],
        }
        try:
            return Layout.from_dict(data, self.config, where=f"layout '{name}'")
        except ConfigError as exc:
            raise StudioError(str(exc)) from exc

    def select(self, name: str) -> Task:
        task = self.task(name)
        self.selected = task.name
        return task

    def add_task(
        self,
        name: str | None = None,
        start: ArrayLike | None = None,
        target: ArrayLike | None = None,
    ) -> Task:
        """Add a task and select it; without poses it copies the selected one shifted outwards."""
        ref = self.task()
        names = {t.name for t in self.layout.tasks}
        if name is None:
            name = next(c for c in (chr(ord("a") + i) for i in range(26)) if c not in names)
        name = check_name(name, "task")
        if name in names:
            raise StudioError(f"a task named '{name}' exists already; choose another name")
        shift = np.asarray(NEW_TASK_SHIFT)
        task = Task(
            name,
            self.clamp(np.add(ref.start, shift) if start is None else start),
            self.clamp(np.add(ref.target, shift) if target is None else target),
        )
        layout = replace(self.layout, tasks=(*self.layout.tasks, task))
        try:
            layout.validate(f"layout '{layout.name}'")
        except LayoutError as exc:
            raise StudioError(f"{exc}; give the new task other poses") from exc
        self.layout, self.selected = layout, name
        return task

    def remove_task(self, name: str | None = None) -> Task:
        task = self.task(name)
        if len(self.layout.tasks) == 1:
            raise StudioError(
                "a layout needs at least one task; add another before removing this one"
            )
        tasks = tuple(t for t in self.layout.tasks if t.name != task.name)
        self.layout = replace(self.layout, tasks=tasks)
        if self.selected == task.name:
            self.selected = tasks[0].name
        return task

    # -- poses -------------------------------------------------------------------------------------
    def workspace_limits(self) -> tuple[tuple[float, float], tuple[float, float]]:
        """Where an object centre may be: ((x0, x1), (y0, y1)) [m] (the drag limits)."""
        frame = task_frame(self.config)
        r = self.config.object.radius + 1e-6
        return (
            (frame.x_range[0] + r, frame.x_range[1] - r),
            (frame.y_range[0] + r, frame.y_range[1] - r),
        )

    def clamp(self, xy: ArrayLike) -> tuple[float, float]:
        """Into the workspace, the object radius inside its edges (where a drag may end)."""
        try:
            a = np.asarray(xy, dtype=float).reshape(-1)
        except (TypeError, ValueError) as exc:
            raise StudioError(f"a pose is [x, y] in metres, got {xy!r}") from exc
        if a.shape != (2,) or not np.all(np.isfinite(a)):
            raise StudioError(f"a pose is [x, y] in metres, got {a.tolist()}")
        (x0, x1), (y0, y1) = self.workspace_limits()
        return (round(float(np.clip(a[0], x0, x1)), 4), round(float(np.clip(a[1], y0, y1)), 4))

    def set_pose(self, key: str, xy: ArrayLike, task_name: str | None = None) -> Task:
        """Move a task's START or TARGET (clamped); a START on the resting arm is refused."""
        task = self.task(task_name)
        if key == "start":
            new = replace(task, start=self.clamp(xy))
        elif key == "target":
            new = replace(task, target=self.clamp(xy))
        else:
            raise StudioError(f"a task has a 'start' and a 'target' pose, not {key!r}")
        layout = replace(
            self.layout, tasks=tuple(new if t.name == task.name else t for t in self.layout.tasks)
        )
        try:
            layout.validate(f"layout '{layout.name}'")
        except StartOnArmError as exc:
            raise StudioError(
                f"START {list(new.start)} of task '{task.name}' overlaps the arm at rest "
                "(θ = 0, where the object is placed); drag it away from the links"
            ) from exc
        except LayoutError as exc:
            raise StudioError(str(exc)) from exc
        self.layout = layout
        return new

    # -- reach -------------------------------------------------------------------------------------
    def reach(self, task: str | None = None) -> Reach:
        """The geometric reachability verdict of a task (cached per start/target)."""
        return self._check(self.config, self.task(task))

    def screen(self) -> ReachScreen:
        """The layout's reach screen (`run.screen_reach`'s), each task's computed once per start
        and target: what the panel flags and what Optimize hands to the run service."""
        return screen_layout(self.layout, self._check, self._nearest)

    def _check(self, rig: RigConfig, t: Task) -> Reach:
        key = (t.start, t.target)
        if key not in self._reach_cache:
            self._reach_cache[key] = check_task(rig, t)
        return self._reach_cache[key]

    def _nearest(self, rig: RigConfig, t: Task) -> tuple[float, float] | None:
        key = (t.start, t.target)
        if key not in self._nearest_cache:
            self._nearest_cache[key] = nearest_target(rig, t)
        return self._nearest_cache[key]

    def unreachable(self) -> dict[str, str]:
        """Task name → reason, for the tasks of the layout that no tool can do."""
        return {
            t.name: r.reason for t in self.layout.tasks if not (r := self.reach(t.name)).reachable
        }

    # -- files -------------------------------------------------------------------------------------
    def names(self) -> list[str]:
        """Layouts in `layouts_dir` (file stems), sorted."""
        if not self.layouts_dir.is_dir():
            return []
        return sorted(p.stem for p in self.layouts_dir.glob("*.toml"))

    def read(self, source: str | Path) -> Layout:
        """A layout from a file path or a name in `layouts_dir` (trusted callers: CLI, scripts)."""
        p = Path(source)
        if not (p.suffix == ".toml" or p.exists() or len(p.parts) > 1):
            p = self.layouts_dir / f"{p.name}.toml"
        return self._load(p)

    def open(self, name: str) -> Layout:
        """A layout by its name in `layouts_dir` only (what a browser may ask for)."""
        path = self._inside(f"{name}.toml", "layout")
        if not path.is_file():
            raise StudioError(f"no layout '{name}' in {self.layouts_dir}/ ({self._known()})")
        return self._load(path)

    def save(self, name: str | None = None) -> tuple[Path, str]:
        """Write the layout to `layouts_dir` by a TOML writer; returns (path, what was done).

        A file this editor did not write (a shipped layout, one from before) is never replaced:
        the layout goes to the next free `<name>-2.toml`, ... instead.
        """
        if name:
            self.layout = replace(self.layout, name=check_name(name, "layout"))
        stem = slug(self.layout.name)
        path = self._inside(f"{stem}.toml", "layout")
        note = ""
        n = 1
        while path.exists() and path not in self._written:
            n += 1
            path = self._inside(f"{stem}-{n}.toml", "layout")
            note = f" ({stem}.toml exists and is not replaced)"
        self.layouts_dir.mkdir(parents=True, exist_ok=True)
        write_text(path, self.layout.to_toml())  # a full disk never truncates a saved layout
        self._written.add(path)
        return path, f"saved layout '{self.layout.name}' to {self.layouts_dir / path.name}{note}"

    def _inside(self, file_name: str, what: str) -> Path:
        try:
            return confine(self.layouts_dir / file_name, [self.layouts_dir], what)
        except LayoutError as exc:
            raise StudioError(str(exc)) from exc

    def _load(self, path: Path) -> Layout:
        try:
            return Layout.load(path, self.config)
        except ConfigError as exc:
            raise StudioError(f"{exc} ({self._known()})") from exc

    def _known(self) -> str:
        return f"layouts in {self.layouts_dir}: {', '.join(self.names()) or 'none'}"


def check_name(name: str, what: str) -> str:
    """A layout or task name: anything printable on one line (the TOML writer escapes it); a
    task name names scene nodes too, so it has no slash."""
    name = str(name).strip()
    if not name or not name.isprintable():
        raise StudioError(f"{what} name {name!r} is empty or has a line break; choose another")
    if what == "task" and any(c in name for c in "/\\"):
        raise StudioError(f"task name {name!r} has / or \\; choose another")
    return name


def task_dict(task: Task) -> dict:
    return {"name": task.name, "start": list(task.start), "target": list(task.target)}
