"""The one execution record (`execution.json`) of every face that executes an answer.

`toolstudio execute`, the studio's Execute and each method of an evaluation run their trials
with `toolstudio.execute` and write what happened here, in one schema, so a reader (the
dataset export, the README of a result, a person) never has to know which face made it.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike

from toolstudio.atomic import write_text
from toolstudio.config import RigConfig
from toolstudio.describe import (
    EXECUTION_FILE,
    EXECUTION_SCHEMA_VERSION,
    command_line,
    write_result_readme,
)
from toolstudio.execute import Perturbation, Stream, TaskExecution, execute_task
from toolstudio.imaging import SUCCESS_CHAMFER, chamfer
from toolstudio.layout import Task
from toolstudio.rig.base import JointLimitError, Rig, check_limits
from toolstudio.wire import Wire, rasterize

if TYPE_CHECKING:
    from toolstudio.results import OptimizeResult

__all__ = [
    "execute_result",
    "execution_record",
    "task_record",
    "wire_info",
    "write_execution",
]


def task_record(
    name: str,
    theta_start: ArrayLike,
    theta_end: ArrayLike,
    execution: TaskExecution,
    **extra: object,
) -> dict:
    """One task of an execution record: the move, every trial, and its success rate in the
    verdict's words (`results.Confirmation.describe`, "fresh trials")."""
    from toolstudio.results import Confirmation

    summary = execution.summary()
    rate = Confirmation(tuple(summary["trials"]))
    return {
        "name": name,
        "theta_start": [float(v) for v in np.asarray(theta_start, dtype=float)],
        "theta_end": [float(v) for v in np.asarray(theta_end, dtype=float)],
        "success_rate": rate.rate,
        "success_interval": list(rate.interval),
        "success_text": rate.describe("fresh trials"),
        "final_chamfer": summary,
        "infeasible": summary["infeasible"],
        "details": execution.to_json()["details"],
        **extra,
    }


def execution_record(
    tasks: list[dict],
    wire: dict,
    trials: int,
    seed: int,
    perturbation: Perturbation,
    stream: Stream = Stream.EXECUTE,
    **context: object,
) -> dict:
    """The one execution record (`execution.json`) of every face that executes an answer:
    `toolstudio execute`, the studio's Execute and each method of an evaluation. Its verdict
    follows the run's rule: success when every task's trials reach `CONFIRM_SUCCESS_RATE`."""
    from toolstudio.results import FAILED_CHECK, SUCCESS, Confirmation

    every = [c for t in tasks for c in t["final_chamfer"]["trials"]]
    ok = bool(tasks) and all(
        Confirmation(tuple(t["final_chamfer"]["trials"])).passed() for t in tasks
    )
    words = "; ".join(
        (f"task '{t['name']}' " if len(tasks) > 1 else "") + t["success_text"] for t in tasks
    )
    return {
        "schema_version": EXECUTION_SCHEMA_VERSION,
        **context,
        "verdict": str(SUCCESS if ok else FAILED_CHECK),
        "verdict_text": f"{SUCCESS if ok else FAILED_CHECK}: {words}",
        "wire": wire,
        "trials": trials,
        "seed": seed,
        "stream": stream.name.lower(),
        "perturbation": perturbation.to_json(),
        "success_chamfer": SUCCESS_CHAMFER,
        "tasks": tasks,
        "runs": len(every),
        "infeasible": sum(t["infeasible"] for t in tasks),
        "success_rate": float(np.mean([c < SUCCESS_CHAMFER for c in every])) if every else 0.0,
        "mean_chamfer": float(np.mean(every)) if every else None,
    }


def write_execution(path: str | Path, record: dict) -> Path:
    """Write an execution record whole or not at all (`atomic.write_text`), so a full disk
    never leaves a truncated file that reads as an execution."""
    path = Path(path)
    record.setdefault("command", command_line())  # what made it (README.md repeats it)
    write_text(path, json.dumps(record, indent=2))
    if path.name == EXECUTION_FILE and (path.parent / "result.json").is_file():
        _describe_result(path.parent)  # beside its result (CLI, studio): the README lists it
    return path


def _describe_result(directory: Path) -> None:
    """The result directory's README.md again, now with the execution record in it."""
    from toolstudio.results import OptimizeResult, ResultError

    try:
        result = OptimizeResult.load(directory)
    except ResultError:
        return  # a record beside a broken result.json: the record stands, the README stays
    write_result_readme(directory, result.sentence, result.extra.get("command"))


def wire_info(wire: Wire, source: str, sha256: str | None, **more: object) -> dict:
    """What an execution record says of the wire it ran (its points and fingerprint with it)."""
    return {"source": source, "sha256": sha256, **more, "points": wire.points.round(6).tolist()}


