"""Does the model tell a solution from a failure? Predicted against executed d_chamfer per move.

Why: on hard tasks the optimiser fails although a long simulator search finds a wire and move that
succeed, because the model scores that solution as badly as its own failures (it predicted about
450 px for moves that execute at 6 and 28 px). Validation loss on random pushes does not show
this: the metric is taken on *successful hard moves* (each hard task of a suite keeps the move
that achieved it, found by the large-budget oracle and executed), so it tracks exactly the
bottleneck. A model that ranks solutions well predicts small chamfers for them; "predicted ≈
executed" is the goal, and the fraction predicted to succeed (< 100 px) the headline.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
import torch

from toolstudio.config import RigConfig
from toolstudio.execute import SUCCESS_CHAMFER, execute_task
from toolstudio.layout import Task
from toolstudio.optimize.objective import TaskImages, predicted_chamfer
from toolstudio.wire import Wire, rasterize


@dataclass(frozen=True)
class MoveScore:
    name: str
    predicted: float  # the model's d_chamfer for the move [px]
    executed: float  # mean executed d_chamfer over the trials [px]
    executed_success: float  # fraction of trials < 100 px


def score_move(
    model: torch.nn.Module,
    rig: RigConfig,
    task: Task,
    move: dict,
    name: str = "",
    trials: int = 5,
    seed: int = 1,
) -> MoveScore:
    """The model's predicted d_chamfer for `move` (wire JSON, θ_start, θ_end) and its execution."""
    wire = Wire.from_json(move["wire"])
    th_s = np.asarray(move["theta_start"], dtype=np.float32)
    th_e = np.asarray(move["theta_end"], dtype=np.float32)
    images = TaskImages.render(rig, (task,))
    device = next(model.parameters()).device

    def tensor(a: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(a, dtype=torch.float32, device=device)

    with torch.no_grad():
        pred = model(
            tensor(images.s_current[:1, None]),
            tensor(rasterize(wire, rig)[None, None]),
            tensor(np.concatenate([th_s, th_e])[None]),
        )
    pc = predicted_chamfer(pred[0, 0].cpu().numpy(), images.s_current[0], images.s_target[0])
    ex = execute_task(rig, wire, th_s, th_e, task, trials=trials, seed=seed)
    return MoveScore(
        name, pc, float(ex.chamfers.mean()), float(np.mean(ex.chamfers < SUCCESS_CHAMFER))
    )


def summarize(scores: Iterable[MoveScore]) -> dict:
    """Median predicted vs executed, and how many solutions the model would recognise."""
    s = list(scores)
    if not s:
        return {"moves": 0}
    pred = np.array([m.predicted for m in s])
    exe = np.array([m.executed for m in s])
    return {
        "moves": len(s),
        "median_predicted": round(float(np.median(pred)), 1),
        "median_executed": round(float(np.median(exe)), 1),
        "predicted_success": int(np.sum(pred < SUCCESS_CHAMFER)),
        "executed_success": int(np.sum(exe < SUCCESS_CHAMFER)),
    }


__all__ = ["MoveScore", "score_move", "summarize"]
