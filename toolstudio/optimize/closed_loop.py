"""Closing the loop: optimise → execute the top candidates → learn what happened → re-optimise.

Why: the optimiser seeks what the model *believes* works, and where the model is wrong its
best candidates are exactly the wrong ones (the prototype's optimised tools lost to random ones
when executed). The toolstudio variant already executes its `verify` best distinct candidates
before answering; here every one of those executions also becomes training data
(`Experience`: the whole move, C_seq sub-moves, mirrored, like collection), the model is
fine-tuned on them, and the optimiser runs again with the corrected model. It stops as soon as
the answer's own check passes on every task (`optimize/check.py`), or after `rounds` rounds,
and returns the best verified answer of all rounds. On a real rig the same loop runs unchanged:
each execution is a real push, and the report says how many it took.

Fine-tuning keeps BatchNorm's statistics frozen (a few hundred samples of one task would
otherwise re-centre every layer on them) and uses the light tool noise the default model was
trained with; the caller's model is never modified.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch
from numpy.typing import NDArray

from toolstudio.imaging import SUCCESS_CHAMFER
from toolstudio.model import ToolNet
from toolstudio.noise import ToolNoise
from toolstudio.optimize.check import check_rank
from toolstudio.optimize.experience import Experience
from toolstudio.optimize.once import optimize_once
from toolstudio.optimize.problem import (
    OptimizeConfig,
    OptimizeError,
    Problem,
    Solution,
)
from toolstudio.optimize.rows import torch_threads
from toolstudio.optimize.state import (
    Checked,
    ExecutionCallback,
    IterationCallback,
    IterationState,
    LoopCallback,
    Phase,
    PhaseName,
    RoundChecked,
)
from toolstudio.optimize.trial_pool import TrialPool
from toolstudio.results import CHECK_SUCCESS_RATE, TaskCheck, task_checks
from toolstudio.rig.base import MoveRecord
from toolstudio.training.data import as_batch
from toolstudio.training.epochs import train_step
from toolstudio.training.loop import make_optimizer
from toolstudio.wire import Wire


@dataclass(frozen=True)
class LoopConfig:
    """How the loop fine-tunes (its number of rounds is `OptimizeConfig.rounds`)."""

    epochs: float = 4.0  # passes over the experience per fine-tuning …
    steps: int = 80  # … but at most this many Adam steps per round
    batch: int = 64
    lr: float = 3e-4
    noise: str = "light"  # tool noise while fine-tuning: the shipped default model's
    c_noise: int = 5  # pixels added and removed by that noise
    success_chamfer: float = SUCCESS_CHAMFER  # stop when the check ends below this on every task
    success_rate: float = CHECK_SUCCESS_RATE  # … on average and on this fraction of its trials
    seeds: int = 4  # best checked candidates of earlier rounds that start the next one

    def __post_init__(self) -> None:
        if self.steps < 0 or self.epochs < 0 or self.batch < 2 or self.lr <= 0:
            raise OptimizeError("fine-tuning needs steps, epochs ≥ 0, batch ≥ 2 and lr > 0")

    def steps_for(self, samples: int) -> int:
        return min(self.steps, math.ceil(self.epochs * samples / self.batch))


@dataclass
class LoopRound:
    round: int
    executions: int  # simulator (or rig) trials of this round's check
    verified_chamfer: list[float]  # the round's answer, executed d_chamfer per task [px]
    predicted_loss: float
    samples: int  # experience samples after this round
    fine_tune_loss: float | None  # mean loss of the fine-tuning after this round
    wall_s: float


@dataclass
class LoopResult:
    solution: Solution  # the best verified answer of all rounds
    rounds: list[LoopRound] = field(default_factory=list)
    model: ToolNet | None = None  # the model the answer was found with (None: the caller's)

    @property
    def executions(self) -> int:
        return sum(r.executions for r in self.rounds)

    def to_json(self) -> dict:
        rounds = [dataclasses.asdict(r) for r in self.rounds]
        for r in rounds:  # a task nothing was executed for has no distance (strict JSON: no inf)
            r["verified_chamfer"] = [c if math.isfinite(c) else None for c in r["verified_chamfer"]]
        return {
            "rounds": rounds,
            "executions": self.executions,
            "best_round": int(self.solution.stats.get("loop_round", 0)),
        }


def fine_tune(
    model: ToolNet,
    experience: Experience,
    cfg: LoopConfig,
    rng: np.random.Generator,
    device: torch.device,
    threads: int = 1,
    on_step: Callable[[int, int], None] | None = None,
) -> float:
    """Adam steps on the experience, BatchNorm statistics frozen; returns the mean loss.

    On the CPU it runs on `threads` intra-op threads (default one): a batch of 64 is too small
    to split, and with a second thread waiting at every barrier on a busy two-core machine a step
    took 1.35 s instead of 0.16 s (measured), which made fine-tuning most of a run's wall time.
    """
    with torch_threads(threads if device.type == "cpu" else torch.get_num_threads()):
        return _fine_tune(model, experience, cfg, rng, device, on_step)


def _fine_tune(
    model: ToolNet,
    experience: Experience,
    cfg: LoopConfig,
    rng: np.random.Generator,
    device: torch.device,
    on_step: Callable[[int, int], None] | None = None,
) -> float:
    arrays = experience.arrays()
    steps = cfg.steps_for(len(arrays))
    noise = ToolNoise(arrays.tools, cfg.noise, cfg.c_noise, cfg.c_noise)
    model.requires_grad_(True)
    # training's step and optimiser (fused Adam where torch has it): the same per-sample cost
    opt = make_optimizer(model, cfg.lr, device)
    model.eval()  # frozen BatchNorm statistics; gradients still flow through every layer
    losses = []
    for step in range(steps):
        idx = rng.integers(0, len(arrays), min(cfg.batch, len(arrays)))
        batch = as_batch(arrays, idx, noise(arrays.tool_key[idx], rng), device)
        losses.append(train_step(model, opt, batch, "fp32"))
        if on_step is not None:  # whoever shows progress: step `step + 1` of `steps`
            on_step(step + 1, steps)
    model.requires_grad_(False)
    return float(torch.stack(losses).double().sum()) / steps if losses else 0.0


def learned_from(
    model: ToolNet, experience: Experience, cfg: LoopConfig, seed: int, device: str
) -> tuple[ToolNet, float]:
    """A copy of `model` fine-tuned on earlier runs' executions (an experience file), and the
    fine-tuning's mean loss: the same steps as between two rounds, so a run given the file
    starts where an earlier run's loop would have gone on."""
    dev = torch.device(device)
    tuned = copy.deepcopy(model).to(dev)
    loss = fine_tune(tuned, experience, cfg, np.random.default_rng([seed, 0xE4]), dev)
    return tuned, loss


