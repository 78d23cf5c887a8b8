"""The studio's run actions: Optimize, Cancel, Execute, Export, as part of `StudioController`.

Kept apart from the layout and tool editing of `controller.py`, which they share the state and
the lock of: the controller inherits them. Optimisation runs on its own worker (it never uses
the studio's rig); Execute is queued on the rig worker, after whatever the rig was asked before.
A finished run's verdict (`RunSummary.verdict`) is said first in its log line and goes into the
export's name when it is not a success.
"""

from __future__ import annotations

import functools
import importlib
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from toolstudio.atomic import write_bytes
from toolstudio.layout import Layout, LayoutError, confine
from toolstudio.optimize import kernels
from toolstudio.optimize.reach import ReachScreen
from toolstudio.optimize.shown import TOP_K, distinct_best
from toolstudio.optimize.state import IterationState
from toolstudio.optimize.trial_pool import TrialPool
from toolstudio.optimize.variants import variant_of
from toolstudio.rig.base import Rig
from toolstudio.run import AnswerSoFar, RunEvent, run_layout
from toolstudio.studio import jobs, runs
from toolstudio.studio.editor import LayoutEditor
from toolstudio.studio.rigworker import RigWorker
from toolstudio.studio.state import ExecutionReport, Progress, RunSummary, Settings, StudioError
from toolstudio.wire import Wire
from toolstudio.world import World


