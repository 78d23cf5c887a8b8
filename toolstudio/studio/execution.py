"""Execute in the studio: the nominal move on the studio's own rig, frame by frame, and trials.

The nominal execution runs on the rig the studio shows (so the camera sees it and the scene can
replay it); the perturbed trials of `toolstudio.execute` run on a private simulator, so the
displayed rig ends in the nominal outcome. On a real rig there is one execution and no trials.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from toolstudio.config import RigConfig
from toolstudio.execute import execute_task
from toolstudio.imaging import chamfer
from toolstudio.layout import Task
from toolstudio.rig.base import Rig
from toolstudio.rig.sim import SimRig, render_object_image
from toolstudio.studio.state import Frame, TaskReplay
from toolstudio.wire import Wire


def arm_to(rig: Rig, theta: ArrayLike) -> None:
    """Arm to θ with no object on the table (the simulator teleports, a real arm moves)."""
    if isinstance(rig, SimRig):
        rig.remove_object()
        rig.teleport(theta)
    else:
        remove = getattr(rig, "remove_object", None)
        if remove is not None:  # a real rig asks for the table to be cleared if it sees the object
            remove()
        rig.move(theta)


def replay_task(rig: Rig, task: Task, theta_start: ArrayLike, theta_end: ArrayLike) -> TaskReplay:
    """Place the object at START with the arm at θ_start, move to θ_end; keep every frame.

    The score is d_chamfer of the final task image to the target's, beside what doing nothing
    scores (the start image's), so a user sees whether the tool helped at all.
    """
    target = render_object_image(rig.config, task.target)
    frames: list[Frame] = []
    arm_to(rig, theta_start)
    events = list(rig.place_object(task.start))
    start_img = rig.task_image()

    def on_frame(theta: NDArray[np.float64]) -> None:
        frames.append(Frame(np.array(theta), rig.object_position(), rig.task_image()))

    on_frame(rig.arm.angles())
    if "overlap" not in events:
        rig.arm.move(np.asarray(theta_end, dtype=float), on_frame)
        on_frame(rig.arm.angles())
    events += rig.take_events()
    final = rig.task_image()
    return TaskReplay(
        task.name, tuple(frames), chamfer(final, target), chamfer(start_img, target), tuple(events)
    )


def perturbed_trials(
    rig: Rig, config: RigConfig, wire: Wire, task_result: Any, task: Task, trials: int, seed: int
) -> dict:
    """`toolstudio execute`'s perturbed trials (simulator only), as `TaskExecution.summary()`."""
    if not isinstance(rig, SimRig):
        return {}
    ex = execute_task(
        config,
        wire,
        task_result.theta_start,
        task_result.theta_end,
        task,
        trials=trials,
        seed=seed,
    )
    return ex.summary()
