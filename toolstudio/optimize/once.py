"""One optimisation run: checks the fixed tool or trajectory, then hands the problem to its
variant (`paper_variant.py` as written, or `toolstudio_variant.py`).
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from toolstudio.model import ToolNet
from toolstudio.optimize.paper_variant import run_paper
from toolstudio.optimize.problem import (
    OptimizeConfig,
    OptimizeError,
    Problem,
    Solution,
    check_trajectory_limits,
)
from toolstudio.optimize.rows import torch_threads
from toolstudio.optimize.state import Checked, ExecutionCallback, IterationCallback
from toolstudio.optimize.toolstudio_variant import run_toolstudio
from toolstudio.optimize.trial_pool import TrialPool
from toolstudio.wire import Wire


def optimize_once(
    model: ToolNet,
    problem: Problem,
    config: OptimizeConfig,
    *,
    tool: NDArray | Wire | None = None,
    trajectory: NDArray | None = None,
    init_tools: NDArray | None = None,
    callback: IterationCallback | None = None,
    on_execution: ExecutionCallback | None = None,
    seeds: list[Checked] | None = None,
    should_stop: Callable[[], bool] | None = None,
    pool: TrialPool | None = None,
) -> Solution:
    """One optimisation run (`optimize` without the closed loop's rounds).

    `seeds` (toolstudio variant): checked candidates of an earlier round to start from.
    `should_stop()` is asked between chunks and iterations after the initial scoring, which
    always completes (it gives the first best). `pool` (toolstudio variant): the check's
    trials spread over its workers (the same chamfers, the same moves heard in the same order).
    """
    if config.mode == "trajectory" and tool is None:
        raise OptimizeError("mode 'trajectory' needs a tool (--tool PNG or WIRE.json)")
    if config.mode == "tool" and trajectory is None:
        raise OptimizeError("mode 'tool' needs a trajectory (--trajectory θ1s,θ2s,θ1e,θ2e)")
    if trajectory is not None:
        trajectory = np.asarray(trajectory, dtype=float)
        width = 2 * problem.rig.arm.n_joints
        if trajectory.size == width:  # one trajectory for every task
            trajectory = np.tile(trajectory.reshape(1, width), (problem.n_tasks, 1))
        if trajectory.shape != (problem.n_tasks, width):
            raise OptimizeError(
                f"trajectory has shape {trajectory.shape}; expected ({problem.n_tasks}, {width})"
            )
        check_trajectory_limits(problem.rig, trajectory)
    t0 = time.perf_counter()
    wires = config.strategy.wires
    rows = config.batch_size * problem.n_tasks * (config.starts if wires else 1)
    with torch_threads(config.cpu_threads(rows)):
        if wires:
            sol = run_toolstudio(
                model, problem, config, tool, trajectory, callback, on_execution, seeds,
                should_stop, pool,
            )  # fmt: skip
        else:
            sol = run_paper(
                model, problem, config, tool, trajectory, init_tools, callback, should_stop
            )
    sol.stats["wall_s"] = time.perf_counter() - t0
    return sol
