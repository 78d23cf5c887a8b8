"""The tool on the studio's arm, and the tool and trajectory a run keeps fixed.

Part of `StudioController` (it inherits them), like `running.RunActions`: the wire is the
current tool at once, under the controller's lock, and the rig mounts it on its worker in order,
so a browser callback never waits for a person bending or mounting a wire.
"""

from __future__ import annotations

import threading
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from toolstudio.collision import clearance
from toolstudio.config import RigConfig
from toolstudio.layout import Layout, LayoutError, confine
from toolstudio.studio.inputs import default_trajectory, load_tool_file
from toolstudio.studio.rigworker import RigWorker
from toolstudio.studio.state import RunSummary, Settings, StudioError
from toolstudio.wire import Wire, WireError, random_wire


class ToolActions:
    """Mount a wire, a wire file or a random one; the fixed tool and trajectory of a run."""

    _lock: threading.RLock
    _rig: RigWorker
    _settings: Settings
    _last_run: RunSummary | None
    _wire: Wire | None
    config: RigConfig
    layouts_dir: Path
    recordings_dir: Path

    if TYPE_CHECKING:  # what the controller defines for these actions

        @property
        def layout(self) -> Layout: ...
        def _notify(self, *topics: str) -> None: ...
        def _refuse_while_executing(self) -> None: ...
        def _reset_scene(self) -> None: ...

    def start_on_wire(self) -> dict[str, str]:
        """Task name → why, for STARTs the wire mounted now overlaps with the arm at rest.

        Accepted (a designed tool replaces the wire), but the object cannot stand there while
        this wire is on: the rig places it with the arm at rest.
        """
        wire = self._wire
        if wire is None:
            return {}
        zero = np.zeros(self.config.arm.n_joints)
        return {
            t.name: f"START {list(t.start)} overlaps the wire mounted on the arm at rest; "
            "drag it clear of the wire (or mount another tool)"
            for t in self.layout.tasks
            if clearance(self.config, wire, zero, t.start) < 0
        }

    def set_tool(self, wire: Wire | None, *, notify: bool = True) -> None:
        """Put a wire on the arm (the simulator builds it; on a real rig a person does).

        The wire is the current tool at once; the rig mounts it on its worker, in order.
        """
        if wire is not None:
            try:
                wire.check_fits(self.config)
            except WireError as exc:
                raise StudioError(f"this wire cannot be mounted: {exc}") from exc
        with self._lock:
            self._refuse_while_executing()
            self._wire = wire
        self._rig.do(lambda r: r.attach_tool(wire), "mounting the tool")
        self._reset_scene()
        if notify:
            self._notify("scene")

    def load_tool(self, path: str | Path) -> Wire:
        """Mount a wire from a wire .json (e.g. a run's fabrication/wire.json)."""
        tool = load_tool_file(path, self.config)
        if not isinstance(tool, Wire):
            raise StudioError(
                f"{path} is a tool image; only a wire .json can be mounted on the arm"
            )
        self.set_tool(tool)
        return tool

    def random_tool(self, seed: int | None = None) -> Wire:
        """Mount a random tool from the collection's families (seeded: reproducible)."""
        seed = self._settings.seed if seed is None else seed
        wire = random_wire(np.random.default_rng(seed), self.config)
        self.set_tool(wire)
        return wire

    def _fixed_tool(self) -> Wire | NDArray[np.uint8]:
        s = self._settings
        if s.fixed_tool == "file":
            if not s.tool_file:
                raise StudioError(
                    "fixed tool 'file' needs a tool file (a wire .json or a tool .png)"
                )
            try:  # the setting may come from a browser: only the studio's own folders
                path = confine(s.tool_file, [self.layouts_dir, self.recordings_dir], "tool file")
            except LayoutError as exc:
                raise StudioError(str(exc)) from exc
            return load_tool_file(path, self.config)
        if s.fixed_tool == "random":
            return random_wire(np.random.default_rng(s.seed), self.config)
        if self._wire is None:
            raise StudioError("no tool is on the arm; choose fixed tool 'random' or 'file'")
        return self._wire

    def _fixed_trajectory(self, layout: Layout) -> NDArray[np.float64]:
        previous: dict[str, list[float]] = {}
        if self._last_run is not None:
            previous = {
                t.name: t.theta_start + t.theta_end
                for t in self._last_run.result.tasks
                if t.theta_start  # a refused run has no trajectory
            }
        return np.array(
            [previous.get(t.name, default_trajectory(self.config, t)) for t in layout.tasks],
            dtype=float,
        )
