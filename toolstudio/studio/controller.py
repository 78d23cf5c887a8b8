"""The studio's one controller: every action as a plain method, shared by all of its faces.

The viser app's callbacks call these methods, `toolstudio script` calls them from a TOML file, a
notebook calls them directly, and the tests call them with no browser at all. The controller owns
the state and combines the layout editor (`editor.LayoutEditor`, pure), the rig worker
(`rigworker.RigWorker`, the one thread that touches the rig), the run actions
(`running.RunActions`) and the tool on the arm (`tooling.ToolActions`). Views subscribe to be
told *what* changed and read the new values through properties, so any number of browser tabs
show the same state and closing one loses nothing.

Threading: state changes happen under one lock held only for moments, never while the rig
works; every action on the rig is queued to the rig worker, so a browser callback returns at
once even while a real rig waits for a person. Observers are called outside the lock, from the
thread that made the change; a failing observer is logged and never breaks an action. What the
studio decides for its user (clamping, stale answers, edits while running): docs/studio.md.
"""

from __future__ import annotations

import logging
import threading
from collections import deque
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from toolstudio.config import DEFAULT_RIG, RigConfig
from toolstudio.layout import Layout, LayoutError, Task
from toolstudio.optimize.reach import Reach
from toolstudio.optimize.trial_pool import TRIAL_WORKERS, TrialPool
from toolstudio.rig.base import Rig
from toolstudio.studio.editor import DEFAULT_LAYOUT, LayoutEditor
from toolstudio.studio.inputs import (
    make_rig,
    open_world,
    world_line,
)
from toolstudio.studio.rigworker import RigWorker
from toolstudio.studio.running import TOP_K, RunActions
from toolstudio.studio.state import ExecutionReport, Progress, RunSummary, Settings, StudioError
from toolstudio.studio.tooling import ToolActions
from toolstudio.wire import Wire, rasterize
from toolstudio.world import World

log = logging.getLogger(__name__)

__all__ = ["DEFAULT_LAYOUT", "DEFAULT_WIRE", "TOPICS", "TOP_K", "StudioController"]

DEFAULT_WIRE = Wire(np.array([[0.0, 0.0], [0.0, 0.15]]), "straight")

Observer = Callable[[str], None]
# Topics an observer is told about; it reads the new values through the controller's properties.
TOPICS = ("layout", "settings", "scene", "run", "progress", "execution", "message")


