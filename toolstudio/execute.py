"""Executing a tool + trajectory on the simulated rig, as a trial on the real rig would go.

The arm first goes to θ_start with no object on the table, then the object is placed at the
task's start; if the arm or wire already covers that spot the trial is infeasible and counts as
"object not moved" (d_chamfer of the start image to the target). Trials differ by small seeded
perturbations (object start pose, friction), because one lucky execution proves nothing.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np
from numpy.typing import ArrayLike

from toolstudio.config import RigConfig
from toolstudio.imaging import chamfer
from toolstudio.layout import Task
from toolstudio.rig.sim import SimRig, render_object_image
from toolstudio.wire import Wire

SUCCESS_CHAMFER = 100.0  # [px] executed d_chamfer below this is a success (≈ 2 cm for Ø 40 mm)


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
            "details": [asdict(t) for t in self.trials],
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
    rig: SimRig | None = None,
) -> TaskExecution:
    """Run one task `trials` times; trial k uses seed (seed, k), so results are reproducible."""
    perturbation = perturbation or Perturbation()
    rig = rig or SimRig(rig_config)
    rig.attach_tool(wire)
    target = render_object_image(rig_config, task.target)
    out = []
    for k in range(trials):
        rng = np.random.default_rng([seed, k])
        r = perturbation.position * np.sqrt(rng.uniform())
        a = rng.uniform(0, 2 * np.pi)
        start = np.asarray(task.start) + r * np.array([np.cos(a), np.sin(a)])
        mu = 1.0 + rng.uniform(-perturbation.friction, perturbation.friction)
        out.append(_trial(rig, theta_start, theta_end, start, mu, target))
    return TaskExecution(task.name, out)


def _trial(rig: SimRig, theta_start, theta_end, start, mu_scale, target) -> Trial:
    rig.remove_object()
    rig.teleport(theta_start)  # no object on the table yet: nothing to sweep
    rig.take_events()
    events = rig.place_object(start, mu_scale)
    if "overlap" in events:
        s = rig.task_image()
        rig.take_events()
        return Trial(list(map(float, start)), chamfer(s, target), True, ["overlap"])
    events = rig.move(theta_end).events
    final = rig.object_position()
    s = rig.task_image()
    return Trial(list(map(float, final)), chamfer(s, target), False, events)
