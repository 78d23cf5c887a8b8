"""Experience that lasts, for one run: learn from the file first, add this run's moves at the end.

A run given an experience file (`RunSettings.experience`, `toolstudio optimize --experience`)
starts from a copy of its model fine-tuned on the file's earlier executions, the way the closed
loop fine-tunes between rounds (`optimize.closed_loop.learned_from`), so its first round already
knows what earlier candidates really did. Every move this run executes is kept and appended to
the file when the optimisation ends, also when it was cancelled or interrupted: on a real rig
each one was a push a person reset.

The file is opened (and a foreign or corrupt one refused) before anything runs. Each move is
stored with the task it was executed for: the run's task whose start is nearest the object's
first recorded position (the check perturbs starts by millimetres, tasks lie centimetres apart).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from toolstudio.layout import Layout
from toolstudio.optimize.closed_loop import LoopConfig, learned_from
from toolstudio.optimize.experience_file import ExecutedMove, ExperienceFile
from toolstudio.optimize.problem import OptimizeConfig, OptimizeError
from toolstudio.optimize.state import ExecutionCallback
from toolstudio.optimize.variants import variant_of
from toolstudio.rig.base import MoveRecord


@dataclass
class RunExperience:
    """The experience file of one run and the moves this run has executed so far."""

    file: ExperienceFile
    layout: Layout
    new: list[ExecutedMove] = field(default_factory=list)
    stats: dict[str, Any] = field(default_factory=dict)
    saved: bool = False

    @classmethod
    def open(cls, path: str | Path, layout: Layout, variant: str) -> RunExperience:
        if not variant_of(variant).closed_loop:
            raise OptimizeError(
                "--experience learns from executed wires: use it with --variant toolstudio "
                "(the paper variant is the paper as written)"
            )
        file = ExperienceFile.open(path, layout.rig)
        return cls(file, layout, stats={"file": str(path), "earlier_moves": len(file)})

    def prepare(self, model: Any, config: OptimizeConfig, loop: LoopConfig | None = None) -> Any:
        """`model` fine-tuned on the file's moves (the model itself when they give no sample)."""
        earlier = self.file.experience(config.seed)
        self.stats.update(earlier_samples=len(earlier), fine_tune_steps=0, fine_tune_loss=None)
        if not len(earlier):
            return model
        loop = loop or LoopConfig()
        tuned, loss = learned_from(model, earlier, loop, config.seed, config.device)
        self.stats.update(fine_tune_steps=loop.steps_for(len(earlier)), fine_tune_loss=loss)
        return tuned

    def recorder(self, inner: ExecutionCallback | None) -> ExecutionCallback:
        """The run's execution callback: keeps every move, then tells `inner`."""

        def on_execution(image: NDArray[np.uint8], move: MoveRecord) -> None:
            self.new.append(ExecutedMove(np.asarray(image).copy(), move, self._task_of(move)))
            if inner is not None:
                inner(image, move)

        return on_execution

    def save(self, config: OptimizeConfig, cancelled: bool) -> None:
        """Append this run's moves to the file (once)."""
        if self.saved:
            return
        self.saved = True
        run = {"layout": self.layout.name, "seed": config.seed, "cancelled": cancelled}
        self.stats["appended"] = self.file.append(self.new, run)

    def _task_of(self, move: MoveRecord) -> str:
        first = next((p for p in move.positions if p is not None), None)
        if first is None or not self.layout.tasks:
            return ""
        return min(self.layout.tasks, key=lambda t: math.dist(t.start, tuple(first))).name
