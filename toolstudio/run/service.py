"""One optimisation run, start to end: the only path from a layout to a result directory.

`toolstudio optimize`, `toolstudio script`, the studio and the evaluation all call `run_layout`,
so they render the task images once, screen reach once (`check_reach`, the one definition of
"reachable" they all show), optimise with the same settings and model, judge the answer with
the same verdict and write the same files. What differs between them is only what they pass in:
where the files go, a recorder, a cancel flag, a progress callback.

Order of work, and why:
1. the output directory is locked (`outlock.hold`: one writer at a time, whatever a killed
   writer left recovered) and checked before anything runs (an existing result needs `force`);
2. the task images are rendered once (`Problem.from_layout`) and handed to the recorder too;
3. reach is screened (`screen_reach`); a layout with a task out of reach is refused there and
   then, before any model is loaded: result.json says out_of_reach, each reason and the nearest
   reachable target, with no tool (`optimize.result.refused_result`), in well under a second
   instead of the minutes of optimising a tool that cannot exist. Otherwise an experience file
   is opened (a foreign one refused) and the model fine-tuned on it;
4. optimise; a cancel (the studio's button, Ctrl-C in the CLI) returns the best answer so far;
   with an experience file, the run's executions are appended to it, cancelled or not;
5. make the answer into the wire a person bends (from memory, not from its files) and confirm
   it on fresh trials (`run.confirm`): that decides the verdict; fabricate it, when asked;
6. write the directory whole (`results.write_directory`, result.json last), then tell the
   recorder the warnings, the verdict and how the run ended.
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
from toolstudio.outlock import hold
from toolstudio.results import SUCCESS, OptimizeResult, check_output_dir
from toolstudio.run.confirm import Fabrication, confirm, fabricate_solution
from toolstudio.run.experience import RunExperience
from toolstudio.run.models import load_run_model, model_device, model_name, resolve_device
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
    log: Callable[[str], None] | None = None,
    tool: Wire | NDArray | None = None,
    trajectory: NDArray | None = None,
    init_tools: NDArray | None = None,
    fabricate: bool = False,
    force: bool = False,
    files: Mapping[str, str] | None = None,
    screen: ReachScreen | None = None,
    refuse_out_of_reach: bool = True,
) -> RunOutcome:
    """Optimise `layout` with `settings` and write the result to `out` (None: write nothing).

    model: a loaded Tool-Net (its `name` for result.json), or None for `settings.model`, else
        the variant's shipped model. recorder: makes the run's Rerun recorder from the task
        images. should_stop / on_iteration (returning True) cancel: the answer is the best so
        far, marked cancelled. on_warning hears each unreachable task before optimising.
        fabricate: also fabricate the answer into `out/fabrication`. force: replace an
        existing result in `out`. tool / trajectory / init_tools: as `optimize.optimize`.
        files: name → text of more files for `out` (the CLI's settings.toml), written with the
        rest of the directory so they can never belong to another run.
        screen: the layout's reach screen where the caller has it (`screen_reach`), else made
        here. A task out of reach refuses the layout at once (`_refuse`), unless
        `refuse_out_of_reach` is False (the evaluation, which scores every method on it).
    """
    settings = settings or RunSettings()
    if out is not None:
        check_output_dir(out, force)
    screen = screen or screen_reach(layout)
    device = (model_device(model) if model is not None else None) or resolve_device(settings.device)
    config = settings.optimize_config(device)
    problem = Problem.from_layout(layout)
    if screen.refused and refuse_out_of_reach:
        name = name or (
            "given model" if model is not None else model_name(settings.model, settings.variant)
        )
        return _refuse(
            layout, problem, config, out, screen, name, recorder, on_warning, force, files
        )
    reach = screen.reach
    if model is None:
        model = load_run_model(settings.model, layout.rig, device, settings.variant)
        name = name or model_name(settings.model, settings.variant)
    name = name or "given model"
    kept, given = None, model
    if settings.experience is not None:
        kept = RunExperience.open(settings.experience, layout, config.variant)
        model = kept.prepare(model, config)
        on_execution = kept.recorder(on_execution)
    rec = recorder(problem.images) if recorder is not None else None
    for task, why in unreachable(reach).items():
        text = f"task '{task}' is out of reach: {why}"
        if on_warning is not None:
            on_warning(text)
        if rec is not None:
            rec.warning(text)

    def callback(state: IterationState) -> bool:
        if rec is not None:
            rec(state)
        stop = bool(on_iteration(state)) if on_iteration is not None else False
        return stop or (should_stop is not None and bool(should_stop()))

    answer: Solution | None = None
    try:
        try:
            sol = answer = optimize(
                model,
                problem,
                config,
                tool=tool,
                trajectory=trajectory,
                init_tools=init_tools,
                callback=callback,
                on_execution=on_execution,
                log=log,
                should_stop=should_stop,
            )
        finally:  # also cancelled or interrupted: every push made is kept
            if kept is not None:
                kept.save(config, cancelled=answer is None or answer.cancelled)
        if kept is not None:
            sol.stats["experience"] = kept.stats
            if sol.model is None and model is not given:  # found with the fine-tuned model
                sol.model = model
        # The wire a person bends, made once: it is what the confirmation executes, what
        # Execute mounts and (when asked) what is fabricated into the directory.
        made = fabricate_solution(sol, layout)
        confirmation = confirm(
            sol,
            problem,
            made,
            reach,
            settings.confirm,
            settings.seed,
            settings.perturbation,
            settings.world,
        )
        fab, also = None, None
        if fabricate:
            fab = made
            title_name = Path(out).name if out is not None else layout.name
            from toolstudio.fabricate.pipeline import result_title

            title = result_title(title_name, config.mode, config.variant)
            also = _write_fabrication(fab, sol, layout, title)
        if files:
            also = _with_files(also, files)
        result = write_result(
            out,
            problem,
            layout,
            config,
            sol,
            name,
            force=force,
            also=also,
            confirmation=confirmation,
        )
    except KeyboardInterrupt:
        if rec is not None:
            rec.cancelled("interrupted before the answer was written")
            rec.close()
        raise
    except BaseException as exc:
        if rec is not None:
            rec.failed(exc)
            rec.close()
        raise
    directory = None if out is None else Path(out)
    if fab is not None and directory is not None and (directory / FABRICATION_DIR).is_dir():
        fab.directory = directory / FABRICATION_DIR
    outcome = RunOutcome(result, sol, problem, directory, reach, name, fab)
    if rec is not None:
        _finish_recording(rec, outcome)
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
