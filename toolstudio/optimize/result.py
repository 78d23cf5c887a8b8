"""Judging the answer and writing it: per-task figures, warnings, result.json and the
task panels.
"""

from __future__ import annotations

import functools
import json
import math
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from toolstudio.describe import command_line, write_result_readme
from toolstudio.imaging import SUCCESS_CHAMFER
from toolstudio.layout import Layout, Task, layout_to_dict
from toolstudio.optimize.geometry_checks import ToolShape
from toolstudio.optimize.objective import predicted_chamfer
from toolstudio.optimize.problem import OptimizeConfig, Problem, Solution
from toolstudio.optimize.reach import Reach, ReachScreen, check_task
from toolstudio.results import (
    CONFIRM_SUCCESS_RATE,
    OUT_OF_REACH,
    ConfirmationRun,
    OptimizeResult,
    TaskCheck,
    TaskResult,
    task_checks,
    verdict_of,
    verdict_sentence,
    write_directory,
    write_image,
)


def judge(problem: Problem, sol: Solution) -> list[TaskResult]:
    """Per-task figures of the answer: loss, predicted d_chamfer, feasibility, reachability."""
    if sol.wire is not None:
        shape = ToolShape(problem.rig, wire=sol.wire)
    else:
        shape = ToolShape(problem.rig, image=sol.tool)
    out = []
    for k, task in enumerate(problem.tasks):
        th_s, th_e = sol.theta(k)
        reach: Reach = check_task(problem.rig, task)
        pc = predicted_chamfer(
            sol.predictions[k], problem.images.s_current[k], problem.images.s_target[k]
        )
        gap = float(shape.clearance(th_s[None], np.asarray(task.start))[0])
        notes = []
        if not reach.reachable:
            notes.append(f"unreachable: {reach.reason}")
        if gap < 0:
            notes.append(
                f"infeasible start: the tool or arm at θ_start overlaps the object by "
                f"{-gap * 1000:.1f} mm"
            )
        if pc >= SUCCESS_CHAMFER:
            notes.append(
                f"predicted to fail: predicted d_chamfer {pc:.0f} px ≥ {SUCCESS_CHAMFER:.0f} px"
            )
        out.append(
            TaskResult(
                name=task.name,
                start=list(task.start),
                target=list(task.target),
                theta_start=[float(v) for v in th_s],
                theta_end=[float(v) for v in th_e],
                loss=float(sol.task_losses[k]),
                predicted_chamfer=float(pc),
                feasible=bool(gap >= 0),
                reachable=reach.reachable,
                predicted_success=bool(pc < SUCCESS_CHAMFER),
                notes=notes,
            )
        )
    return out


def warnings_for(tasks: list[TaskResult], sol: Solution, confirmed: bool = False) -> list[str]:
    """The answer's warnings; a check's miss only where no confirmation spoke (it chose, the
    confirmation judges)."""
    out = [f"task '{t.name}': {n}" for t in tasks for n in t.notes]
    for t, c in zip(tasks, [] if confirmed else task_checks(sol.stats) or [], strict=False):
        if not c.passed():
            out.append(
                f"task '{t.name}': the answer failed its simulator check ({c.describe()}): "
                "no candidate found that does the task"
            )
    if sol.cancelled:
        out.append(f"cancelled after iteration {sol.stats.get('iterations_run', '?')}")
    return out


