"""The paper's optimisation phase exactly as written (`--variant paper`), for reproduction.

(b) C_batch^optimize tools drawn from the dataset (or from the collection distribution) with
Algorithm 1 AddNoiseToTool, and random trajectories inside the joint limits; (c) L per candidate;
(d) u by eq. (traj-opt), t by Algorithm 2 OptimizeTool; (e) C_iter times; the answer is the
candidate with minimum L over all iterations and batch members. Iteration 0 scores the initial
values and iteration k the values after k updates, so C_iter updates score C_iter + 1 batches.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch
from numpy.typing import NDArray

from toolstudio.config import RigConfig
from toolstudio.model import ToolNet
from toolstudio.noise import add_noise_to_tool
from toolstudio.optimize.evaluation import Evaluation
from toolstudio.optimize.objective import Objective, frozen_eval
from toolstudio.optimize.pixels import optimize_tool
from toolstudio.optimize.problem import (
    OptimizeConfig,
    OptimizeError,
    Problem,
    Solution,
    random_tool_images,
)
from toolstudio.optimize.rows import StopRequested, stop_between_chunks
from toolstudio.optimize.state import Best, IterationCallback, IterationState
from toolstudio.optimize.trajectory import (
    clip_to_limits,
    limits,
    random_trajectories,
    trajectory_step,
)
from toolstudio.wire import Wire, rasterize


def tool_image_of(tool: NDArray | Wire, rig: RigConfig) -> NDArray[np.uint8]:
    if isinstance(tool, Wire):
        return rasterize(tool, rig)
    img = (np.asarray(tool) > 0).astype(np.uint8)
    size = rig.tool.image_size
    if img.shape != (size, size):
        raise OptimizeError(f"tool image must be {size}×{size}, got {img.shape}")
    return img


def run_paper(
    model: ToolNet,
    problem: Problem,
    cfg: OptimizeConfig,
    tool: NDArray | Wire | None,
    trajectory: NDArray | None,
    init_tools: NDArray | None,
    callback: IterationCallback | None,
    should_stop: Callable[[], bool] | None = None,
) -> Solution:
    """(b) the initial values, then (c)–(e) `cfg.iters` times; the best candidate of them all."""
    rng = np.random.default_rng(cfg.seed)
    dev = torch.device(cfg.device)
    obj = Objective(model, problem.images, dev, bf16=cfg.use_bf16(cfg.batch_size * problem.n_tasks))
    t_np, u_np = _initial_values(rng, problem, cfg, tool, trajectory, init_tools)
    t = torch.as_tensor(t_np, dtype=torch.float32, device=dev)
    u = torch.as_tensor(u_np, dtype=torch.float32, device=dev)
    with frozen_eval(model):
        found = _iterate(obj, problem, cfg, t, u, callback, should_stop)
    best, history = found.best, found.history
    assert best is not None
    return Solution(
        tool=best.tool,
        u=best.u,
        loss=best.loss,
        task_losses=found.best_task_losses,
        predictions=best.prediction,
        iteration=best.iteration,
        index=best.index,
        wire=tool if isinstance(tool, Wire) else None,
        cancelled=found.cancelled,
        history=history,
        stats={
            "evaluations": int(cfg.batch_size * len(history["best"])),
            "iterations_run": len(history["best"]) - 1,
        },
    )


def _initial_values(
    rng: np.random.Generator,
    problem: Problem,
    cfg: OptimizeConfig,
    tool: NDArray | Wire | None,
    trajectory: NDArray | None,
    init_tools: NDArray | None,
) -> tuple[NDArray, NDArray]:
    """(b): noisy tools (from `init_tools` or the collection's distribution) and random
    trajectories, or the given tool / trajectory repeated over the batch."""
    rig, b, n_tasks = problem.rig, cfg.batch_size, problem.n_tasks
    if cfg.mode in ("tool", "both"):
        if init_tools is not None and len(init_tools) > 0:
            base = np.asarray(init_tools)[rng.integers(len(init_tools), size=b)]
        else:
            base = random_tool_images(rng, rig, b)
        t_np = add_noise_to_tool(base, rng, cfg.c_add_noise, cfg.c_del_noise)
    else:
        assert tool is not None
        t_np = np.repeat(tool_image_of(tool, rig)[None], b, axis=0)
    if cfg.mode in ("trajectory", "both"):
        u_np = random_trajectories(rng, rig, (b, n_tasks))
    else:
        assert trajectory is not None
        u_np = np.broadcast_to(trajectory, (b, n_tasks, trajectory.shape[-1])).copy()
    return t_np, u_np


@dataclass
class _Found:
    """The best candidate over the iterations so far, and the loss curve."""

    n_tasks: int
    best: Best | None = None
    best_task_losses: NDArray[np.float64] = field(init=False)
    history: dict[str, list[float]] = field(default_factory=lambda: {"best": [], "mean": []})
    cancelled: bool = False

    def __post_init__(self) -> None:
        self.best_task_losses = np.zeros(self.n_tasks)

    def keep(
        self, ev: Evaluation, it: int, t: torch.Tensor, u: torch.Tensor, rig: RigConfig
    ) -> NDArray[np.float64]:
        """(e): the iteration's best if it beats every earlier one; L of each candidate."""
        task_l, pred = ev.task_losses, ev.predictions
        loss = task_l.sum(dim=1)  # multi-task: L summed over tasks
        l_np = loss.detach().cpu().numpy().astype(np.float64)
        k = int(np.argmin(l_np))
        if self.best is None or l_np[k] < self.best.loss:
            self.best = Best(
                float(l_np[k]),
                it,
                k,
                (t[k] > 0.5).to(torch.uint8).cpu().numpy(),
                clip_to_limits(rig, u[k].detach().cpu().numpy()),
                pred[k].detach().cpu().numpy(),
            )
            self.best_task_losses = task_l[k].detach().cpu().numpy().astype(np.float64)
        self.history["best"].append(self.best.loss)
        self.history["mean"].append(float(l_np.mean()))
        return l_np


def _iterate(
    obj: Objective,
    problem: Problem,
    cfg: OptimizeConfig,
    t: torch.Tensor,
    u: torch.Tensor,
    callback: IterationCallback | None,
    should_stop: Callable[[], bool] | None,
) -> _Found:
    """(c) L of every candidate, (d) the updates of u (eq. traj-opt) and t (Algorithm 2)."""
    rig = problem.rig
    opt_t, opt_u = cfg.mode in ("tool", "both"), cfg.mode in ("trajectory", "both")
    u_min, u_max = limits(rig, t.device)
    found = _Found(problem.n_tasks)
    z_fixed = None
    if not opt_t:
        with torch.no_grad():
            z_fixed = obj.encode_tools(t[:1])
    # Algorithm 2 per candidate, run on each chunk of candidates as soon as its gradient is
    # known (one worker thread per chunk: no nested thread pool)
    step_t = functools.partial(
        optimize_tool, c_add=cfg.c_add, c_del=cfg.c_del, c_scale=cfg.c_scale, c_grad=cfg.c_grad,
        workers=1,
    )  # fmt: skip
    for it in range(cfg.iters + 1):
        update = it < cfg.iters
        # (c) L of every candidate and, unless this is the last scoring, (d) its gradients
        # (they do not mix: eval mode) and the new tools, in one pass on the frozen network
        try:  # a stop between chunks discards this iteration (never the initial scoring)
            with stop_between_chunks(should_stop if it > 0 else None):
                ev = obj.evaluate(
                    u,
                    t=t if z_fixed is None else None,
                    z_t=z_fixed,
                    grad_t=opt_t and update,
                    grad_u=opt_u and update,
                    tool_update=step_t if opt_t and update else None,
                )
        except StopRequested:
            found.cancelled = True
            break
        l_np = found.keep(ev, it, t, u, rig)
        if callback is not None and callback(_state(it, cfg, problem, t, u, l_np, ev, found)):
            found.cancelled = True
            break
        if not update:
            break
        if opt_u:
            assert ev.grad_u is not None
            u = trajectory_step(u, ev.grad_u, u_min, u_max, cfg.gamma)
        if opt_t:
            assert ev.new_t is not None
            t = ev.new_t
    return found


def _state(
    it: int,
    cfg: OptimizeConfig,
    problem: Problem,
    t: torch.Tensor,
    u: torch.Tensor,
    l_np: NDArray,
    ev: Evaluation,
    found: _Found,
) -> IterationState:
    assert found.best is not None
    return IterationState(
        iteration=it,
        iterations=cfg.iters,
        tools=(t.detach() > 0.5).to(torch.uint8).cpu().numpy(),
        u=clip_to_limits(problem.rig, u.detach().cpu().numpy()),
        losses=l_np,
        predictions=ev.predictions.detach().cpu().numpy(),
        best=found.best,
        task_names=problem.images.names,
    )
