"""Executing a tool + trajectory on the simulated rig, as a trial on the real rig would go.

The arm first goes to θ_start with no object on the table, then the object is placed at the
task's start; if the arm or wire already covers that spot the trial is infeasible and counts as
"object not moved" (d_chamfer of the start image to the target). Trials differ by small seeded
perturbations (object start pose, friction), because one lucky execution proves nothing.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike

from toolstudio.config import RigConfig
from toolstudio.imaging import SUCCESS_CHAMFER, Image, chamfer
from toolstudio.layout import Task
from toolstudio.rig.base import JointLimitError, MoveRecord, Rig, check_limits
from toolstudio.rig.sim import SimRig, render_object_image
from toolstudio.wire import Wire, rasterize

__all__ = [
    "SUCCESS_CHAMFER",
    "Perturbation",
    "TaskExecution",
    "Trial",
    "execute_result",
    "execute_task",
    "run_trial",
]


@dataclass(frozen=True)
class Perturbation:
    """How trials differ: object start offset (uniform in a disc) and friction scale."""

    position: float = 0.003  # [m] radius of the start-pose perturbation
    friction: float = 0.2  # ± fraction of table and contact friction


@dataclass
class Trial:
    final_xy: list[float]
    chamfer: float
    infeasible: bool
    events: list[str] = field(default_factory=list)
    # θ, s and the object's position at every frame of the move, when it was recorded (not saved)
    move: MoveRecord | None = field(default=None, repr=False, compare=False)

    def to_json(self) -> dict:
        return {
            "final_xy": self.final_xy,
            "chamfer": self.chamfer,
            "infeasible": self.infeasible,
            "events": list(self.events),
        }


@dataclass
class TaskExecution:
    name: str
    trials: list[Trial]

    @property
    def chamfers(self) -> np.ndarray:
        return np.array([t.chamfer for t in self.trials])

    def summary(self, success_chamfer: float = SUCCESS_CHAMFER) -> dict:
        c = self.chamfers
        return {
            "mean": float(c.mean()),
            "var": float(c.var()),
            "sd": float(c.std()),
            "success": float(np.mean(c < success_chamfer)),
            "trials": [float(v) for v in c],
            "infeasible": int(sum(t.infeasible for t in self.trials)),
            "events": sorted({e for t in self.trials for e in t.events}),
        }

    def to_json(self) -> dict:
        return {
            "name": self.name,
            "final_chamfer": self.summary(),
            "details": [t.to_json() for t in self.trials],
        }


def execute_task(
    rig_config: RigConfig,
    wire: Wire,
    theta_start: ArrayLike,
    theta_end: ArrayLike,
    task: Task,
    trials: int = 5,
    seed: int = 0,
    perturbation: Perturbation | None = None,
    rig: Rig | None = None,
    on_move: Callable[[MoveRecord], None] | None = None,
    first_trial: int = 0,
) -> TaskExecution:
    """Run one task `trials` times; trial k uses seed (seed, k), so results are reproducible.

    `first_trial` numbers the trials on from an earlier call on the same seed: a check that
    wants three more trials of a candidate gets new perturbations, not the first ones again.

    `on_move` receives every feasible trial's move with θ and s at each frame: an execution is
    a data point like a collected move, which is how the closed loop (`optimize/closed_loop.py`)
    learns from what its candidates really did.

    On a physical rig (`rig` not a SimRig) the arm moves to θ_start instead of jumping there, the
    object is placed at the perturbed start by whoever places objects, and friction cannot be
    scaled: its trials differ by what really varies.
    """
    perturbation = perturbation or Perturbation()
    rig = rig or SimRig(rig_config)
    rig.attach_tool(wire)
    target = render_object_image(rig_config, task.target)
    out = []
    for k in range(first_trial, first_trial + trials):
        rng = np.random.default_rng([seed, k])
        r = perturbation.position * np.sqrt(rng.uniform())
        a = rng.uniform(0, 2 * np.pi)
        start = np.asarray(task.start) + r * np.array([np.cos(a), np.sin(a)])
        mu = 1.0 + rng.uniform(-perturbation.friction, perturbation.friction)
        trial = run_trial(rig, theta_start, theta_end, start, target, mu, on_move is not None)
        if on_move is not None and trial.move is not None:
            on_move(trial.move)
        out.append(trial)
    return TaskExecution(task.name, out)


def run_trial(
    rig: Rig,
    theta_start: ArrayLike,
    theta_end: ArrayLike,
    start: ArrayLike,
    target: Image,
    friction_scale: float = 1.0,
    record: bool = False,
) -> Trial:
    """One execution: the arm to θ_start over an empty table, the object at `start`, the move to
    θ_end, scored by d_chamfer of the final task image to `target`.

    Every execution goes through here (the perturbed trials, the studio's execution on its own
    rig), so they all stage the scene the same way. A start the arm or wire already covers is
    infeasible: the object cannot be put there, and the trial scores the start image. With
    `record`, the move's frames (θ, s, object position) come back in `Trial.move`.
    """
    rig.remove_object()
    rig.go_to(theta_start)
    rig.take_events()
    start = np.asarray(start, dtype=float)
    events = rig.place_object(start, friction_scale)
    if "overlap" in events:
        s = rig.task_image()
        rig.take_events()
        return Trial(list(map(float, start)), chamfer(s, target), True, ["overlap"])
    move = rig.move(theta_end, record=record)
    final = rig.object_position()
    s = rig.task_image()
    final_xy = [float("nan")] * 2 if final is None else list(map(float, final))
    return Trial(final_xy, chamfer(s, target), False, move.events, move if record else None)


def execute_result(
    result_dir: str | Path,
    trials: int = 5,
    seed: int = 0,
    wire_path: str | Path | None = None,
    as_given: bool = False,
    perturbation: Perturbation | None = None,
    rig: Rig | None = None,
) -> dict:
    """Every task of an optimisation result, executed with its fabricated wire (execute.json).

    `rig` is the rig to execute on (default: a SimRig of the result's rig); its config must be
    the result's. The caller owns it (and closes it).

    The wire is what a person would bend: `wire_path` (a fabricated wire.json), else the
    result's own wire made bendable, else the wire traced from the tool image; `as_given` runs
    the result's wire polyline unchanged instead (simulator studies). Fidelity of the wire to
    the optimised image is reported with it, so an execution is never read without it.
    """
    from toolstudio.fabricate.pipeline import fabricate_plan, wire_file_to_plan, wire_for_result
    from toolstudio.results import OptimizeResult, ResultError

    result_dir = Path(result_dir)
    result = OptimizeResult.load(result_dir)
    config = result.rig_config()
    image = result.tool(result_dir)
    if as_given:
        if not result.wire:
            raise ResultError(
                f"{result_dir} has no wire of its own to run as given; drop --as-given to "
                "fabricate one from its tool image"
            )
        wire = Wire.load(result_dir / result.wire)
        info = {
            "source": "as-given",
            "length_m": wire.length,
            "bends": None,
            "fidelity_chamfer": chamfer(rasterize(wire, config), image),
            "warnings": ["executed the stored polyline unchanged: it may not be bendable"],
        }
    else:
        if wire_path is not None:
            plan, notes, given = wire_file_to_plan(Path(wire_path), config)
            report = fabricate_plan(
                plan, image, config, "given+repaired" if notes else "given", notes, given.points
            )
        else:
            report = wire_for_result(result_dir)[0]
        wire = report.wire
        info = {
            k: v
            for k, v in report.to_json().items()
            if k in ("source", "length_m", "bends", "fidelity_chamfer", "accepted", "warnings")
        }
    info["points"] = wire.points.round(6).tolist()
    for t in result.tasks:  # refuse before running anything, naming the task
        for key in ("theta_start", "theta_end"):
            try:
                check_limits(config, getattr(t, key))
            except JointLimitError as exc:
                raise JointLimitError(f"task '{t.name}' {key}: {exc}") from None
    if rig is None:
        rig = SimRig(config)
    elif rig.config != config:
        raise ResultError(
            f"{result_dir} was optimised for another rig than the one to execute on: "
            + "; ".join(config.differences(rig.config))
        )
    tasks = []
    for t in result.tasks:
        task = Task(
            t.name, (float(t.start[0]), float(t.start[1])), (float(t.target[0]), float(t.target[1]))
        )
        run = execute_task(
            config, wire, t.theta_start, t.theta_end, task, trials, seed, perturbation, rig
        )
        summary = run.summary()
        tasks.append(
            {
                "name": t.name,
                "theta_start": list(t.theta_start),
                "theta_end": list(t.theta_end),
                "final_chamfer": summary,
                "infeasible": summary["infeasible"],
                "success_rate": summary["success"],
                "details": run.to_json()["details"],
            }
        )
    every = [c for t in tasks for c in t["final_chamfer"]["trials"]]
    return {
        "result": str(result_dir),
        "mode": result.mode,
        "variant": result.variant,
        "wire": info,
        "trials": trials,
        "seed": seed,
        "success_chamfer": SUCCESS_CHAMFER,
        "tasks": tasks,
        "runs": len(every),
        "infeasible": sum(t["infeasible"] for t in tasks),
        "success_rate": float(np.mean([c < SUCCESS_CHAMFER for c in every])) if every else 0.0,
        "mean_chamfer": float(np.mean(every)) if every else float("nan"),
    }