class RunActions:
    """Optimize / Cancel / Execute / Export; the state they use is set up by the controller."""

    _lock: threading.RLock
    _executor: ThreadPoolExecutor
    _rig: RigWorker
    _job: Future | None
    _cancel: threading.Event
    _closed: bool
    _settings: Settings
    _status: str
    _progress: Progress
    _last_run: RunSummary | None
    _last_execution: ExecutionReport | None
    _wire: Wire | None
    _model_spec: Any
    _models: dict[str, Any]
    _model_names: dict[str, str]
    _pool: TrialPool | None
    runs_dir: Path
    recordings_dir: Path
    record: bool
    rerun_web: Any
    config: Any
    world: World | None
    editor: LayoutEditor

    if TYPE_CHECKING:  # what the controller defines for these actions

        @property
        def rig(self) -> Rig: ...
        @property
        def layout(self) -> Layout: ...
        def _say(self, text: str, level: str = "info") -> None: ...
        def _notify(self, *topics: str) -> None: ...
        def _fixed_tool(self) -> Wire | NDArray[np.uint8]: ...
        def _fixed_trajectory(self, layout: Layout) -> NDArray[np.float64]: ...

    # == optimise ==================================================================================
    def start_optimize(self) -> Future:
        """Start an optimisation of the current layout on the worker; returns its Future.

        The Future's result is a `RunSummary`; progress arrives through observers ("progress")
        and `progress`: each phase (`Progress.banner`) and, in a closed loop, the best checked
        answer so far (`Progress.answer`). The layout's reach screen is the editor's (computed
        once per task state) and is what the run service refuses on: a task out of reach refuses
        the layout at once, without loading or running the optimiser, and the run's verdict
        (out_of_reach, the reason, the nearest reachable target) is the headline. The last
        execution's results are cleared: they belong to the run before.
        """
        with self._lock:
            self._refuse_if_busy("optimize")
            layout, settings = self.layout, self._settings
            screen = self.editor.screen()
            tool = self._fixed_tool() if settings.mode == "trajectory" else None
            trajectory = self._fixed_trajectory(layout) if settings.mode == "tool" else None
            self._cancel.clear()
            self._status = "optimizing"
            self._last_execution = None
            rounds = settings.rounds if variant_of(settings.variant).closed_loop else 1
            self._progress = Progress(
                iterations=rounds * (settings.iterations + 1) - 1,
                rounds=rounds,
                task_names=tuple(t.name for t in layout.tasks),
            )
            run = functools.partial(self._run, layout, settings, tool, trajectory, screen)
            self._job = self._executor.submit(self._optimize_job, run)
        self._notify("run", "progress", "execution")
        return self._job

    def optimize(self, timeout: float | None = None) -> RunSummary:
        """Optimise and wait for the result (scripts, notebooks, tests)."""
        return self.start_optimize().result(timeout)

    def cancel(self) -> bool:
        """Stop the running optimisation after its current iteration; False if none runs.

        A closed loop that has a confirmed answer already (`Progress.answer`) keeps it: it is
        the run's answer, with its verdict; otherwise the answer is the best so far, cancelled.
        """
        with self._lock:
            if self._status != "optimizing":
                return False
            self._cancel.set()
            answer = self._progress.answer
        if answer is None:
            self._say("cancelling: the optimization stops after this iteration")
        else:
            self._say(
                f"cancelling: keeping the best checked answer so far (round {answer.round + 1}: "
                f"{answer.result.sentence})"
            )
        return True

    def _refuse_if_busy(self, what: str) -> None:
        if self._closed:
            raise StudioError("the studio is closed")
        if self._status != "idle":
            raise StudioError(
                f"cannot {what} while {self._status}; wait for it to finish"
                + (" or Cancel it" if self._status == "optimizing" else "")
            )

    def _optimize_job(self, optimize: Callable[[], RunSummary]) -> RunSummary:
        """The worker's job around `optimize` (`_run`): the run kept, logged; the status back."""
        try:
            run = optimize()
            with self._lock:
                self._last_run = run
                self._progress = replace(self._progress, done=True)
            for text, level in jobs.optimize_summary(run, self._progress.counter):
                self._say(text, level)
            return run
        except Exception as exc:
            self._say(f"optimization failed: {exc}", "error")
            raise
        finally:
            with self._lock:
                self._status = "idle"
            self._notify("run", "progress")

    def _run(
        self,
        layout: Layout,
        settings: Settings,
        tool: Wire | NDArray | None,
        trajectory: NDArray | None,
        screen: ReachScreen,
    ) -> RunSummary:
        """The studio's one call into the run service (`run_layout`, as `toolstudio optimize`
        makes it): the result and its fabrication into a new run directory, the recording
        beside it. A layout the screen refuses is answered without loading the model."""
        if screen.refused:
            model, name = None, self._model_label(settings.variant)
        else:
            model = self.load_model(settings.variant)
            name = self._model_names[settings.variant]
        t0 = time.perf_counter()
        rrd = jobs.recording_path(layout, self.recordings_dir) if self.record else None
        stem = rrd.stem if rrd is not None else runs.run_stem(layout.name)
        directory = runs.new_run_directory(self.runs_dir / stem)
        recorders: list[Any] = []

        def recorder(images: Any) -> Any:
            assert rrd is not None
            recorders.append(
                jobs.make_recorder(layout, settings, rrd, name, TOP_K, self.rerun_web, images)
            )
            return recorders[-1]

        outcome = run_layout(
            layout,
            runs.run_settings(settings, self.world),
            directory,
            model=model,
            name=name,
            recorder=recorder if rrd is not None else None,
            should_stop=self._cancel.is_set,
            on_iteration=self._on_iteration,
            on_event=self._on_event,
            tool=tool,
            trajectory=trajectory,
            fabricate=True,
            force=True,  # `new_run_directory` reserved it, empty
            screen=screen,
            pool=self._pool,
        )
        fab = outcome.fabrication
        if fab is not None and fab.summary:
            self._say(f"fabricated: {fab.summary}")
        made = recorders[0] if recorders and recorders[0].enabled else None
        seconds = time.perf_counter() - t0
        return jobs.run_summary(
            outcome, layout, settings, seconds, None if made is None else made.path
        )

    def _on_iteration(self, state: IterationState) -> None:
        """Copy what the views show out of the optimiser's arrays (they are reused)."""
        losses = np.asarray(state.losses, dtype=float)
        finite = np.where(np.isfinite(losses), losses, np.inf)
        tools = np.asarray(state.tools)
        candidates = (tools[distinct_best(tools, losses)] > 0).astype(np.uint8)
        best = state.best
        with self._lock:
            p = self._progress
            new_round = int(state.round) != p.round and bool(p.best_losses)
            self._progress = replace(
                p,
                iteration=int(state.iteration),
                iterations=int(state.iterations),
                round=int(state.round),
                round_start=len(p.best_losses) if new_round else p.round_start,
                round_bests=(*p.round_bests, p.best_losses[-1]) if new_round else p.round_bests,
                best_losses=(*p.best_losses, float(best.loss)),
                batch_min=(*p.batch_min, float(finite.min()) if len(finite) else float("nan")),
                best_tool=np.array(best.tool, dtype=np.uint8),
                best_prediction=np.array(best.prediction, dtype=np.float32),
                best_u=np.array(best.u, dtype=float),
                candidates=candidates,
                task_names=tuple(state.task_names) or p.task_names,
                phase=None,  # optimizing
            )
        self._notify("progress")

    def _on_event(self, event: RunEvent) -> None:
        """The run service's progress: a phase for the banner, or the best checked answer so
        far (made and confirmed) for the headline, said in the log too."""
        with self._lock:
            if isinstance(event, AnswerSoFar):
                self._progress = replace(self._progress, answer=event)
            else:
                self._progress = replace(self._progress, phase=event)
        answer = event if isinstance(event, AnswerSoFar) else None
        if answer is not None:
            self._say(
                f"best checked answer so far (round {answer.round + 1}): "
                f"{answer.result.sentence}; the closed loop goes on refining (Cancel keeps it)",
                "info" if answer.result.verdict == "success" else "warning",
            )
        self._notify("progress")

    def load_model(self, variant: str | None = None) -> Any:
        """The Tool-Net to optimise `variant` with (default: the settings'), loaded once.

        A given model serves every variant; without one each variant gets its own shipped model
        (`toolstudio.run.models`), as `toolstudio optimize` does. Called by the first optimisation
        (on the worker, so the panel stays responsive) or earlier by whoever wants a bad
        checkpoint reported at start-up. The trial workers (`optimize.trial_pool`) are spawned
        here too, once, so they have loaded the simulator by the first run's early answer (a
        first press that spawned them waited 4.9 s more for it, measured at load 6).
        """
        from toolstudio.run.models import ModelError, load_run_model, model_name

        if self._pool is not None and not self._pool.closed:
            self._pool.start()

        variant = variant or self._settings.variant
        if variant in self._models:
            return self._models[variant]
        if not self._models:
            threading.Thread(
                target=_warm_up, args=(self.record,), name="warm-up", daemon=True
            ).start()
        spec = self._model_spec
        if spec is not None and not isinstance(spec, str | Path):
            model, name = spec, str(getattr(spec, "name", "given model"))
        else:
            try:
                model = load_run_model(spec, self.config, "cpu", variant)
            except ModelError as exc:
                raise StudioError(f"cannot use the model: {exc}") from exc
            name = model_name(spec, variant)
        self._models[variant], self._model_names[variant] = model, name
        return model

    def _model_label(self, variant: str) -> str:
        """What result.json calls the model of `variant`, without loading it."""
        from toolstudio.run.models import model_name

        if variant in self._model_names:
            return self._model_names[variant]
        spec = self._model_spec
        if spec is not None and not isinstance(spec, str | Path):
            return str(getattr(spec, "name", "given model"))
        return model_name(spec, variant)

    # == fabrication and export ====================================================================
    def export(self) -> bytes:
        """A zip of the last run's fabrication outputs (bend table, template, guide, preview)."""
        run = self._require_run("export a bend template")
        try:  # only ever files of a run in the studio's own folders
            confine(run.directory, [self.runs_dir, self.recordings_dir], "run directory")
        except LayoutError as exc:
            raise StudioError(str(exc)) from exc
        return runs.export_zip(run)

    def export_name(self) -> str:
        run = self._require_run("export a bend template")
        tag = "" if run.verdict == "success" else f"-{run.verdict.replace('_', '-').upper()}"
        return f"toolstudio-{run.directory.name}{tag}.zip"

    def export_to(self, path: str | Path) -> Path:
        """Write `export()` to a file (a directory gets `export_name()` inside it)."""
        path = Path(path)
        if path.is_dir():
            path = path / self.export_name()
        path.parent.mkdir(parents=True, exist_ok=True)
        write_bytes(path, self.export())
        return path

    def _require_run(self, what: str) -> RunSummary:
        run = self._last_run
        if run is None:
            raise StudioError(f"nothing to {what} yet: press Optimize first")
        return run

    # == execute ===================================================================================
    def start_execute(self) -> Future:
        """Run the last run's (fabricated) tool and trajectories on the rig, on the rig worker."""
        with self._lock:
            self._refuse_if_busy("execute")
            run = self._require_run("execute")
            if run.wire is None:
                raise StudioError(
                    "the last run has no wire to mount ("
                    + ("; ".join(run.warnings) or "fabrication failed")
                    + ")"
                )
            self._status = "executing"
            self._wire = run.wire
            job = self._rig.submit(lambda: self._execute_job(run))
            self._job = job
        if run.verdict != "success":
            self._say(f"executing an answer whose verdict is '{run.sentence}'", "warning")
        self._notify("run")
        return job

    def execute(self, timeout: float | None = None) -> ExecutionReport:
        return self.start_execute().result(timeout)

    def _execute_job(self, run: RunSummary) -> ExecutionReport:
        try:
            report = jobs.execute(self.rig, run, self._settings, self._rig.lock, self.world)
            with self._lock:
                self._last_execution = report
            for name, s in report.summary().items():
                self._say(
                    f"executed task '{name}': the nominal move ends {s['final_chamfer']:.1f} px "
                    f"from the target (distance to target, d_chamfer; doing nothing: "
                    f"{s['start_chamfer']:.1f} px)"
                )
            self._notify("execution", "scene")
            return report
        except Exception as exc:
            self._say(f"execution failed: {exc}", "error")
            raise
        finally:
            with self._lock:
                self._status = "idle"
            self._notify("run")


def _warm_up(record: bool) -> None:
    """What a first press would otherwise wait for, done while the person places the task:
    the hot path's kernels built or found, and Rerun's modules imported and its layout made
    (measured on the first press after start-up: ≈ 1.2 s of its 1.5 s to the first candidates,
    2-core CPU at load ≈ 3)."""
    kernels.status()
    if record:
        from toolstudio.record import blueprint

        importlib.import_module("toolstudio.record.recorder")
        blueprint.optimization_blueprint()