def write_result(
    directory: str | Path | None,
    problem: Problem,
    layout: Layout,
    config: OptimizeConfig,
    sol: Solution,
    model_name: str,
    *,
    force: bool = True,
    also: Callable[[Path, OptimizeResult], None] | None = None,
    confirmation: ConfirmationRun | None = None,
) -> OptimizeResult:
    """result.json + tool.png + one predicted-vs-target PNG per task (+ wire.json for wires).

    The verdict is decided by `confirmation` (the made wire on trials that chose nothing) where
    there is one; without it (a caller past the run service) by the check, else the prediction.

    Written whole or not at all (`results.write_directory`; an existing result is replaced only
    with `force`); `also(tmp, result)` adds files (e.g. fabrication) before result.json, the
    last file. `directory` None writes nothing: the result only.
    """
    tasks, passed = _checked_tasks(problem, sol)
    why = None if confirmation is None else confirmation.problem
    passed = _confirmed(tasks, passed, confirmation)
    verdict = verdict_of([t.reachable for t in tasks], passed, sol.cancelled)
    warnings = _result_warnings(tasks, sol, confirmation)
    wire_name = None if sol.wire is None else "wire.json"
    command = command_line()
    stats = {k: v for k, v in sol.stats.items() if _jsonable(v)}
    result = OptimizeResult(
        **_run_fields(layout, config, model_name),
        tool_image="tool.png",
        tasks=tasks,
        loss=float(sol.loss),
        wire=wire_name,
        warnings=warnings,
        extra={
            "config": asdict(config),
            "best_iteration": sol.iteration,
            "best_index": sol.index,
            "history": sol.history,
            "stats": stats,
            "task_images": {t.name: f"task-{_safe(t.name)}.png" for t in tasks},
            "command": command,  # what made it: README.md says it, execute's README repeats it
        },
        verdict=verdict,
        verdict_text=verdict_sentence(verdict, tasks, why),
        wire_sha256=None if confirmation is None else confirmation.wire_sha256,
        confirmation=None if confirmation is None else confirmation.settings,
    )

    if directory is not None:
        files = functools.partial(_write_files, problem=problem, sol=sol, result=result, also=also)
        write_directory(directory, files, force=force)
    return result


def _run_fields(layout: Layout, config: OptimizeConfig, model_name: str) -> dict[str, Any]:
    """What result.json says of the run whatever came of it: the layout, rig, model, settings."""
    return {
        "mode": config.mode,
        "variant": config.variant,
        "layout": layout_to_dict(layout),
        "rig": layout.rig.to_dict(),
        "model": model_name,
        "seed": config.seed,
        "batch": config.batch_size,
        "population": config.population_size,
        "iters": config.iters,
    }


# extra["refused"] of a refused result: what was not done, and why
REFUSED = (
    "out of reach: refused before optimizing; no optimization, check, confirmation or "
    "fine-tuning ran"
)


def refused_result(
    layout: Layout, config: OptimizeConfig, screen: ReachScreen, model_name: str
) -> OptimizeResult:
    """The result of a layout refused before optimising (a task out of reach): the verdict,
    each task's reason and nearest reachable target, and no tool (`tool_image` None), no
    trajectory, no loss, so nothing downstream can mistake it for an answer. Written like any
    result (`save_refusal`)."""
    tasks = [_refused_task(t, screen) for t in layout.tasks]
    return OptimizeResult(
        **_run_fields(layout, config, model_name),
        tool_image=None,
        tasks=tasks,
        loss=None,
        warnings=[t.out_of_reach() for t in tasks if not t.reachable],
        extra={"config": asdict(config), "refused": REFUSED, "command": command_line()},
        verdict=OUT_OF_REACH,
        verdict_text=verdict_sentence(OUT_OF_REACH, tasks),
    )


def _refused_task(task: Task, screen: ReachScreen) -> TaskResult:
    r, near = screen.reach[task.name], screen.nearest.get(task.name)
    return TaskResult(
        task.name,
        list(task.start),
        list(task.target),
        [],
        [],
        None,
        None,
        reachable=r.reachable,
        predicted_success=False,
        notes=[] if r.reachable else [f"unreachable: {r.reason}"],
        reach_reason=r.reason,
        nearest_target=None if near is None else [float(near[0]), float(near[1])],
    )


def save_refusal(
    directory: str | Path, result: OptimizeResult, force: bool, also: Callable | None = None
) -> None:
    """A refused result's directory, whole: `also`'s files, README.md, result.json."""

    def write(d: Path) -> None:
        if also is not None:
            also(d, result)
        write_result_readme(d, result.sentence, result.extra["command"], ("result.json",))
        result.save(d, None)

    write_directory(directory, write, force=force)


