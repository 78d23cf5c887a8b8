"""One optimisation run, start to end: the only path from a layout to a result directory.

`toolstudio optimize`, `toolstudio script`, the studio and the evaluation all call `run_layout`,
so they render the task images once, screen reach once (`check_reach`, the one definition of
"reachable" they all show), optimise with the same settings and model, judge the answer with
the same verdict and write the same files. What differs between them is only what they pass in:
where the files go, a recorder, a cancel flag, a progress callback.

Its order is what makes a run's files trustworthy: the output is locked and checked before any
work; a task out of reach is refused before any model loads (in well under a second, instead of
minutes spent on a tool that cannot exist); the answer is made into the wire a person bends and
confirmed on fresh trials, which decides the verdict (a closed loop's anytime answer included,
and Cancel keeps it); the directory is written whole, result.json last. Step by step, with the
modules each step calls: docs/developing.md ("Follow a run").
"""

from __future__ import annotations

import functools
import shutil
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ParamSpec

from numpy.typing import NDArray

from toolstudio.layout import Layout
from toolstudio.optimize.objective import TaskImages
from toolstudio.optimize.optimizer import OptimizeConfig, Problem, Solution, optimize, write_result
from toolstudio.optimize.reach import Reach, ReachScreen, screen_layout
from toolstudio.optimize.result import refused_result, save_refusal
from toolstudio.optimize.state import ExecutionCallback, IterationState
from toolstudio.optimize.trial_pool import TrialPool
from toolstudio.outlock import hold
from toolstudio.results import SUCCESS, OptimizeResult, check_output_dir
from toolstudio.run.confirm import Fabrication
from toolstudio.run.experience import RunExperience
from toolstudio.run.models import load_run_model, model_device, model_name, resolve_device
from toolstudio.run.progress import EventCallback, Watch
from toolstudio.run.settings import RunSettings
from toolstudio.wire import Wire

FABRICATION_DIR = "fabrication"
_P = ParamSpec("_P")
Warn = Callable[[str], None]
# Makes the run's recorder from the task images the optimiser uses (rendered once per run).
RecorderFactory = Callable[[TaskImages], Any]


@dataclass
class RunOutcome:
    """What a run produced: the result (as in result.json), the raw answer, where it went."""

    result: OptimizeResult
    solution: Solution | None  # None: refused before optimising (out of reach)
    problem: Problem
    directory: Path | None
    reach: dict[str, Reach]
    model_name: str
    fabrication: Fabrication | None = None

    @property
    def verdict(self) -> str:
        return self.result.verdict

    @property
    def succeeded(self) -> bool:
        return self.result.verdict == SUCCESS

    @property
    def cancelled(self) -> bool:
        return self.solution is not None and bool(self.solution.cancelled)

    @property
    def refused(self) -> bool:
        """Refused before optimising: a task out of reach, so nothing was optimised."""
        return self.solution is None

    @property
    def answer(self) -> Solution:
        """The optimised answer, for callers that never get a refusal (`refuse_out_of_reach`
        False) or have checked `refused`."""
        if self.solution is None:
            raise RuntimeError(f"refused, nothing was optimized: {self.result.sentence}")
        return self.solution

    @property
    def warnings(self) -> list[str]:
        fab = [] if self.fabrication is None else self.fabrication.warnings
        return list(self.result.warnings) + fab


def screen_reach(layout: Layout) -> ReachScreen:
    """The one reach screen of a layout (`optimize.reach.screen_layout`): what every face shows
    and what `run_layout` refuses on; a face that screened already hands it to `run_layout`."""
    return screen_layout(layout)


def check_reach(layout: Layout) -> dict[str, Reach]:
    """Task name → the geometric reach screen (`optimize.reach.check_task`) of each task."""
    return screen_reach(layout).reach


def unreachable(reach: Mapping[str, Reach]) -> dict[str, str]:
    """Task name → why no tool can do it, for the tasks that fail the screen."""
    return {name: r.reason for name, r in reach.items() if not r.reachable}


def _write_fabrication(fab: Fabrication, sol: Solution, layout: Layout, title: str) -> Callable:
    """The hook that writes fabrication outputs into the run's (temporary) directory."""
    from toolstudio.fabricate.pipeline import write_outputs
    from toolstudio.fabricate.verdict import stamp_of

    def write(tmp: Path, result: OptimizeResult) -> None:
        if fab.report is None:
            return
        verdict = stamp_of(result)  # a failed answer is fabricated as what it is
        try:
            write_outputs(
                fab.report,
                sol.tool,
                layout.rig,
                tmp / FABRICATION_DIR,
                title=title,
                verdict=verdict,
            )
        except OSError:
            raise
        except Exception as exc:  # a guide the mesher cannot build: the run itself stands
            shutil.rmtree(tmp / FABRICATION_DIR, ignore_errors=True)
            fab.warnings.append(f"fabrication failed: {exc}")

    return write


