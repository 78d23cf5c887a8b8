"""The simulator as an objective for black-box baselines, with every call counted.

The oracle (CMA-ES) and random search score candidates by executing them, which is what makes them
strong and what makes them slow on a real rig: each call here is one trial on the rig. Calls are
counted against a budget so the two searches compare at equal cost, and so the report can set
their cost beside Tool-Net's (whose toolstudio variant also executes a few candidates).

A candidate is one wire and one trajectory per task. Every call uses the same perturbation
(seed `SEARCH_SEED_OFFSET + seed`, trial 0: common random numbers), so the objective is
deterministic for the search; the final evaluation then runs on the evaluation's seeds, which the
search never saw, so a search that over-fits one lucky start pose is caught.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from toolstudio.config import RigConfig
from toolstudio.execute import Perturbation, execute_task
from toolstudio.imaging import chamfer
from toolstudio.layout import Task
from toolstudio.optimize.geometry_checks import ToolShape, penalties
from toolstudio.optimize.trajectory import random_trajectories
from toolstudio.rig.sim import SimRig, render_object_image
from toolstudio.wire import Wire

SEARCH_SEED_OFFSET = 104_729  # the searches' perturbation seed never equals an evaluation seed
START_MARGIN = 0.003  # [m] clearance at θ_start below which a start is not worth a simulator call


class BudgetExhausted(Exception):
    """Raised by `SimObjective.__call__` once the budget of simulator calls is spent."""


def do_nothing_chamfer(rig: RigConfig, task: Task) -> float:
    """d_chamfer(s_start, s_target): the score of leaving the object where it is [px]."""
    return chamfer(render_object_image(rig, task.start), render_object_image(rig, task.target))


@dataclass
class SimObjective:
    """Sum over tasks of the executed d_chamfer of (wire, u) [px], one simulator call per task.

    Candidates whose start pose overlaps the object are scored without a call (`infeasible_cost`
    per task: worse than not moving, so the search leaves them) — the same free geometric screen
    the toolstudio variant applies to its candidates.
    """

    rig: RigConfig
    tasks: tuple[Task, ...]
    budget: int
    seed: int = 0
    perturbation: Perturbation = field(default_factory=Perturbation)
    calls: int = 0
    screened: int = 0
    wall_s: float = 0.0
    # every executed candidate (wire, u, summed d_chamfer): a search's history is data too
    on_call: Callable[[Wire, NDArray[np.float64], float], None] | None = None

    def __post_init__(self) -> None:
        if self.budget < 1:
            raise ValueError(
                f"a search needs a budget of at least 1 simulator call, got {self.budget}"
            )
        self._sim = SimRig(self.rig)
        self.do_nothing = np.array([do_nothing_chamfer(self.rig, t) for t in self.tasks])
        self.infeasible_cost = 1.5 * self.do_nothing

    @property
    def left(self) -> int:
        return self.budget - self.calls

    def __call__(self, wire: Wire, u: NDArray[np.float64]) -> float:
        """Score one candidate; u (T, 2n). Raises BudgetExhausted when no call is left."""
        u = np.atleast_2d(np.asarray(u, dtype=float))
        shape = ToolShape(self.rig, wire=wire)
        n = u.shape[1] // 2
        total = 0.0
        calls_before = self.calls
        for k, task in enumerate(self.tasks):
            _, infeasible, _ = penalties(
                shape, u[k : k + 1], np.asarray(task.start), True, START_MARGIN, 1.0
            )
            if infeasible[0]:
                self.screened += 1
                total += float(self.infeasible_cost[k])
                continue
            if self.calls >= self.budget:
                raise BudgetExhausted
            t0 = time.perf_counter()
            ex = execute_task(
                self.rig,
                wire,
                u[k, :n],
                u[k, n:],
                task,
                trials=1,
                seed=SEARCH_SEED_OFFSET + self.seed,
                perturbation=self.perturbation,
                rig=self._sim,
            )
            self.wall_s += time.perf_counter() - t0
            self.calls += 1
            total += float(ex.chamfers[0])
        if self.on_call is not None and self.calls > calls_before:
            self.on_call(wire, u, total)
        return total


def contact_trajectory(
    rng: np.random.Generator, rig: RigConfig, wire: Wire, task: Task, draws: int = 48
) -> NDArray[np.float64]:
    """A random u whose start clears the object and whose sweep touches it (geometry only, free).

    Falls back to a feasible start, then to any draw: most random moves never touch the object
    (42–85 % on this rig), so screening them first makes any simulator search 2–5× cheaper.
    """
    u = random_trajectories(rng, rig, (draws,))
    pen, infeasible, _ = penalties(
        ToolShape(rig, wire=wire), u, np.asarray(task.start), True, START_MARGIN, 1.0
    )
    for pool in (np.flatnonzero(pen == 0), np.flatnonzero(~infeasible)):
        if len(pool):
            return u[int(rng.choice(pool))]
    return u[0]


@dataclass
class SearchResult:
    """The best candidate a simulator-in-the-loop search found, and what it cost."""

    method: str
    wire: Wire
    u: NDArray[np.float64]  # (T, 2n)
    best: float  # summed executed d_chamfer of the best candidate on the search's seed [px]
    initial: float  # the same for the search's initial guess [px]
    calls: int  # simulator calls spent
    screened: int  # candidates scored by geometry without a call
    wall_s: float
    history: list[float] = field(default_factory=list)  # best-so-far after each call

    def to_json(self) -> dict:
        return {
            "method": self.method,
            "best": self.best,
            "initial": self.initial,
            "calls": self.calls,
            "screened": self.screened,
            "wall_s": self.wall_s,
            "history": [round(v, 3) for v in self.history],
        }