def _verified(sol: Solution) -> list[float]:
    v = sol.stats.get("verified_chamfer")
    return [float("inf")] * len(sol.task_losses) if v is None else [float(c) for c in v]


def _round_line(
    r: int, rounds: int, verified: list[float], moves: int, ft_loss: float | None, samples: int
) -> str:
    """A round's log line; a round stopped (Ctrl-C, Cancel) before its check says so, not
    "ends at inf px after 0 executed moves"."""
    head = f"round {r + 1}/{rounds}: "
    if moves == 0 and not all(np.isfinite(verified)):
        return head + "stopped before any answer was checked"
    return (
        head
        + f"checked answer ends at {', '.join(f'{c:.0f}' for c in verified)} px after "
        + f"{moves} executed moves"
        + ("" if ft_loss is None else f"; fine-tuned on {samples} samples")
    )


def _rank(sol: Solution, loop: LoopConfig) -> tuple[int, int, float]:
    """Answers compared by their check (`optimize/check.py`); one never checked fails every task."""
    checks = task_checks(sol.stats) or [TaskCheck(float("inf"), ()) for _ in sol.task_losses]
    return check_rank(checks, loop.success_chamfer, loop.success_rate)


def _round_callback(
    callback: IterationCallback | None, r: int, config: OptimizeConfig
) -> IterationCallback | None:
    """The rounds as one run for whoever watches: iterations numbered on across rounds."""
    if callback is None:
        return None
    per_round = config.iters + 1

    def inner(state: IterationState) -> bool | None:
        return callback(
            dataclasses.replace(
                state,
                iteration=r * per_round + state.iteration,
                iterations=config.rounds * per_round - 1,
                round=r,
            )
        )

    return inner