def _holding_out(run: Callable[_P, RunOutcome]) -> Callable[_P, RunOutcome]:
    """`run` under the lock of its `out` (the third argument) from its first step to its last:
    a second run into the same directory is refused before it optimises, not after."""

    @functools.wraps(run)
    def locked(*args: _P.args, **kwargs: _P.kwargs) -> RunOutcome:
        out = kwargs["out"] if "out" in kwargs else (args[2] if len(args) > 2 else None)
        if out is None:
            return run(*args, **kwargs)
        with hold(out):  # type: ignore[arg-type]
            return run(*args, **kwargs)

    return locked


@_holding_out
# long: the one entry point of every face; its keywords and their docs are most of it (body ~20)
def run_layout(
    layout: Layout,
    settings: RunSettings | None = None,
    out: str | Path | None = None,
    *,
    model: Any = None,
    name: str | None = None,
    recorder: RecorderFactory | None = None,
    should_stop: Callable[[], bool] | None = None,
    on_iteration: Callable[[IterationState], Any] | None = None,
    on_warning: Warn | None = None,
    on_execution: ExecutionCallback | None = None,
    on_event: EventCallback | None = None,
    log: Callable[[str], None] | None = None,
    tool: Wire | NDArray | None = None,
    trajectory: NDArray | None = None,
    init_tools: NDArray | None = None,
    fabricate: bool = False,
    force: bool = False,
    files: Mapping[str, str] | None = None,
    screen: ReachScreen | None = None,
    refuse_out_of_reach: bool = True,
    pool: TrialPool | None = None,
) -> RunOutcome:
    """Optimise `layout` with `settings` and write the result to `out` (None: write nothing).

    model: a loaded Tool-Net (its `name` for result.json), else `settings.model` or the
        variant's shipped model. recorder: makes the run's Rerun recorder from the task images.
        should_stop / on_iteration (returning True) cancel: the answer is the best so far,
        marked cancelled. on_warning hears each unreachable task before optimising; on_event
        the run's `progress.Phase`s and a closed loop's answers so far, confirmed (a cancel
        after one keeps it: `progress.Watch`). fabricate: also fabricate the answer into
        `out/fabrication`. force: replace an existing result in `out`. tool / trajectory /
        init_tools: as `optimize.optimize`. files: name → text of more files written with the
        directory, so they never belong to another run (the CLI's settings.toml).
        screen: the layout's reach screen where the caller has it (`screen_reach`). A task out
        of reach refuses the layout at once (`_refuse`) unless `refuse_out_of_reach` is False
        (the evaluation, which scores every method on it). pool: worker processes for the
        simulator trials of the confirmations, of round 1's early answer and of each round's
        check (the studio's; the same trials, and the same moves learned, as without).
    """
    settings = settings or RunSettings()
    if out is not None:
        check_output_dir(out, force)
    screen = screen or screen_reach(layout)
    config, problem = _config_and_problem(layout, settings, model)
    if screen.refused and refuse_out_of_reach:
        name = name or _model_label(model, settings)
        return _refuse(
            layout, problem, config, out, screen, name, recorder, on_warning, force, files
        )
    run = _Run.start(layout, settings, config, problem, screen.reach, out, model, name, pool)
    watch, on_execution = run.listen(recorder, on_event, on_execution, on_warning)
    return run.run(
        _iteration_callback(run.rec, watch, on_iteration, should_stop),
        fabricate,
        force,
        files,
        tool=tool,
        trajectory=trajectory,
        init_tools=init_tools,
        on_execution=on_execution,
        log=log,
        should_stop=should_stop,
        progress=watch.loop,
    )


def _config_and_problem(
    layout: Layout, settings: RunSettings, model: Any
) -> tuple[OptimizeConfig, Problem]:
    """The optimiser's config on the given model's device (else the settings'), and the
    layout's problem."""
    device = (model_device(model) if model is not None else None) or resolve_device(settings.device)
    return settings.optimize_config(device), Problem.from_layout(layout)


def _model_label(model: Any, settings: RunSettings) -> str:
    """The model's name for result.json when the caller gave none."""
    return "given model" if model is not None else model_name(settings.model, settings.variant)


