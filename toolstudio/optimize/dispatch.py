"""The optimisation phase's one entry point, `optimize(model, problem, config, ...)`: the CLI,
the studio, benchmarks and tests call it. Modes: "tool" (u fixed), "trajectory" (t fixed),
"both". Variants:

- "paper": the paper's optimisation phase exactly as written (`paper_variant.py`);
- "toolstudio" (the default): candidates are manufacturable wires searched by mutation, with
  model-guided trajectories, feasible starts and a final check (`toolstudio_variant.py`), and,
  with `rounds` > 1, the closed loop around it (`closed_loop.py`).

A multi-task layout shares one tool over all tasks, with one trajectory per task, and L summed.
The per-iteration callback (`toolstudio.optimize.state`) sees the whole batch and may cancel.
"""

from __future__ import annotations

from collections.abc import Callable

from numpy.typing import NDArray

from toolstudio.model import ToolNet
from toolstudio.optimize.closed_loop import closed_loop
from toolstudio.optimize.once import optimize_once
from toolstudio.optimize.problem import OptimizeConfig, Problem, Solution
from toolstudio.optimize.state import ExecutionCallback, IterationCallback, LoopCallback
from toolstudio.optimize.trial_pool import TrialPool
from toolstudio.wire import Wire


def optimize(
    model: ToolNet,
    problem: Problem,
    config: OptimizeConfig,
    *,
    tool: NDArray | Wire | None = None,
    trajectory: NDArray | None = None,
    init_tools: NDArray | None = None,
    callback: IterationCallback | None = None,
    on_execution: ExecutionCallback | None = None,
    log: Callable[[str], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
    progress: LoopCallback | None = None,
    pool: TrialPool | None = None,
) -> Solution:
    """Run the optimisation phase; `tool` for mode trajectory, `trajectory` (T, 2n) for mode tool.

    `init_tools` (N, H, W): tool images to draw the initial batch from (the paper draws them from
    the dataset); None draws random tools from the collection distribution. In mode trajectory
    a `trajectory` is an initial guess (toolstudio: one of the starts; the paper variant draws
    its initial values at random, as written, and ignores it), not a constraint.

    The toolstudio variant with `config.rounds` > 1 closes the loop (`closed_loop.py`): when its
    simulator check of the answer fails, it fine-tunes a copy of the model on what the checked
    candidates really did and optimises again; `Solution.model` is then that copy, and
    `stats["loop"]` says how many rounds and executions it took. `log` hears one line per round.
    `on_execution(tool_image, move)` receives every move the check executes. `should_stop()`
    (e.g. the studio's Cancel) is asked between chunks of candidates, between iterations and
    between rounds: the iteration in progress is discarded and the best so far is the answer.
    `progress` hears the closed loop's rounds and fine-tuning (`closed_loop`; nothing otherwise).
    `pool` (toolstudio variant; the studio's `TrialPool`): each check's trials spread over its
    workers, with the same chamfers and the same moves heard in the same order.
    """
    if config.strategy.closed_loop and config.rounds > 1 and config.verify > 0:
        return closed_loop(
            model,
            problem,
            config,
            log=log,
            should_stop=should_stop,
            tool=tool,
            trajectory=trajectory,
            callback=callback,
            on_execution=on_execution,
            progress=progress,
            pool=pool,
        ).solution
    return optimize_once(
        model,
        problem,
        config,
        init_tools=init_tools,
        tool=tool,
        trajectory=trajectory,
        callback=callback,
        on_execution=on_execution,
        should_stop=should_stop,
        pool=pool,
    )
