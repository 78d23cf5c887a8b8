"""Execute in the studio: the nominal move on the studio's own rig, frame by frame, and trials.

The nominal execution runs on the rig the studio shows (so the camera sees it and the scene can
replay it); the perturbed trials of `toolstudio.execute` run on a private simulator, so the
displayed rig ends in the nominal outcome. A rig that cannot be staged freely (a physical one)
gives its one execution and no trials.
"""

from __future__ import annotations

from typing import Any

from numpy.typing import ArrayLike

from toolstudio.config import RigConfig
from toolstudio.execute import Perturbation, TaskExecution, execute_task, run_trial
from toolstudio.imaging import chamfer
from toolstudio.layout import Task
from toolstudio.rig.base import Rig
from toolstudio.rig.sim import render_object_image
from toolstudio.studio.state import Frame, TaskReplay
from toolstudio.wire import Wire


def replay_task(rig: Rig, task: Task, theta_start: ArrayLike, theta_end: ArrayLike) -> TaskReplay:
    """Place the object at START with the arm at θ_start, move to θ_end; keep every frame.

    The score is d_chamfer of the final task image to the target's, beside what doing nothing
    scores (the start image's), so a user sees whether the tool helped at all.
    """
    target = render_object_image(rig.config, task.target)
    trial = run_trial(rig, theta_start, theta_end, task.start, target, record=True)
    frames: list[Frame] = []
    start_chamfer = trial.chamfer  # infeasible: the start image is the final one
    if trial.move is not None:
        move = trial.move
        frames += map(Frame, move.thetas, move.positions, move.images)
        start_chamfer = chamfer(move.images[0], target)
    frames.append(Frame(rig.arm.angles(), rig.object_position(), rig.task_image()))
    return TaskReplay(task.name, tuple(frames), trial.chamfer, start_chamfer, tuple(trial.events))


def perturbed_trials(
    rig: Rig,
    config: RigConfig,
    wire: Wire,
    task_result: Any,
    task: Task,
    trials: int,
    seed: int,
    perturbation: Perturbation | None = None,
) -> TaskExecution | None:
    """`toolstudio execute`'s perturbed trials where the studio's rig can be staged freely (the
    simulator), on `config` (a world's rig, with its `perturbation`); on a physical rig its one
    execution is the answer (None)."""
    if not rig.free_staging:
        return None
    ex = execute_task(
        config,
        wire,
        task_result.theta_start,
        task_result.theta_end,
        task,
        trials=trials,
        seed=seed,
        perturbation=perturbation,
    )
    return ex