def _iteration_callback(
    rec: Any,
    watch: Watch,
    on_iteration: Callable[[IterationState], Any] | None,
    should_stop: Callable[[], bool] | None,
) -> Callable[[IterationState], bool]:
    """Each iteration to the recorder and the caller; True (stop) when either asks."""

    def callback(state: IterationState) -> bool:
        watch.iteration(state)
        if rec is not None:
            rec(state)
        stop = bool(on_iteration(state)) if on_iteration is not None else False
        return stop or (should_stop is not None and bool(should_stop()))

    return callback


@dataclass
class _Run:
    """One run past the reach screen, step by step: what each step needs from the ones before."""

    layout: Layout
    settings: RunSettings
    config: OptimizeConfig
    problem: Problem
    reach: dict[str, Reach]
    out: str | Path | None
    model: Any
    name: str
    given: Any = None  # the model as loaded or given, before an experience file's fine-tuning
    kept: RunExperience | None = None
    rec: Any = None
    watch: Watch | None = None
    pool: TrialPool | None = None

    @classmethod
    def start(
        cls,
        layout: Layout,
        settings: RunSettings,
        config: OptimizeConfig,
        problem: Problem,
        reach: dict[str, Reach],
        out: str | Path | None,
        model: Any,
        name: str | None,
        pool: TrialPool | None = None,
    ) -> _Run:
        """The run with its model: the given one, else `settings.model` or the shipped one."""
        if model is None:
            model = load_run_model(settings.model, layout.rig, config.device, settings.variant)
            name = name or model_name(settings.model, settings.variant)
        name = name or "given model"
        return cls(
            layout, settings, config, problem, reach, out, model, name, given=model, pool=pool
        )

    def listen(
        self,
        recorder: RecorderFactory | None,
        on_event: EventCallback | None,
        on_execution: ExecutionCallback | None,
        on_warning: Warn | None,
    ) -> tuple[Watch, ExecutionCallback | None]:
        """The run's watch, recorder and experience file hooked up (unreachable tasks said);
        returns the watch and what hears each execution."""
        watch = self.watch = Watch(
            on_event, self.layout, self.problem, self.config, self.settings, self.reach, self.name,
            self.pool,
        )  # fmt: skip
        if on_event is not None:  # the check's trials, counted (they are recorded for it)
            on_execution = _both(on_execution, watch.execution)
        on_execution = self.learn(on_execution)
        self.rec = recorder(self.problem.images) if recorder is not None else None
        self.warn_unreachable(on_warning)
        return watch, on_execution

    def run(
        self,
        callback: Callable[[IterationState], bool],
        fabricate: bool,
        force: bool,
        files: Mapping[str, str] | None,
        **given: Any,
    ) -> RunOutcome:
        """Optimise, judge and write; the recording of a run that raised says how it ended."""
        try:
            sol = self.optimize(callback, **given)
            sol, fab, result = self.judge_and_write(sol, fabricate, force, files)
        except KeyboardInterrupt:
            self.recording_ends(None)
            raise
        except BaseException as exc:
            self.recording_ends(exc)
            raise
        finally:
            if self.watch is not None:
                self.watch.finish(wait=False)  # no early answer goes on after the run
        return self.outcome(sol, result, fab)

    def learn(self, on_execution: ExecutionCallback | None) -> ExecutionCallback | None:
        """With an experience file (a foreign one refused): the model fine-tuned on its earlier
        executions, and this run's executions kept for it."""
        if self.settings.experience is None:
            return on_execution
        self.kept = RunExperience.open(self.settings.experience, self.layout, self.config.variant)
        self.model = self.kept.prepare(self.model, self.config)
        return self.kept.recorder(on_execution)

    def warn_unreachable(self, on_warning: Warn | None) -> None:
        for task, why in unreachable(self.reach).items():
            text = f"task '{task}' is out of reach: {why}"
            if on_warning is not None:
                on_warning(text)
            if self.rec is not None:
                self.rec.warning(text)

    def optimize(self, callback: Callable[[IterationState], bool], **given: Any) -> Solution:
        """The optimiser's answer; an experience file keeps every push made, also when the run
        is cancelled or interrupted."""
        answer: Solution | None = None
        try:
            answer = optimize(
                self.model, self.problem, self.config, callback=callback, pool=self.pool, **given
            )
        finally:
            if self.kept is not None:
                self.kept.save(self.config, cancelled=answer is None or answer.cancelled)
        if self.kept is not None:
            answer.stats["experience"] = self.kept.stats
            if answer.model is None and self.model is not self.given:  # the fine-tuned model
                answer.model = self.model
        return answer

    def judge_and_write(
        self, sol: Solution, fabricate: bool, force: bool, files: Mapping[str, str] | None
    ) -> tuple[Solution, Fabrication | None, OptimizeResult]:
        """The run's answer (`Watch.answer_for`) and the wire a person bends, made once: it is
        what the confirmation executes (which decides the verdict), what Execute mounts and
        (when asked) what is fabricated into the directory; then the directory written whole."""
        layout, watch = self.layout, self.watch
        assert watch is not None  # set by run_layout before optimising
        # cancelled after an answer was confirmed: that answer, whole; an early answer that
        # checked strictly better than the round's own pick: that one
        sol = watch.answer_for(sol)
        made, confirmation = watch.confirmed(sol)
        fab, also = None, None
        if fabricate:
            from toolstudio.fabricate.pipeline import result_title

            fab = made
            title_name = Path(self.out).name if self.out is not None else layout.name
            title = result_title(title_name, self.config.mode, self.config.variant)
            also = _write_fabrication(fab, sol, layout, title)
        if files:
            also = _with_files(also, files)
        result = write_result(
            self.out, self.problem, layout, self.config, sol, self.name,
            force=force, also=also, confirmation=confirmation,
        )  # fmt: skip
        return sol, fab, result

    def recording_ends(self, exc: BaseException | None) -> None:
        """The recording of a run that raised: interrupted (None) or failed with `exc`."""
        if self.rec is None:
            return
        if exc is None:
            self.rec.cancelled("interrupted before the answer was written")
        else:
            self.rec.failed(exc)
        self.rec.close()

    def outcome(self, sol: Solution, result: OptimizeResult, fab: Fabrication | None) -> RunOutcome:
        directory = None if self.out is None else Path(self.out)
        if fab is not None and directory is not None and (directory / FABRICATION_DIR).is_dir():
            fab.directory = directory / FABRICATION_DIR
        outcome = RunOutcome(result, sol, self.problem, directory, self.reach, self.name, fab)
        if self.rec is not None:
            _finish_recording(self.rec, outcome)
        return outcome