class StudioController(RunActions, ToolActions):
    """All studio actions as plain methods; see the module docstring for the rules it follows.

    Example (a notebook, or any script)::

        c = StudioController()
        c.load_layout("layouts/push.toml")
        c.set_settings(batch=24, iterations=30)
        run = c.optimize()          # blocks; start_optimize() returns a Future instead
        print(c.execute().summary())
    """

    def __init__(
        self,
        rig: RigConfig | None = None,
        *,
        backend: str = "sim",
        model: Any = None,
        layout: Layout | str | Path | None = None,
        layouts_dir: str | Path = "layouts",
        recordings_dir: str | Path = "recordings",
        runs_dir: str | Path | None = None,
        record: bool = True,
        rerun_web: Any = None,
        rig_options: dict[str, Any] | None = None,
        world: World | str | Path | None = None,
        trial_workers: int = TRIAL_WORKERS,
    ) -> None:
        """
        rig: the rig configuration (default: the project's default rig).
        backend: "sim", "real" or "twin" (`toolstudio.rig.backends`); rig_options go to it
            (e.g. real_config = the real rig's TOML).
        model: a ToolNet, a checkpoint path, or None for the shipped default model.
        layouts_dir: where layouts are listed, loaded from and saved to.
        recordings_dir: where each run's `.rrd` goes; runs go to `<recordings_dir>/runs` unless
            `runs_dir` says otherwise.
        record: write a Rerun recording of each run (needs `toolstudio.record`).
        rerun_web: a `recording.WebViewer` every run also streams to (`--rerun-web`).
        world: a world the model never saw (`toolstudio.world`: a World, a shipped name or a
            world file), on the simulator only: the rig the scene shows and Execute runs on is
            the world's, and each run's check, closed loop and confirmation happen there.
        trial_workers: processes that run the confirmation trials and round 1's early answer
            (`optimize.trial_pool`), spawned with the first run and closed with the studio;
            0: those trials run in this process.
        """
        self.config = rig or DEFAULT_RIG
        self.backend = backend
        self.world = open_world(world, self.config, backend)  # refused before the rig opens
        self.layouts_dir = Path(layouts_dir)
        self.recordings_dir = Path(recordings_dir)
        self.runs_dir = Path(runs_dir) if runs_dir is not None else self.recordings_dir / "runs"
        self.record = record
        self.rerun_web = rerun_web
        self._model_spec = model
        self._models: dict[str, Any] = {}  # variant → its model (`load_model`)
        self._model_names: dict[str, str] = {}
        self._pool = TrialPool(trial_workers) if trial_workers > 0 else None

        self._start_state()
        live = self.config if self.world is None else self.world.rig
        self._rig = RigWorker(make_rig(backend, live, **(rig_options or {})))
        self._wire: Wire | None = None
        self.editor = LayoutEditor(self.config, self.layouts_dir)
        if layout is not None:
            self.load_layout(layout, notify=False)
        self.set_tool(DEFAULT_WIRE, notify=False)

    def _start_state(self) -> None:
        """The lock, the observers, the optimisation worker and the state they guard."""
        self._lock = threading.RLock()
        self._observers: list[Observer] = []
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="studio-optimize")
        self._job: Future | None = None
        self._cancel = threading.Event()
        self._closed = False
        self._settings = Settings()
        self._status = "idle"  # idle | optimizing | executing
        self._progress = Progress()
        self._last_run: RunSummary | None = None
        self._last_execution: ExecutionReport | None = None
        self._messages: deque[tuple[str, str]] = deque(maxlen=50)

    # == observers =================================================================================
    def subscribe(self, observer: Observer) -> Callable[[], None]:
        """Call `observer(topic)` on every change (topics in `TOPICS`); returns an unsubscribe."""
        with self._lock:
            self._observers.append(observer)

        def unsubscribe() -> None:
            with self._lock, suppress(ValueError):
                self._observers.remove(observer)

        return unsubscribe

    def _notify(self, *topics: str) -> None:
        with self._lock:
            observers = list(self._observers)
        for topic in topics:
            for obs in observers:
                try:
                    obs(topic)
                except Exception:  # a broken view must never break an action
                    log.exception("studio observer failed on %r", topic)

    def _say(self, text: str, level: str = "info") -> None:
        with self._lock:
            self._messages.append((level, text))
        (log.warning if level != "info" else log.info)("%s", text)
        self._notify("message")

    def say(self, text: str, level: str = "info") -> None:
        """Add a line to the studio's log (every view shows it); level is info|warning|error."""
        self._say(text, level)

    # == read-only state ===========================================================================
    @property
    def rig(self) -> Rig:
        return self._rig.rig

    @property
    def world_line(self) -> str:
        """Which world the executions happen in, in words (the panel shows it)."""
        return world_line(self.world, self.backend)

    @property
    def layout(self) -> Layout:
        return self.editor.layout

    @property
    def selected_task(self) -> Task:
        with self._lock:
            return self.editor.task()

    @property
    def settings(self) -> Settings:
        return self._settings

    @property
    def status(self) -> str:
        return self._status

    @property
    def busy(self) -> bool:
        return self._status != "idle"

    @property
    def progress(self) -> Progress:
        return self._progress

    @property
    def last_run(self) -> RunSummary | None:
        return self._last_run

    @property
    def last_execution(self) -> ExecutionReport | None:
        return self._last_execution

    @property
    def messages(self) -> list[tuple[str, str]]:
        """(level, text) of the latest messages, oldest first; level is info|warning|error."""
        with self._lock:
            return list(self._messages)

    @property
    def current_wire(self) -> Wire | None:
        return self._wire

    def current_tool_image(self) -> NDArray[np.uint8] | None:
        return None if self._wire is None else rasterize(self._wire, self.config)

    def arm_angles(self) -> NDArray[np.float64]:
        return self._rig.read(lambda r: r.arm.angles())

    def object_position(self) -> NDArray[np.float64] | None:
        return self._rig.read(lambda r: r.object_position())

    def camera_frame(self) -> NDArray[np.uint8]:
        """The rig camera's latest RGB frame (H, W, 3)."""
        return self._rig.read(lambda r: r.camera.read())

    def task_image(self) -> NDArray[np.uint8]:
        """s: the 64×64 binarised task image of what the camera sees now."""
        return self._rig.read(lambda r: r.task_image())

    def settle(self, timeout: float | None = None) -> None:
        """Wait until every action queued on the rig so far has been done."""
        self._rig.settle(timeout)

    # == layouts (the editor, under the lock; the rig follows on its worker) =======================
    def layout_names(self) -> list[str]:
        """Layouts in `layouts_dir` (file stems), sorted."""
        return self.editor.names()

    def load_layout(self, layout: Layout | str | Path, *, notify: bool = True) -> Layout:
        """Load a layout (a Layout, a path, or a name in `layouts_dir`) and make it current."""
        if not isinstance(layout, Layout):
            layout = self.editor.read(layout)
        return self._edit(lambda e: e.use(layout), notify=notify)

    def open_layout(self, name: str) -> Layout:
        """Load a layout by its name in `layouts_dir`, nothing outside it (the panel's Load)."""
        layout = self.editor.open(name)
        return self._edit(lambda e: e.use(layout))

    def save_layout(self, name: str | None = None) -> Path:
        """Save the layout in `layouts_dir`; files it did not write are never replaced."""
        with self._lock:
            path, note = self.editor.save(name)
        self._say(note)
        self._notify("layout")
        return path

    def new_layout(self, name: str, tasks: list[dict] | None = None) -> Layout:
        """Start a layout from scratch: `tasks` as in TOML ([{name, start, target}, ...])."""
        return self.load_layout(self.editor.new(name, tasks))

    def select_task(self, name: str) -> Task:
        return self._edit(lambda e: e.select(name), clears=False)

    def add_task(
        self,
        name: str | None = None,
        start: ArrayLike | None = None,
        target: ArrayLike | None = None,
    ) -> Task:
        """Add a task (multi-task: one shared tool, one trajectory each) and select it.

        Without poses the new task copies the selected one shifted 4 cm further out, a spot a
        user then drags into place.
        """
        return self._edit(lambda e: e.add_task(name, start, target))

    def remove_task(self, name: str | None = None) -> None:
        self._edit(lambda e: e.remove_task(name))

    def workspace_limits(self) -> tuple[tuple[float, float], tuple[float, float]]:
        """Where an object centre may be: ((x0, x1), (y0, y1)) [m] (the drag limits)."""
        return self.editor.workspace_limits()

    def set_start(self, xy: ArrayLike, task: str | None = None) -> tuple[float, float]:
        """Move a task's START (clamped into the workspace); refused if it overlaps the arm."""
        return self._set_pose("start", xy, task)

    def set_target(self, xy: ArrayLike, task: str | None = None) -> tuple[float, float]:
        """Move a task's TARGET (clamped into the workspace); out-of-reach targets are flagged."""
        return self._set_pose("target", xy, task)

    def _set_pose(self, key: str, xy: ArrayLike, task: str | None) -> tuple[float, float]:
        new = self._edit(lambda e: e.set_pose(key, xy, task))
        pose = getattr(new, key)
        clamped = self._clamp_note(key, xy, pose)
        if clamped:
            self._say(f"task '{new.name}': {clamped}", "warning")
        reach = self.reach(new.name)
        if not reach.reachable:
            self._say(f"task '{new.name}' is out of reach: {reach.reason}", "warning")
        on_wire = self.start_on_wire().get(new.name)
        if key == "start" and on_wire:
            self._say(f"task '{new.name}': {on_wire}", "warning")
        return pose

    def _clamp_note(self, key: str, asked: ArrayLike, got: tuple[float, float]) -> str:
        """What the clamp into the workspace changed, in words ("" if nothing)."""
        a = np.asarray(asked, dtype=float).reshape(-1)
        limits = self.workspace_limits()
        moved = [
            f"{axis} {a[i]:g} is outside {limits[i][0]:.3f}..{limits[i][1]:.3f} m, set to {got[i]:g}"
            for i, axis in enumerate("xy")
            if abs(a[i] - got[i]) > 1e-3
        ]
        if not moved:
            return ""
        return f"{key.upper()} {' and '.join(moved)} (the object stays inside the workspace)"

    def stale_answer(self) -> str | None:
        """Why the last run's answer is not the answer for what is set now (None: it is)."""
        run = self._last_run
        with self._lock:
            return None if run is None else run.stale(self.layout, self._settings)

    def _edit(
        self, change: Callable[[LayoutEditor], Any], *, notify: bool = True, clears: bool = True
    ) -> Any:
        """One layout edit: refused while the arm executes; the rig and the views follow."""
        with self._lock:
            self._refuse_while_executing()
            try:
                out = change(self.editor)
            except LayoutError as exc:
                raise StudioError(str(exc)) from exc
            stale = clears and self._last_execution is not None
            if stale:
                self._last_execution = None
        self._reset_scene()
        if notify:
            self._notify("layout", "scene", *(("execution",) if stale else ()))
        return out

    def _refuse_while_executing(self) -> None:
        if self._status == "executing":
            raise StudioError("the arm is executing; wait a few seconds until it has finished")

    def reach(self, task: str | None = None) -> Reach:
        """The geometric reachability verdict of a task (cached per start/target)."""
        with self._lock:
            return self.editor.reach(task)

    def unreachable_tasks(self) -> dict[str, str]:
        """Task name → reason, for the tasks of the layout that no tool can do."""
        with self._lock:
            return self.editor.unreachable()

    # == settings ===================================================================================
    def set_settings(self, **changes: Any) -> Settings:
        """Change settings by name (mode, variant, batch, iterations, seed, fixed_tool, ...).

        A refused value changes nothing, and every view is told to show the settings again, so
        a tab that sent it goes back to what the studio really has.
        """
        try:
            with self._lock:
                self._settings = self._settings.updated(**changes)
                settings = self._settings
        finally:
            self._notify("settings")
        return settings

    # == the scene on the rig ======================================================================
    def _reset_scene(self) -> None:
        """Queue: arm at rest, the selected task's object at its START (what the camera shows)."""
        if self._status == "executing":
            return
        with self._lock:
            start = self.editor.task().start
        zero = np.zeros(self.config.arm.n_joints)

        def reset(rig: Rig) -> None:
            if rig.free_staging:  # a real object is placed by a person, when asked
                rig.remove_object()
                rig.go_to(zero)
                rig.place_object(start)
                rig.take_events()

        self._rig.do(reset, "placing the object").add_done_callback(
            lambda _f: self._notify("scene")
        )

    # == lifetime ==================================================================================
    def wait(self, timeout: float | None = None) -> None:
        """Wait for the running job (if any) to finish; its errors are not raised here."""
        job = self._job
        if job is not None:
            with suppress(Exception):
                job.result(timeout)

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._cancel.set()
        self._executor.shutdown(wait=True)
        if self._pool is not None:
            self._pool.close()
        self._rig.close()

    def __enter__(self) -> StudioController:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @contextmanager
    def observing(self, observer: Observer) -> Iterator[None]:
        unsubscribe = self.subscribe(observer)
        try:
            yield
        finally:
            unsubscribe()