def execute_result(
    result_dir: str | Path,
    trials: int = 5,
    seed: int = 0,
    wire_path: str | Path | None = None,
    as_given: bool = False,
    perturbation: Perturbation | None = None,
    rig: Rig | None = None,
    world_rig: RigConfig | None = None,
    world: dict | None = None,
    engine: str = "pymunk",
) -> dict:
    """Every task of an optimisation result, executed with its made wire (`execution_record`).

    `world_rig`: execute on that rig (a world's, `toolstudio.world`; pass its trial model as
    `perturbation`, its description as `world`, for the record, and its physics as `engine`)
    instead of the result's.

    `rig` is the rig to execute on (default: a SimRig of the result's rig); its config must be
    the result's. The caller owns it (and closes it).

    The wire is what a person bends: `wire_path` (a fabricated wire.json), else the result's own
    wire as fabrication makes it (the checked wire itself: the optimiser designs bendable ones),
    else the wire traced from the tool image; `as_given` runs the result's wire polyline
    unchanged instead (simulator studies). Fidelity of the wire to the optimised image is
    reported with it, so an execution is never read without it. The trials come from Execute's
    own random stream: none of them chose the answer or decided its verdict.
    """
    from toolstudio.results import OptimizeResult

    perturbation = perturbation or Perturbation()
    result_dir = Path(result_dir)
    result = OptimizeResult.load(result_dir)
    config = result.rig_config()
    where = world_rig or config  # the rig the trials happen on
    wire, info = _wire_to_run(result, result_dir, wire_path, as_given)
    _check_task_limits(result, config)
    rig = _rig_to_run_on(rig, where, engine, result_dir)
    tasks = []
    for t in result.tasks:
        task = Task(
            t.name, (float(t.start[0]), float(t.start[1])), (float(t.target[0]), float(t.target[1]))
        )
        run = execute_task(
            where, wire, t.theta_start, t.theta_end, task, trials, seed, perturbation, rig
        )
        tasks.append(task_record(t.name, t.theta_start, t.theta_end, run))
    return execution_record(
        tasks,
        info,
        trials,
        seed,
        perturbation,
        result=str(result_dir),
        mode=result.mode,
        variant=result.variant,
        result_verdict=result.sentence,
        world=world,
    )


def _wire_to_run(
    result: OptimizeResult, result_dir: Path, wire_path: str | Path | None, as_given: bool
) -> tuple[Wire, dict]:
    """The wire `execute_result` runs and what its record says of it (`wire_info`)."""
    from toolstudio.fabricate.pipeline import fabricate_plan, wire_file_to_plan, wire_for_result
    from toolstudio.results import ResultError

    config = result.rig_config()
    image = result.tool(result_dir)
    if as_given:
        if not result.wire:
            raise ResultError(
                f"{result_dir} has no wire of its own to run as given; drop --as-given to "
                "fabricate one from its tool image"
            )
        wire = Wire.load(result_dir / result.wire)
        return wire, wire_info(
            wire,
            "as-given",
            None,
            length_m=wire.length,
            bends=None,
            fidelity_chamfer=chamfer(rasterize(wire, config), image),
            warnings=["executed the stored polyline unchanged: it may not be bendable"],
        )
    if wire_path is not None:
        plan, notes, given = wire_file_to_plan(Path(wire_path), config)
        report = fabricate_plan(
            plan, image, config, "given+repaired" if notes else "given", notes, given.points
        )
    else:
        report = wire_for_result(result_dir)[0]
    keep = ("length_m", "bends", "fidelity_chamfer", "accepted", "warnings")
    made = report.to_json()
    info = wire_info(report.wire, report.source, report.plan.sha256, **{k: made[k] for k in keep})
    return report.wire, info


def _check_task_limits(result: OptimizeResult, config: RigConfig) -> None:
    """Refuse before running anything, naming the task whose angles the rig cannot reach."""
    for t in result.tasks:
        for key in ("theta_start", "theta_end"):
            try:
                check_limits(config, getattr(t, key))
            except JointLimitError as exc:
                raise JointLimitError(f"task '{t.name}' {key}: {exc}") from None


def _rig_to_run_on(rig: Rig | None, where: RigConfig, engine: str, result_dir: Path) -> Rig:
    """The caller's rig, which must be the one the trials happen on, else a new simulator."""
    from toolstudio.results import ResultError

    if rig is None:
        from toolstudio.rig.backends import simulator

        return simulator(where, engine)
    if rig.config != where:
        raise ResultError(
            f"{result_dir} was optimized for another rig than the one to execute on: "
            + "; ".join(where.differences(rig.config))
        )
    return rig