def closed_loop(
    model: ToolNet,
    problem: Problem,
    config: OptimizeConfig,
    loop: LoopConfig | None = None,
    *,
    tool: NDArray | Wire | None = None,
    trajectory: NDArray | None = None,
    callback: IterationCallback | None = None,
    on_execution: ExecutionCallback | None = None,
    log: Callable[[str], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
    progress: LoopCallback | None = None,
    pool: TrialPool | None = None,
) -> LoopResult:
    """Up to `config.rounds` runs of the toolstudio variant, fine-tuning between them.

    The iteration callback can cancel only while a round optimises; `should_stop` (e.g. the
    studio's Cancel) is also asked after each round's check, so a cancel pressed during the check
    starts neither a fine-tuning nor another round's executions (on a real rig, real pushes).
    `progress` hears each round's check (`RoundChecked`, before its fine-tuning: the best checked
    answer so far can be shown while the loop goes on) and each fine-tuning step (`Phase`).
    `pool`: each round's check spread over its worker processes; their moves come back and are
    learned in the order one process executes them, so every round is the same as without.
    """
    loop = loop or LoopConfig()
    if not config.strategy.closed_loop or config.verify <= 0:
        raise OptimizeError(
            "the closed loop learns from the toolstudio variant's check: use --variant "
            "toolstudio with --verify > 0"
        )
    rounds = _Rounds(
        model, problem, config, loop, Experience(seed=config.seed), on_execution, progress, pool
    )
    for r in range(config.rounds):
        sol, last = rounds.run(
            r, tool, trajectory, callback, log or (lambda _msg: None), should_stop
        )
        if last:
            break
    best = rounds.best
    assert best is not None
    result = LoopResult(best, rounds.rounds, best.model)
    best.stats["loop"] = result.to_json()
    best.stats["executions"] = result.executions
    best.cancelled = sol.cancelled  # the last run asked to stop
    return result


@dataclass
class _Rounds:
    """The loop's state across rounds: the model now (fine-tuned after each round that learned
    something), the experience, every checked candidate (the next round's seeds)."""

    model: ToolNet  # the caller's: answers found with it carry no model of their own
    problem: Problem
    config: OptimizeConfig
    loop: LoopConfig
    experience: Experience
    on_execution: ExecutionCallback | None
    progress: LoopCallback | None = None
    pool: TrialPool | None = None  # where each round's check runs its trials
    current: ToolNet = field(init=False)
    best: Solution | None = None  # the best checked answer of the rounds so far
    checked: list[Checked] = field(default_factory=list)
    rounds: list[LoopRound] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.current = self.model
        self.dev = torch.device(self.config.device)
        self.rng = np.random.default_rng([self.config.seed, 0x100B])

    def learn(self, image: NDArray, move: MoveRecord) -> None:
        self.experience.add(image, move)
        if self.on_execution is not None:
            self.on_execution(image, move)

    def run(
        self,
        r: int,
        tool: NDArray | Wire | None,
        trajectory: NDArray | None,
        callback: IterationCallback | None,
        log: Callable[[str], None],
        should_stop: Callable[[], bool] | None,
    ) -> tuple[Solution, bool]:
        """Round `r`: optimise and check, then fine-tune unless it is the last; its answer, and
        whether it is the last (solved, cancelled, nothing learned, or out of rounds)."""
        config, loop, experience = self.config, self.loop, self.experience
        t0 = time.perf_counter()
        before = experience.moves
        sol = optimize_once(
            self.current,
            self.problem,
            dataclasses.replace(config, seed=config.seed + 1000 * r),
            tool=tool,
            trajectory=trajectory,
            callback=_round_callback(callback, r, config),
            on_execution=self.learn,
            seeds=sorted(self.checked, key=lambda c: c.chamfer)[: loop.seeds],
            should_stop=should_stop,
            pool=self.pool,
        )
        self.checked += sol.checked
        sol.stats["loop_round"] = r
        sol.model = None if self.current is self.model else self.current
        verified = _verified(sol)
        ok = _rank(sol, loop)[0] == 0
        if should_stop is not None and should_stop():
            sol.cancelled = True
        learned = experience.moves > before  # nothing executed (e.g. a fixed tool image): done
        ft_loss = None
        last = ok or sol.cancelled or not learned or r == config.rounds - 1
        if self.best is None or _rank(sol, loop) < _rank(self.best, loop):
            self.best = sol
        if self.progress is not None:
            self.progress(RoundChecked(r, self.best, last))
            if not last and should_stop is not None and should_stop():  # heard meanwhile
                sol.cancelled = last = True
        if not last and len(experience) and loop.steps:
            self.current = copy.deepcopy(self.current).to(self.dev)  # earlier answers keep theirs
            ft_loss = self._fine_tune(r)
        self.rounds.append(
            LoopRound(
                round=r,
                executions=int(sol.stats.get("executions", 0)),
                verified_chamfer=verified,
                predicted_loss=float(sol.loss),
                samples=len(experience),
                fine_tune_loss=ft_loss,
                wall_s=time.perf_counter() - t0,
            )
        )
        new_moves = experience.moves - before
        log(_round_line(r, config.rounds, verified, new_moves, ft_loss, len(experience)))
        return sol, last

    def _fine_tune(self, r: int) -> float:
        """Fine-tune the current model on the experience so far, telling `progress` each step."""
        samples, tell = len(self.experience), self.progress
        on_step = None
        if tell is not None:

            def on_step(done: int, total: int) -> None:
                tell(Phase(PhaseName.FINE_TUNING, r, done, total, samples))

            on_step(0, self.loop.steps_for(samples))
        threads = self.config.cpu_threads(self.loop.batch)
        return fine_tune(
            self.current, self.experience, self.loop, self.rng, self.dev, threads, on_step
        )