def _write_files(
    d: Path,
    problem: Problem,
    sol: Solution,
    result: OptimizeResult,
    also: Callable[[Path, OptimizeResult], None] | None,
) -> None:
    """The result's files into `d`, result.json last (`results.write_directory` renames `d`)."""
    if sol.wire is not None:
        (d / "wire.json").write_text(json.dumps(sol.wire.to_json(), indent=2))
    for k, t in enumerate(result.tasks):
        write_image(d / f"task-{_safe(t.name)}.png", task_panel(problem, sol, k))
    if also is not None:
        also(d, result)
    # last but result.json and the tool image: the README lists what is there
    command = result.extra["command"]
    write_result_readme(d, result.sentence, command, expected=("result.json", "tool.png"))
    result.save(d, sol.tool)


def _checked_tasks(problem: Problem, sol: Solution) -> tuple[list[TaskResult], list[bool]]:
    """Each task judged on the prediction, its check's mean beside it; whether each passed
    (its check where there is one, else the prediction)."""
    tasks = judge(problem, sol)
    recorded = task_checks(sol.stats)
    checks: list[TaskCheck | None] = [None] * len(tasks) if recorded is None else list(recorded)
    for t, c in zip(tasks, checks, strict=False):
        t.checked_chamfer = None if c is None or not math.isfinite(c.mean) else c.mean
    passed = [
        t.predicted_success if c is None else c.passed()
        for t, c in zip(tasks, checks, strict=False)
    ]
    return tasks, passed


def _confirmed(
    tasks: list[TaskResult], passed: list[bool], confirmation: ConfirmationRun | None
) -> list[bool]:
    """The confirmation's say, where it spoke: its trials per task decide (none pass when it
    could not run); without one, `passed` stands."""
    if confirmation is None:
        return passed
    for t, trials in zip(tasks, confirmation.tasks or (), strict=False):
        t.confirm(trials)
    if confirmation.problem is not None:
        return [False] * len(tasks)
    if confirmation.tasks is not None:
        return [c.passed() for c in confirmation.tasks]
    return passed


def _result_warnings(
    tasks: list[TaskResult], sol: Solution, confirmation: ConfirmationRun | None
) -> list[str]:
    """Why the confirmation could not run first, then the run's warnings, then each task whose
    made wire failed its confirmation."""
    spoke = confirmation is not None and confirmation.tasks is not None
    warnings = warnings_for(tasks, sol, spoke)
    if confirmation is not None and confirmation.problem is not None:
        warnings.insert(0, confirmation.problem)
    for t in tasks:
        confirmed = t.confirmation()
        if confirmed is not None and not confirmed.passed():
            warnings.append(
                f"task '{t.name}': the made wire failed its confirmation ({confirmed.describe()}; "
                f"a success needs {100 * CONFIRM_SUCCESS_RATE:.0f} % below {SUCCESS_CHAMFER:.0f} px)"
            )
    return warnings


def task_panel(problem: Problem, sol: Solution, k: int, scale: int = 4) -> NDArray[np.uint8]:
    """One PNG per task: s_current | predicted | s_target | overlay (pred green, target red)."""
    im = problem.images
    cur = im.s_current[k].astype(np.float32)
    pred = np.clip(sol.predictions[k], 0, 1).astype(np.float32)
    tgt = im.s_target[k].astype(np.float32)
    gray = [np.repeat((x * 255).astype(np.uint8)[..., None], 3, axis=2) for x in (cur, pred, tgt)]
    overlay = np.zeros((*tgt.shape, 3), np.uint8)
    overlay[..., 1] = (pred * 255).astype(np.uint8)
    overlay[..., 2] = (tgt * 255).astype(np.uint8)  # BGR: red channel
    sep = np.full((tgt.shape[0], 2, 3), 128, np.uint8)
    row = np.concatenate([gray[0], sep, gray[1], sep, gray[2], sep, overlay], axis=1)
    return cv2.resize(row, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in name)


def _jsonable(v: Any) -> bool:
    return isinstance(v, int | float | str | bool | list | dict | type(None))
