"""toolstudio's optimiser (`--variant toolstudio`, the default): wires, not pixels.

Why not the paper's pixel updates: on this rig they fragment the tool into scattered pixels the
model was trained (with 30 + 30 pixel noise) to ignore, and the optimised tools lose to random
ones once executed. So the candidates are wires within the rig's rules, changed by mutation
(`chain.py`): the model only ever sees rasters of real wires and the answer needs no tracing.
Every wire carries model-refined trajectories per task from contact-aware, feasible starts
(`geometry_checks.py`); a prediction that loses the object pays for it (`keep_object`); and a
final check executes the best distinct candidates in the simulator (`check.py`), every trial
counted, since on a real rig each is a real push and a data point for the closed loop. Each idea
answers one failure; what each does to executed success (`benchmarks/optimize_executed.py`):
docs/optimizer.md. Multi-task: one wire per candidate, each task picks its best start; the wire's
score is the sum.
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
from toolstudio.optimize.final_pick import FINALIST_TRIALS as FINALIST_TRIALS  # re-exported
from toolstudio.optimize.final_pick import VERIFY_TRIALS as VERIFY_TRIALS  # re-exported
from toolstudio.optimize.final_pick import final_pick
from toolstudio.optimize.geometry_checks import ToolShape, penalties, penalty_groups
from toolstudio.optimize.hotpath import collector_paused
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
from toolstudio.optimize.wire_geometry import rasterize
from toolstudio.wire import Wire

INIT_DRAWS = 48  # random trajectories screened per wire and task for the contact-aware start
PENALTY_CHUNK = 64  # members screened per geometry pass (a stop is heard between passes)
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
    pool: Any = None,
) -> Solution:
    """The search (`_Search`): a first population, `cfg.iters` generations scored through the
    model, then the final pick among the archive's best (executed in the simulator; its trials
    spread over `pool`, a `TrialPool`, where given: the same trials and moves heard)."""
    search = _Search.open(model, problem, cfg, trajectory)
    population = search.first_population(tool, list(seeds or [])[: search.pop_size])
    found = search.iterate(population, callback, should_stop)
    return _solution(problem, cfg, found, on_execution, pool)


@dataclass
class _Found:
    """What the iterations found: the best record per wire, the loss curve, the counts."""

    archive: dict[int, Record] = dataclasses.field(default_factory=dict)
    history: dict[str, list[float]] = dataclasses.field(
        default_factory=lambda: {"best": [], "mean": []}
    )
    stats: dict[str, Any] = dataclasses.field(
        default_factory=lambda: {"infeasible_starts": 0, "no_contact": 0, "rows_scored": 0}
    )
    cancelled: bool = False


@dataclass
class _Scored:
    """One iteration's rows, `starts` per wire: refined (mode trajectory/both), scored per task."""

    u: NDArray[np.float64]  # (p·starts, T, 2n), clipped to the joint limits
    pred: NDArray[np.float32]  # (p·starts, T, H, W)
    task_l: NDArray[np.float64]  # (p·starts, T): L per task, as reported
    pen: NDArray[np.float64]  # (p·starts, T): penalties and lost object, scored beside L
    n_infeasible: int
    n_no_contact: int


@dataclass
class _PerWire:
    """Each wire's best start per task, and the wire's score (the sum over its tasks)."""

    score_rows: NDArray[np.float64]  # (p, starts, T)
    scores: NDArray[np.float64]  # (p,)
    u: NDArray[np.float64]  # (p, T, 2n)
    pred: NDArray[np.float32]  # (p, T, H, W)
    task_l: NDArray[np.float64]  # (p, T)

    @classmethod
    def pick(cls, scored: _Scored, p: int, starts: int, n_tasks: int) -> _PerWire:
        score_rows = (scored.task_l + scored.pen).reshape(p, starts, n_tasks)
        pick = score_rows.argmin(axis=1)  # best start per wire and task (p, T)
        idx = np.arange(p)[:, None] * starts + pick
        task_idx = np.arange(n_tasks)[None, :]
        scores = np.take_along_axis(score_rows, pick[:, None, :], axis=1)[:, 0].sum(axis=1)
        return cls(
            score_rows,
            scores,
            scored.u[idx, task_idx],
            scored.pred[idx, task_idx],
            scored.task_l[idx, task_idx],
        )


