"""What the optimiser hands to its per-iteration callback (studio, Rerun recording, tests).

The callback receives the whole batch so a viewer can show candidates, not only the best; the
arrays are the optimiser's own (no copies are made for a callback nobody registered), so a
callback that keeps them must copy.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from enum import StrEnum
from typing import Any

import numpy as np
from numpy.typing import NDArray

from toolstudio.rig.base import MoveRecord


@dataclass
class Best:
    """The candidate with the lowest L seen so far (over all iterations and batch members)."""

    loss: float
    iteration: int
    index: int  # batch member
    tool: NDArray[np.uint8]  # (64, 64)
    u: NDArray[np.float64]  # (n_tasks, 2n): θ_start then θ_end per task [rad]
    prediction: NDArray[np.float32]  # (n_tasks, 64, 64) predicted task images


@dataclass
class IterationState:
    iteration: int  # 0 = the initial values, then 1..C_iter
    iterations: int  # C_iter of this run
    tools: NDArray[np.uint8]  # (B, 64, 64) candidate tool images
    u: NDArray[np.float64]  # (B, n_tasks, 2n) candidate trajectories [rad]
    losses: NDArray[np.float64]  # (B,) L summed over tasks (plus any penalty of the variant)
    predictions: NDArray[np.float32]  # (B, n_tasks, 64, 64)
    best: Best
    task_names: tuple[str, ...] = ()
    round: int = 0  # closed loop: which optimise + check round (iterations number on across)
    # toolstudio variant: each wire's best record so far (the optimiser's own dict, copy it to
    # keep it): what an early check picks from (`toolstudio_variant.provisional`)
    archive: Any = None


@dataclass
class Checked:
    """A candidate the toolstudio variant's check executed, and how close it ended (summed).

    The closed loop starts its next round from the best of these: near misses are worth
    mutating, and the fine-tuned model now knows what they really do.
    """

    chain: Any  # optimize.chain.Chain, or None for a fixed tool
    u: NDArray[np.float64]  # (T, 2n)
    chamfer: float  # executed d_chamfer summed over tasks [px]


# Returning True from the callback asks the optimiser to stop after this iteration.
IterationCallback = Callable[[IterationState], bool | None]
# (tool image, the executed move with θ and s at every frame): see `optimize(on_execution=...)`
ExecutionCallback = Callable[[NDArray[np.uint8], MoveRecord], None]


class PhaseName(StrEnum):
    """The work a run does outside its iterations (a closed set: each watcher words each one;
    while it optimises there is no phase)."""

    CHECKING = "checking"  # the check's executions of the top candidates
    FINE_TUNING = "fine-tuning"  # the closed loop's fine-tuning steps
    CONFIRMING = "confirming"  # the made wire's confirmation trials


@dataclass(frozen=True)
class Phase:
    """Work a run does outside its iterations, so whoever watches can say how far it is: the
    check's executions, the closed loop's fine-tuning steps (on `samples` experience samples),
    the confirmation's trials; `done` of `total` so far."""

    name: PhaseName
    round: int
    done: int
    total: int
    samples: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "name", PhaseName(self.name))  # an unknown name: ValueError


@dataclass(frozen=True)
class RoundChecked:
    """A closed-loop round has been checked: `best` (a `Solution`) is the best checked answer
    of the rounds so far; `last` says no round follows (the loop ends with `best`)."""

    round: int
    best: Any
    last: bool


# What the closed loop tells between its rounds' iterations (`closed_loop(progress=...)`).
LoopEvent = Phase | RoundChecked
LoopCallback = Callable[[LoopEvent], None]
