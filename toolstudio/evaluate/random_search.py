"""Random search with the simulator in the loop: the oracle's budget, spent on random draws.

Each candidate is a random wire from the project's tool families (`optimize.chain.random_chain`,
the distribution the data came from) with a contact-aware random trajectory per task
(`contact_trajectory`, free geometry); each costs one simulator call per task. The best one on
the search's own seed is the answer. If CMA-ES does no better than this at the same budget, the
oracle's "search" is luck; if Tool-Net does no better, the model adds nothing over trying tools.
"""

from __future__ import annotations

import time

import numpy as np

from toolstudio.config import RigConfig
from toolstudio.evaluate.sim_objective import (
    BudgetExhausted,
    SearchResult,
    SimObjective,
    contact_trajectory,
)
from toolstudio.execute import Perturbation
from toolstudio.layout import Task
from toolstudio.optimize.chain import random_chain


def run_random_search(
    rig: RigConfig,
    tasks: tuple[Task, ...],
    budget: int,
    seed: int = 0,
    perturbation: Perturbation | None = None,
) -> SearchResult:
    """Random (wire, u) pairs until `budget` simulator calls are spent; the best one wins."""
    t0 = time.perf_counter()
    rng = np.random.default_rng([seed, 0x5EA7C])
    obj = SimObjective(rig, tuple(tasks), budget, seed, perturbation or Perturbation())
    history: list[float] = []
    best_value, best = np.inf, None
    initial = None
    try:
        for _ in range(20 * budget):
            if obj.left <= 0:
                break
            wire = random_chain(rng, rig).wire(rig, "random-search")
            u = np.stack([contact_trajectory(rng, rig, wire, t) for t in tasks])
            before = obj.calls
            value = obj(wire, u)
            if initial is None:
                initial = value
            if value < best_value:
                best_value, best = value, (wire, u)
            history.extend([best_value] * (obj.calls - before))
    except BudgetExhausted:
        pass
    if best is None:
        raise ValueError("random search spent no simulator call: is the budget at least 1?")
    return SearchResult(
        method="random-search",
        wire=best[0],
        u=best[1],
        best=float(best_value),
        initial=float(initial if initial is not None else best_value),
        calls=obj.calls,
        screened=obj.screened,
        wall_s=time.perf_counter() - t0,
        history=history,
    )
