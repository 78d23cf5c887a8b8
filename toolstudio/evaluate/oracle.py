"""The oracle baseline: CMA-ES with the simulator in the loop, over a bendable wire + trajectory.

Why an oracle: Tool-Net's claim is that a learned model finds a good tool without trying tools on
the rig. The fair question is how close it gets to a search that *does* try them, and at what cost.
CMA-ES (the `cma` package) is the standard black-box optimiser for a dozen continuous parameters.

The wire is `PIECES` = 3 straight pieces (a heading, two signed bends, three lengths, all in
[-1, 1] for CMA's box bounds; `decode`), which covers the families the data were drawn from, and
every decoded wire goes through the rig's bending rules, so what the oracle finds is bendable by
construction. The initial guess is scored first, so the answer is never worse than it; random
points seed the search because wherever the tool misses the object the objective is flat and
CMA-ES alone stalls there; CMA-ES then restarts from the best point when it stagnates. The budget
counts simulator calls; a candidate out of the tool frame costs none. docs/evaluation.md.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import cma
import numpy as np
from numpy.typing import NDArray

from toolstudio.config import RigConfig
from toolstudio.evaluate.sim_objective import (
    BudgetExhausted,
    SearchResult,
    SimObjective,
    contact_trajectory,
)
from toolstudio.execute import Perturbation
from toolstudio.layout import Task
from toolstudio.optimize.chain import Chain, fits, repair
from toolstudio.wire import Wire

PIECES = 3
HEADING_RANGE = 0.8  # [rad] the first piece within ±46° of straight ahead
DEFAULT_BUDGET = 400  # simulator calls per task (≈ 5 s on the 2-core machine)
OUT_OF_FRAME = 2.0  # × do-nothing: a wire that leaves the tool frame is worse than infeasible


@dataclass(frozen=True)
class OracleConfig:
    budget: int = DEFAULT_BUDGET  # simulator calls in all
    sigma0: float = 0.25  # CMA's initial step, in the [-1, 1] box
    popsize: int | None = None  # None: CMA's default 4 + 3 ln(dim)
    seed_fraction: float = 0.2  # of the budget spent on random seeding points first
    patience: int = 6  # generations without improvement before CMA restarts from the best
    seed: int = 0


def _cma_options(config: OracleConfig, rng: np.random.Generator) -> dict:
    opts = {
        "bounds": [-1.0, 1.0],
        "seed": int(rng.integers(1, 2**31 - 1)),  # cma reads 0 as "seed from the clock"
        "verbose": -9,
    }
    if config.popsize:
        opts["popsize"] = config.popsize
    return opts


def _n_wire() -> int:
    return 1 + (PIECES - 1) + PIECES


def decode(x: NDArray, rig: RigConfig, n_tasks: int) -> tuple[Chain, NDArray[np.float64]]:
    """Parameters in [-1, 1] → a rule-abiding chain and u (T, 2n)."""
    x = np.clip(np.asarray(x, dtype=float), -1.0, 1.0)
    tc = rig.tool
    heading = HEADING_RANGE * x[0]
    turns = tc.max_bend_angle * x[1:PIECES]
    piece_max = tc.max_length / PIECES
    lengths = tc.min_straight + (x[PIECES : 2 * PIECES] + 1) / 2 * (piece_max - tc.min_straight)
    lo, hi = np.tile(rig.arm.theta_min, 2), np.tile(rig.arm.theta_max, 2)
    u = x[_n_wire() :].reshape(n_tasks, lo.size)
    u = lo + (u + 1) / 2 * (hi - lo)
    chain = repair(Chain(float(heading), tuple(map(float, lengths)), tuple(map(float, turns))), rig)
    return chain, u


def encode_u(u: NDArray, rig: RigConfig) -> NDArray[np.float64]:
    lo, hi = np.tile(rig.arm.theta_min, 2), np.tile(rig.arm.theta_max, 2)
    return (2 * (np.asarray(u, dtype=float) - lo) / (hi - lo) - 1).reshape(-1)


def initial_guess(rng: np.random.Generator, rig: RigConfig, tasks: tuple[Task, ...]) -> NDArray:
    """A straight wire of PIECES equal pieces (16.5 cm) and a contact-aware u per task."""
    x_wire = np.zeros(_n_wire())  # heading 0, no bends, mid lengths
    chain, _ = decode(np.concatenate([x_wire, np.zeros(4 * len(tasks))]), rig, len(tasks))
    wire = chain.wire(rig)
    u = np.stack([contact_trajectory(rng, rig, wire, t) for t in tasks])
    return np.concatenate([x_wire, encode_u(u, rig)])


def random_point(
    rng: np.random.Generator, rig: RigConfig, tasks: tuple[Task, ...]
) -> NDArray | None:
    """A uniform wire of the box with a contact-aware u per task; None if it leaves the frame."""
    x_wire = rng.uniform(-1.0, 1.0, _n_wire())
    chain, _ = decode(np.concatenate([x_wire, np.zeros(4 * len(tasks))]), rig, len(tasks))
    if not fits(chain, rig):
        return None
    wire = chain.wire(rig)
    u = np.stack([contact_trajectory(rng, rig, wire, t) for t in tasks])
    return np.concatenate([x_wire, encode_u(u, rig)])


def run_oracle(
    rig: RigConfig,
    tasks: tuple[Task, ...],
    config: OracleConfig | None = None,
    perturbation: Perturbation | None = None,
    on_call: Callable[[Wire, NDArray[np.float64], float], None] | None = None,
) -> SearchResult:
    """CMA-ES over (wire, u) until `config.budget` simulator calls are spent; `on_call` sees
    every executed candidate (`SimObjective.on_call`)."""
    config = config or OracleConfig()
    t0 = time.perf_counter()
    rng = np.random.default_rng([config.seed, 0x0AC1E])
    obj = SimObjective(
        rig,
        tuple(tasks),
        config.budget,
        config.seed,
        perturbation or Perturbation(),
        on_call=on_call,
    )
    score = _Scorer(obj, rig, len(tasks))
    initial = score(initial_guess(rng, rig, tuple(tasks)))
    try:
        _seed(score, rng, rig, tuple(tasks), config)
        _cma_restarts(score, rng, config)
    except BudgetExhausted:
        pass
    assert score.x is not None  # the initial guess is inside the frame
    chain, u = decode(score.x, rig, len(tasks))
    return SearchResult(
        method="oracle",
        wire=chain.wire(rig, "oracle"),
        u=u,
        best=float(score.value),
        initial=float(initial),
        calls=obj.calls,
        screened=obj.screened,
        wall_s=time.perf_counter() - t0,
        history=score.history,
    )


class _Scorer:
    """The oracle's objective over x: a wire out of the frame costs a constant and no simulator
    call; the best point so far and the best value after every call are kept."""

    def __init__(self, obj: SimObjective, rig: RigConfig, n_tasks: int) -> None:
        self.obj, self.rig, self.n_tasks = obj, rig, n_tasks
        self.out_of_frame = OUT_OF_FRAME * float(obj.do_nothing.sum())
        self.history: list[float] = []
        self.value = np.inf
        self.x: NDArray | None = None

    def __call__(self, x: NDArray) -> float:
        chain, u = decode(x, self.rig, self.n_tasks)
        if not fits(chain, self.rig):
            self.obj.screened += 1
            return self.out_of_frame
        before = self.obj.calls
        value = self.obj(chain.wire(self.rig), u)
        if value < self.value:
            self.value, self.x = value, np.array(x, dtype=float)
        best = min(self.value, self.history[-1] if self.history else np.inf)
        self.history.extend([best] * (self.obj.calls - before))
        return value


def _seed(
    score: _Scorer,
    rng: np.random.Generator,
    rig: RigConfig,
    tasks: tuple[Task, ...],
    config: OracleConfig,
) -> None:
    """Random points of the box, each with a contact-aware u: the plateau where the tool misses
    the object is flat, and CMA cannot climb out of it on its own."""
    n_seed = max(1, round(config.seed_fraction * config.budget))
    for _ in range(20 * n_seed):
        if score.obj.calls >= n_seed:
            break
        x = random_point(rng, rig, tasks)
        if x is not None:
            score(x)


def _cma_restarts(score: _Scorer, rng: np.random.Generator, config: OracleConfig) -> None:
    """CMA-ES from the best point so far, restarted from it when it stagnates."""
    candidates = 0
    while score.obj.left > 0 and candidates < 20 * config.budget:
        es = cma.CMAEvolutionStrategy(score.x, config.sigma0, _cma_options(config, rng))
        stale, last = 0, score.value
        while not es.stop() and stale < config.patience:
            xs = es.ask()
            values = [score(x) for x in xs]
            candidates += len(xs)
            es.tell(xs, values)
            stale = 0 if score.value < last - 1e-9 else stale + 1
            last = min(last, score.value)