def _refuse(
    layout: Layout,
    problem: Problem,
    config: OptimizeConfig,
    out: str | Path | None,
    screen: ReachScreen,
    name: str,
    recorder: RecorderFactory | None,
    on_warning: Warn | None,
    force: bool,
    files: Mapping[str, str] | None,
) -> RunOutcome:
    """A layout with a task out of reach: its result (the verdict, each reason and nearest
    reachable target, no tool) written at once, the recording told so; nothing optimised,
    checked, confirmed or fine-tuned, and no model loaded."""
    also = _with_files(None, files) if files else None
    result = refused_result(layout, config, screen, name)
    if out is not None:
        save_refusal(out, result, force, also)
    rec = recorder(problem.images) if recorder is not None else None
    for text in result.warnings:
        if on_warning is not None:
            on_warning(text)
        if rec is not None:
            rec.warning(text)
    if rec is not None:
        rec.event(f"verdict: {result.sentence}", "WARN")
        rec.finished("refused: a task is out of reach, nothing was optimized")
        rec.close()
    directory = None if out is None else Path(out)
    return RunOutcome(result, None, problem, directory, screen.reach, name)


def _both(first: ExecutionCallback | None, then: ExecutionCallback) -> ExecutionCallback:
    """`first` (when given), then `then`, on each execution."""

    def both(image: NDArray, move: Any) -> None:
        if first is not None:
            first(image, move)
        then(image, move)

    return both


def _with_files(also: Callable | None, files: Mapping[str, str]) -> Callable:
    """`also` (or nothing), then the given text files, into the run's temporary directory."""

    def write(tmp: Path, result: OptimizeResult) -> None:
        if also is not None:
            also(tmp, result)
        for file_name, text in files.items():
            (tmp / file_name).write_text(text)

    return write


def _finish_recording(rec: Any, outcome: RunOutcome) -> None:
    """Warnings, the verdict, and how the run ended; then the recording is closed."""
    for w in outcome.warnings:
        rec.warning(w)
    level = "INFO" if outcome.succeeded else "WARN"
    rec.event(f"verdict: {outcome.result.sentence}", level)
    if outcome.cancelled:
        rec.cancelled()
    else:  # a closed loop that succeeds early ends short of its last round's iterations
        rec.finished(complete=True)
    rec.close()