@dataclass
class _Search:
    """One run's fixed parts: what is optimised, with how many starts, the objective, the RNG."""

    model: ToolNet
    problem: Problem
    cfg: OptimizeConfig
    rng: np.random.Generator
    opt_tool: bool
    opt_u: bool
    starts: int
    pop_size: int
    obj: Objective
    u_min: torch.Tensor
    u_max: torch.Tensor
    moves: list[bool]
    fixed_u: NDArray | None
    # mode 'trajectory' with a given move (the evaluation's re-optimisation of a fabricated
    # wire): that move, already checked with the optimised wire, is checked again as it came
    given: NDArray | None

    @classmethod
    def open(
        cls, model: ToolNet, problem: Problem, cfg: OptimizeConfig, trajectory: NDArray | None
    ) -> _Search:
        rng = np.random.default_rng(cfg.seed)
        opt_tool, opt_u = cfg.mode in ("tool", "both"), cfg.mode in ("trajectory", "both")
        starts = cfg.starts if opt_u else 1
        pop_size = cfg.population_size  # trajectory mode: `population`, not the batch
        dev = torch.device(cfg.device)
        bf16 = cfg.use_bf16(pop_size * starts * problem.n_tasks)
        obj = Objective(model, problem.images, dev, bf16=bf16)
        u_min, u_max = limits(problem.rig, dev)
        fixed_u = None if trajectory is None else np.asarray(trajectory, dtype=float)
        given = fixed_u if not opt_tool and opt_u else None
        return cls(
            model, problem, cfg, rng, opt_tool, opt_u, starts, pop_size, obj, u_min, u_max,
            _moves(problem), fixed_u, given,
        )  # fmt: skip

    @property
    def dev(self) -> torch.device:
        return self.u_min.device

    def new_member(self, chain: Chain, u: NDArray | None = None) -> Member:
        if self.fixed_u is not None:
            u = self.fixed_u[None].repeat(self.starts, axis=0)
        return _member(self.rng, self.problem, self.cfg, chain, u)

    def seeded_u(self, shape: ToolShape, u: NDArray) -> NDArray:
        out = _init_u(self.rng, self.problem, shape, self.starts, self.cfg)
        out[0] = u  # the checked move is the first start; the others are drawn as usual
        return out

    def first_population(self, tool: NDArray | Wire | None, seeds: list[Checked]) -> list[Member]:
        """Wires seeded by earlier checked ones, then random (modes tool, both); or the given
        tool with drawn starts (mode trajectory), seeded moves first."""
        if self.opt_tool:
            population = []
            for c in seeds:
                if c.chain is not None:
                    m = self.new_member(c.chain)
                    if self.fixed_u is None:
                        m.u = self.seeded_u(m.shape, c.u)
                    population.append(m)
            rig = self.problem.rig
            fresh = self.pop_size - len(population)
            return population + [self.new_member(random_chain(self.rng, rig)) for _ in range(fresh)]
        first = _fixed_member(self.rng, self.problem, self.cfg, tool, self.starts, self.fixed_u)
        population = [first]
        population += [
            Member(
                first.chain,
                first.wire,
                first.image,
                first.shape,
                _init_u(self.rng, self.problem, first.shape, self.starts, self.cfg),
            )
            for _ in range(self.pop_size - 1)
        ]
        for m, c in zip(population[1:], seeds, strict=False):
            m.u = self.seeded_u(m.shape, c.u)
        return population

    def iterate(
        self,
        population: list[Member],
        callback: IterationCallback | None,
        should_stop: Callable[[], bool] | None,
    ) -> _Found:
        """Score the population `cfg.iters` + 1 times, breeding the next between (modes tool,
        both); a stop or the callback's True ends it, marked cancelled."""
        found, best = _Found(), None
        with frozen_eval(self.model), collector_paused():
            for it in range(self.cfg.iters + 1):
                try:  # a stop between chunks discards this iteration (never the initial scoring)
                    with stop_between_chunks(should_stop if it > 0 else None):
                        scored = self.score(population, refine=self.opt_u and it > 0)
                except StopRequested:
                    found.cancelled = True
                    break
                per_wire = self._keep(found, population, scored, it)
                top = min(found.archive.values(), key=lambda r: r.score)
                if best is None or top.score < best.loss:
                    best = Best(
                        top.score, top.iteration, top.index, top.member.image, top.u, top.prediction
                    )
                found.history["best"].append(best.loss)
                found.history["mean"].append(float(per_wire.scores.mean()))
                state = self._state(it, population, per_wire, best, found)
                if callback is not None and callback(state):
                    found.cancelled = True
                    break
                if it == self.cfg.iters:
                    break
                if self.opt_tool:
                    population = _next_generation(
                        self.rng, population, per_wire.scores, self.cfg, self.new_member
                    )
        found.stats["iterations_run"] = len(found.history["best"]) - 1
        return found

    def score(self, population: list[Member], refine: bool) -> _Scored:
        """Every member's starts through the model (refined by `cfg.traj_steps` trajectory
        steps first if `refine`); the penalties of their starts. Sets each member's `u`."""
        dev, obj, cfg = self.dev, self.obj, self.cfg
        images = np.stack([m.image for m in population])
        tools = torch.as_tensor(images, dtype=torch.float32, device=dev)
        with torch.no_grad():
            z_t = obj.encode_tools(tools).repeat_interleave(self.starts, dim=0)
        u = torch.as_tensor(
            np.concatenate([m.u for m in population]), dtype=torch.float32, device=dev
        )  # (p·starts, T, 2n)
        if refine:
            u = self._refine(z_t, u)
        with torch.no_grad():
            pred = obj.predict(z_t, u)
            task_l = obj.task_losses(pred).double().cpu().numpy()  # (p·starts, T)
            lost = (cfg.keep_object * obj.lost_object(pred)).double().cpu().numpy()
        u_np = clip_to_limits(self.problem.rig, u.detach().cpu().numpy())
        pen, n_infeasible, n_no_contact = self._penalties(population, u_np, lost)
        return _Scored(u_np, pred.cpu().numpy(), task_l, pen, n_infeasible, n_no_contact)

    def _refine(self, z_t: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """The paper's trajectory update through Tool-Net, with the lost-object term: its
        gradient by hand on the frozen network, like the paper variant's (`Objective.evaluate`)."""
        obj, cfg = self.obj, self.cfg
        for _ in range(cfg.traj_steps):
            g = obj.evaluate(u, z_t=z_t, grad_u=True, keep_object=cfg.keep_object).grad_u
            assert g is not None  # asked for
            u = trajectory_step(u.detach(), g, self.u_min, self.u_max, cfg.gamma)
        return u

    def _penalties(
        self, population: list[Member], u_np: NDArray, lost: NDArray
    ) -> tuple[NDArray, int, int]:
        """The lost-object term plus each start's penalties (infeasible start, no contact),
        screened `PENALTY_CHUNK` members (all their tasks) per geometry pass."""
        starts, cfg, tasks = self.starts, self.cfg, self.problem.tasks
        n_tasks = len(tasks)
        xy = np.array([np.asarray(t.start, dtype=float) for t in tasks])
        pen = lost.copy()  # scored like the penalties below, not part of the reported L
        n_infeasible = n_no_contact = 0
        for i, m in enumerate(population):
            m.u = u_np[i * starts : (i + 1) * starts]
        for lo in range(0, len(population), PENALTY_CHUNK):
            check_stop()  # a long pass at a large batch: a stop is heard between chunks
            chunk = population[lo : lo + PENALTY_CHUNK]
            rows = slice(lo * starts, (lo + len(chunk)) * starts)
            # groups (member, task), each with the member's starts for that task
            u = u_np[rows].reshape(len(chunk), starts, n_tasks, -1).transpose(0, 2, 1, 3)
            pk, inf, noc = penalty_groups(
                [m.shape for m in chunk for _ in tasks],
                u.reshape(len(chunk) * n_tasks, starts, -1),
                np.tile(xy, (len(chunk), 1)),
                np.tile(self.moves, len(chunk)),
                cfg.start_margin,
                cfg.penalty,
            )
            pen[rows] += (
                pk.reshape(len(chunk), n_tasks, starts).transpose(0, 2, 1).reshape(-1, n_tasks)
            )
            n_infeasible += int(inf.sum())
            n_no_contact += int(noc.sum())
        return pen, n_infeasible, n_no_contact

    def _keep(self, found: _Found, population: list[Member], scored: _Scored, it: int) -> _PerWire:
        """Count the iteration's rows; keep each wire's best record in the archive."""
        found.stats["infeasible_starts"] += scored.n_infeasible
        found.stats["no_contact"] += scored.n_no_contact
        found.stats["rows_scored"] += scored.task_l.size
        per_wire = _PerWire.pick(scored, len(population), self.starts, self.problem.n_tasks)
        if it == 0 and self.given is not None:  # the given trajectory as it came, unrefined
            tl = scored.task_l[0]
            score = float(per_wire.score_rows[0, 0].sum())
            found.archive[GIVEN] = Record(
                population[0], scored.u[0].copy(), float(tl.sum()), tl.copy(), score,
                scored.pred[0], 0, 0,
            )  # fmt: skip
        for i, m in enumerate(population):
            key = id(m) if m.chain is None else hash(m.chain)
            rec = found.archive.get(key)
            if rec is None or per_wire.scores[i] < rec.score:
                tl = per_wire.task_l[i]
                found.archive[key] = Record(
                    m, per_wire.u[i], float(tl.sum()), tl, float(per_wire.scores[i]),
                    per_wire.pred[i], it, i,
                )  # fmt: skip
        return per_wire

    def _state(
        self, it: int, population: list[Member], per_wire: _PerWire, best: Best, found: _Found
    ) -> IterationState:
        return IterationState(
            iteration=it,
            iterations=self.cfg.iters,
            tools=np.stack([m.image for m in population]),
            u=per_wire.u,
            losses=per_wire.scores,
            predictions=per_wire.pred,
            best=best,
            task_names=self.problem.images.names,
            archive=found.archive,
        )


def provisional(
    problem: Problem, cfg: OptimizeConfig, archive: dict[int, Record], pool: Any = None
) -> Solution:
    """The answer the round would give were it to end now: the final pick (its check, on the
    same trials as the round's own, spread over `pool`) among `archive` (an iteration's
    `IterationState.archive`, copied). Nothing hears its executions: no one learns from them."""
    return _solution(problem, cfg, _Found(dict(archive)), None, pool)


def _solution(
    problem: Problem,
    cfg: OptimizeConfig,
    found: _Found,
    on_execution: ExecutionCallback | None,
    pool: Any = None,
) -> Solution:
    """The final pick among what was found, with the run's figures."""
    archive, stats = found.archive, found.stats
    # A cancelled run is not checked: the check executes candidates (on a real rig, pushes a
    # person resets), and Cancel means stop now. Its answer is the model's best, marked cancelled.
    pick_cfg = dataclasses.replace(cfg, verify=0) if found.cancelled else cfg
    answer, executed, verified, checked = final_pick(
        problem, archive, pick_cfg, on_execution, pinned=archive.get(GIVEN), pool=pool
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
        cancelled=found.cancelled,
        history=found.history,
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
