"""toolstudio's optimiser (`--variant toolstudio`, the default): wires, not pixels.

Why not the paper's pixel updates: on this rig they fragment the tool into scattered pixels the
model was trained (with 30 + 30 pixel noise) to ignore, and the optimised tools lose to random
ones once executed. Each idea below answers one failure; their
executed effect is measured in `benchmarks/optimize_executed.py` (figures in docs/optimizer.md).

- **Candidates are wires** (`chain.py`): straight pieces and bends within the rig's rules, changed
  by mutation (an evolutionary search: elites, mutated children, fresh immigrants). The model
  only ever sees rasters of real wires, so it cannot be fooled by pixel patterns no wire makes,
  and the answer needs no tracing to become a wire.
- **Model-guided trajectories**: every wire carries `starts` trajectories per task, each refined
  by eq. (traj-opt) steps through Tool-Net (the paper's trajectory update, unchanged).
- **Contact-aware, feasible starts** (`checks.py`): initial trajectories are drawn among moves
  whose θ_start clears the object and whose sweep touches it; any candidate whose start overlaps
  the object, or whose move never touches an object that must move, pays `penalty` on L.
- **Objects do not vanish** (`keep_object`, `Objective.lost_object`): a prediction that loses
  the object's mass (flung out of view) pays for it, in the trajectory gradient and the score;
  without it, moves collapsed to full sweeps at the joint limits on radial tasks.
- **A final check** (`check.py`): the `verify` best distinct candidates are executed in the
  simulator (`VERIFY_TRIALS` trials with the usual start / friction perturbations, on seeds an
  evaluation does not use), the `FINALISTS` closest get `FINALIST_TRIALS` more, and the finalist
  one that passes on most tasks, then ends closest, is the answer. Every trial is counted
  (`stats.executions`) — on a real rig these are real trials, and each one is a data point for
  closing the loop. `verify = 0` trusts the model alone.

Multi-task: one wire per candidate, each task picks its best start; the wire's score is the sum.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray

from toolstudio.model import ToolNet
from toolstudio.optimize.chain import Chain, mutate, random_chain
from toolstudio.optimize.check import CheckRun
from toolstudio.optimize.checks import ToolShape, penalties
from toolstudio.optimize.objective import Objective, frozen_eval
from toolstudio.optimize.problem import OptimizeConfig, OptimizeError, Problem, Solution
from toolstudio.optimize.rows import StopRequested, check_stop, stop_between_chunks
from toolstudio.optimize.state import (
    Best,
    Checked,
    ExecutionCallback,
    IterationCallback,
    IterationState,
)
from toolstudio.optimize.trajectory import (
    clip_to_limits,
    limits,
    random_trajectories,
    trajectory_step,
)
from toolstudio.wire import Wire, rasterize

INIT_DRAWS = 48  # random trajectories screened per wire and task for the contact-aware start
VERIFY_TRIALS = 2  # perturbed simulator trials per verified candidate and task
FINALISTS = 2  # best checked candidates that get FINALIST_TRIALS more trials before one answers
FINALIST_TRIALS = 3  # … so the answer is judged on 5 trials, as an evaluation judges a tool
DIVERSE_GAP = 0.1  # [rad] verified candidates differ by at least this in some joint angle
GIVEN = -1  # archive key of a given trajectory as it came (mode 'trajectory')


@dataclass
class Member:
    """One wire of the population with its trajectories (starts, T, 2n)."""

    chain: Chain | None  # None: a fixed tool given as an image
    wire: Wire | None
    image: NDArray[np.uint8]
    shape: ToolShape
    u: NDArray[np.float64]


@dataclass
class Record:
    """The best trajectory per task of one wire, as scored (archive entry)."""

    member: Member
    u: NDArray[np.float64]  # (T, 2n)
    loss: float
    task_losses: NDArray[np.float64]
    score: float
    prediction: NDArray[np.float32]  # (T, H, W)
    iteration: int
    index: int


def _moves(problem: Problem) -> list[bool]:
    return [bool(np.hypot(*np.subtract(t.target, t.start)) > 1e-3) for t in problem.tasks]


def _init_u(
    rng: np.random.Generator, problem: Problem, shape: ToolShape, starts: int, cfg: OptimizeConfig
) -> NDArray[np.float64]:
    """`starts` trajectories per task, preferring feasible starts whose sweep touches the object."""
    rig = problem.rig
    out = np.empty((starts, problem.n_tasks, 2 * rig.arm.n_joints))
    for k, (task, moves) in enumerate(zip(problem.tasks, _moves(problem), strict=True)):
        draws = random_trajectories(rng, rig, (INIT_DRAWS,))
        pen, infeasible, _ = penalties(
            shape, draws, np.asarray(task.start), moves, cfg.start_margin, 1.0
        )
        good = np.flatnonzero(pen == 0)
        ok = good if len(good) else np.flatnonzero(~infeasible)
        pool = ok if len(ok) else np.arange(INIT_DRAWS)
        out[:, k] = draws[rng.choice(pool, size=starts, replace=len(pool) < starts)]
    return out


def _member(rng, problem: Problem, cfg: OptimizeConfig, chain: Chain, u: NDArray | None) -> Member:
    wire = chain.wire(problem.rig)
    shape = ToolShape(problem.rig, wire=wire)
    if u is None:
        u = _init_u(rng, problem, shape, cfg.starts, cfg)
    return Member(chain, wire, rasterize(wire, problem.rig), shape, u.copy())


def run_toolstudio(
    model: ToolNet,
    problem: Problem,
    cfg: OptimizeConfig,
    tool: NDArray | Wire | None,
    trajectory: NDArray | None,
    callback: IterationCallback | None,
    on_execution: ExecutionCallback | None = None,
    seeds: list[Checked] | None = None,
    should_stop: Callable[[], bool] | None = None,
) -> Solution:
    rig = problem.rig
    rng = np.random.default_rng(cfg.seed)
    n_tasks = problem.n_tasks
    opt_tool, opt_u = cfg.mode in ("tool", "both"), cfg.mode in ("trajectory", "both")
    starts = cfg.starts if opt_u else 1
    pop_size = cfg.batch_size if opt_tool else max(1, cfg.batch_size // 4)
    dev = torch.device(cfg.device)
    obj = Objective(model, problem.images, dev, bf16=cfg.use_bf16(pop_size * starts * n_tasks))
    u_min, u_max = limits(rig, dev)
    moves = _moves(problem)
    fixed_u = None if trajectory is None else np.asarray(trajectory, dtype=float)
    # mode 'trajectory' with a given move (the evaluation's re-optimisation of a fabricated
    # wire): that move, already checked with the optimised wire, is checked again as it came
    given = fixed_u if not opt_tool and opt_u else None

    def new_member(chain: Chain, u: NDArray | None = None) -> Member:
        if fixed_u is not None:
            u = fixed_u[None].repeat(starts, axis=0)
        return _member(rng, problem, cfg, chain, u)

    def seeded_u(shape: ToolShape, u: NDArray) -> NDArray:
        out = _init_u(rng, problem, shape, starts, cfg)
        out[0] = u  # the checked move is the first start; the others are drawn as usual
        return out

    seeds = list(seeds or [])[:pop_size]
    if opt_tool:
        population = []
        for c in seeds:
            if c.chain is not None:
                m = new_member(c.chain)
                if fixed_u is None:
                    m.u = seeded_u(m.shape, c.u)
                population.append(m)
        population += [
            new_member(random_chain(rng, rig)) for _ in range(pop_size - len(population))
        ]
    else:
        population = [_fixed_member(rng, problem, cfg, tool, starts, fixed_u)]
        population += [
            Member(
                population[0].chain,
                population[0].wire,
                population[0].image,
                population[0].shape,
                _init_u(rng, problem, population[0].shape, starts, cfg),
            )
            for _ in range(pop_size - 1)
        ]
        for m, c in zip(population[1:], seeds, strict=False):
            m.u = seeded_u(m.shape, c.u)

    archive: dict[int, Record] = {}
    history: dict[str, list[float]] = {"best": [], "mean": []}
    stats: dict[str, Any] = {"infeasible_starts": 0, "no_contact": 0, "rows_scored": 0}
    cancelled = False
    best: Best | None = None
    with frozen_eval(model):
        for it in range(cfg.iters + 1):
            try:  # a stop between chunks discards this iteration (never the initial scoring)
                with stop_between_chunks(should_stop if it > 0 else None):
                    p = len(population)
                    tools = torch.as_tensor(
                        np.stack([m.image for m in population]), dtype=torch.float32, device=dev
                    )
                    with torch.no_grad():
                        z_t = obj.encode_tools(tools).repeat_interleave(starts, dim=0)
                    u = torch.as_tensor(
                        np.concatenate([m.u for m in population]), dtype=torch.float32, device=dev
                    )  # (p·starts, T, 2n)
                    if opt_u and it > 0:
                        for _ in range(cfg.traj_steps):
                            u.requires_grad_(True)
                            pred = obj.predict(z_t, u)
                            loss = (
                                obj.task_losses(pred) + cfg.keep_object * obj.lost_object(pred)
                            ).sum()
                            (g,) = torch.autograd.grad(loss, u)
                            u = trajectory_step(u.detach(), g, u_min, u_max, cfg.gamma)
                    with torch.no_grad():
                        pred = obj.predict(z_t, u)
                        task_l = obj.task_losses(pred).double().cpu().numpy()  # (p·starts, T)
                        lost = (cfg.keep_object * obj.lost_object(pred)).double().cpu().numpy()
                    u_np = clip_to_limits(rig, u.detach().cpu().numpy())
                    n_infeasible = n_no_contact = 0
                    pen = lost.copy()  # scored like the penalties below, not part of the reported L
                    for i, m in enumerate(population):
                        if i % 64 == 0:
                            check_stop()  # a Python loop over the members: long at a large batch
                        m.u = u_np[i * starts : (i + 1) * starts]
                        for k, task in enumerate(problem.tasks):
                            pk, inf, noc = penalties(
                                m.shape,
                                m.u[:, k],
                                np.asarray(task.start),
                                moves[k],
                                cfg.start_margin,
                                cfg.penalty,
                            )
                            pen[i * starts : (i + 1) * starts, k] += pk
                            n_infeasible += int(inf.sum())
                            n_no_contact += int(noc.sum())
            except StopRequested:
                cancelled = True
                break
            stats["infeasible_starts"] += n_infeasible
            stats["no_contact"] += n_no_contact
            stats["rows_scored"] += task_l.size
            score_rows = (task_l + pen).reshape(p, starts, n_tasks)
            pick = score_rows.argmin(axis=1)  # best start per wire and task (p, T)
            idx = np.arange(p)[:, None] * starts + pick
            task_idx = np.arange(n_tasks)[None, :]
            scores = np.take_along_axis(score_rows, pick[:, None, :], axis=1)[:, 0].sum(axis=1)
            best_u = u_np[idx, task_idx]  # (p, T, 2n)
            pred_np = pred.cpu().numpy()
            best_pred = pred_np[idx, task_idx]  # (p, T, H, W)
            best_tl = task_l[idx, task_idx]  # (p, T)
            if it == 0 and given is not None:  # the given trajectory as it came, unrefined
                archive[GIVEN] = Record(
                    population[0],
                    u_np[0].copy(),
                    float(task_l[0].sum()),
                    task_l[0].copy(),
                    float(score_rows[0, 0].sum()),
                    pred_np[0],
                    0,
                    0,
                )
            for i, m in enumerate(population):
                key = id(m) if m.chain is None else hash(m.chain)
                rec = archive.get(key)
                if rec is None or scores[i] < rec.score:
                    archive[key] = Record(
                        m,
                        best_u[i],
                        float(best_tl[i].sum()),
                        best_tl[i],
                        float(scores[i]),
                        best_pred[i],
                        it,
                        i,
                    )
            top = min(archive.values(), key=lambda r: r.score)
            if best is None or top.score < best.loss:
                best = Best(
                    top.score, top.iteration, top.index, top.member.image, top.u, top.prediction
                )
            history["best"].append(best.loss)
            history["mean"].append(float(scores.mean()))
            if callback is not None:
                state = IterationState(
                    iteration=it,
                    iterations=cfg.iters,
                    tools=np.stack([m.image for m in population]),
                    u=best_u,
                    losses=scores,
                    predictions=best_pred,
                    best=best,
                    task_names=problem.images.names,
                )
                if callback(state):
                    cancelled = True
                    break
            if it == cfg.iters:
                break
            if opt_tool:
                population = _next_generation(rng, population, scores, cfg, new_member)
    stats["iterations_run"] = len(history["best"]) - 1
    # A cancelled run is not checked: the check executes candidates (on a real rig, pushes a
    # person resets), and Cancel means stop now. Its answer is the model's best, marked cancelled.
    pick_cfg = dataclasses.replace(cfg, verify=0) if cancelled else cfg
    answer, executed, verified, checked = _final_pick(
        problem, archive, pick_cfg, on_execution, pinned=archive.get(GIVEN)
    )
    stats["executions"] = executed
    if verified is not None:
        stats.update(verified.stats())
    stats["score"] = answer.score
    stats["distinct_wires"] = len(archive) - (GIVEN in archive)  # the given move is no wire
    rows = max(stats["rows_scored"], 1)
    stats["infeasible_fraction"] = stats["infeasible_starts"] / rows
    stats["no_contact_fraction"] = stats["no_contact"] / rows
    return Solution(
        tool=answer.member.image,
        u=answer.u,
        loss=answer.loss,
        task_losses=answer.task_losses,
        predictions=answer.prediction,
        iteration=answer.iteration,
        index=answer.index,
        wire=answer.member.wire,
        cancelled=cancelled,
        history=history,
        stats=stats,
        checked=checked,
    )


def _fixed_member(rng, problem: Problem, cfg: OptimizeConfig, tool, starts, fixed_u) -> Member:
    """The given tool of mode 'trajectory': a wire (checked against the rig) or a tool image."""
    rig = problem.rig
    if isinstance(tool, Wire):
        tool.check_fits(rig)
        wire, image, shape = tool, rasterize(tool, rig), ToolShape(rig, wire=tool)
    elif tool is not None:
        image = (np.asarray(tool) > 0).astype(np.uint8)
        if image.shape != (rig.tool.image_size,) * 2:
            raise OptimizeError(f"tool image must be {rig.tool.image_size}² pixels")
        wire, shape = None, ToolShape(rig, image=image)
    else:
        raise OptimizeError("mode 'trajectory' needs a tool")
    u = _init_u(rng, problem, shape, starts, cfg)
    if fixed_u is not None:  # a given trajectory is the first start; the others are drawn
        u[0] = fixed_u
    return Member(None, wire, image, shape, u)


def _next_generation(rng, population, scores, cfg: OptimizeConfig, new_member) -> list[Member]:
    p = len(population)
    order = np.argsort(scores)
    n_elite = max(1, round(cfg.elite * p))
    n_imm = round(cfg.immigrants * p)
    elites = [population[i] for i in order[:n_elite]]
    out = list(elites)
    while len(out) < p - n_imm:
        parent = elites[int(rng.integers(n_elite))]
        child = mutate(parent.chain, rng, population[0].shape.rig)
        out.append(new_member(child, parent.u))
    while len(out) < p:
        out.append(new_member(random_chain(rng, population[0].shape.rig)))
    return out


def _final_pick(
    problem: Problem,
    archive: dict[int, Record],
    cfg: OptimizeConfig,
    on_execution: ExecutionCallback | None = None,
    pinned: Record | None = None,
):
    """The lowest score, or among the `verify` lowest the one that executes best in the sim.

    `pinned` is checked whatever the model scores it, beside the `verify` − 1 best others: the
    given move of a trajectory re-optimisation did what its check saw with the optimised wire,
    and refining it through the model must not drop it unexecuted for the fabricated wire.

    Every checked candidate gets `VERIFY_TRIALS` trials per task; the `FINALISTS` best of them get
    `FINALIST_TRIALS` more, and the answer is the finalist that passes on most tasks
    (`results.TaskCheck`), then ends closest. Why: two trials let a candidate that succeeds one
    time in three pass for a solution (measured on the hard tier: checks of 2 trials passed, and
    the answers then succeeded on 1 and 2 of 5 judging trials); judging the finalists on as many
    trials as an evaluation does costs `FINALISTS` × `FINALIST_TRIALS` executions per task and
    keeps the closed loop from stopping on a lucky draw.

    Returns (record, executions, the record's check per task or None, every checked candidate
    with its summed executed d_chamfer).
    """
    ranked = sorted(archive.values(), key=lambda r: r.score)
    if cfg.verify <= 0 or ranked[0].member.wire is None:
        return ranked[0], 0, None, []
    if pinned is None:
        ranked = _diverse(ranked, cfg.verify)
    else:
        ranked = [pinned, *_diverse([r for r in ranked if r is not pinned], cfg.verify - 1)]
    run = CheckRun(
        problem, cfg.seed + 7919, on_execution, cfg.perturbation, cfg.world_rig, cfg.world_engine
    )
    trials = [run.trials(rec, VERIFY_TRIALS) for rec in ranked]
    # Finalists by their mean over 2 trials: one trial's pass or miss decides little (the rule's
    # 4 of 5 needs the finalists' 5), while the mean says which candidates are near a solution.
    order = sorted(range(len(ranked)), key=lambda i: trials[i].total)
    for i in order[:FINALISTS]:
        trials[i] = trials[i].extend(run.trials(ranked[i], FINALIST_TRIALS, first=VERIFY_TRIALS))
    best = min(order[:FINALISTS], key=lambda i: trials[i].rank())
    checked = [
        Checked(rec.member.chain, rec.u.copy(), t.total)
        for rec, t in zip(ranked, trials, strict=True)
    ]
    return ranked[best], run.executed, trials[best], checked


def _diverse(ranked: list[Record], k: int, min_gap: float = DIVERSE_GAP) -> list[Record]:
    """The k best records whose trajectories differ by ≥ min_gap rad somewhere (L∞).

    Mutated children inherit their parent's trajectories, so the best few records are often one
    lineage sharing one move: a model error there (e.g. a full sweep it wrongly trusts) would
    fail every check. Checking distinct moves makes the check find the model's mistakes.
    """
    picked: list[Record] = []
    if k <= 0:
        return picked
    for rec in ranked:
        if all(np.max(np.abs(rec.u - p.u)) >= min_gap for p in picked):
            picked.append(rec)
            if len(picked) == k:
                break
    return picked
