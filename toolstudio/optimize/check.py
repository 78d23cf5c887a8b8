"""The toolstudio variant's check: candidates executed in the world, trial by trial.

The rule a checked task passes by is `results.TaskCheck` (mean and share of trials below
`SUCCESS_CHAMFER`): the answer is picked, the closed loop stops, and result.json, the studio and
fabrication give their verdicts by that one rule.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, cast

import numpy as np
from numpy.typing import NDArray

from toolstudio.config import RigConfig
from toolstudio.execute import Perturbation, Stream
from toolstudio.imaging import SUCCESS_CHAMFER
from toolstudio.optimize.problem import Problem
from toolstudio.optimize.state import ExecutionCallback
from toolstudio.optimize.trial_pool import TrialJob, TrialPool, run_jobs
from toolstudio.results import CHECK_SUCCESS_RATE, TaskCheck
from toolstudio.wire import Wire


def check_rank(
    checks: list[TaskCheck],
    success_chamfer: float = SUCCESS_CHAMFER,
    rate: float = CHECK_SUCCESS_RATE,
) -> tuple[int, int, float]:
    """Checked answers compared: fewer tasks failing their check first, then more trials that
    succeed over the perturbations (the robust choice: how often it works, not how close it
    gets on average), then the smaller summed mean distance."""
    fails = sum(not c.passed(success_chamfer, rate) for c in checks)
    return fails, -sum(c.successes for c in checks), sum(c.mean for c in checks)


@dataclass(frozen=True)
class TaskTrials:
    """Executed d_chamfer [px] of one candidate: one array of trials per task."""

    chamfers: tuple[NDArray[np.float64], ...]

    @property
    def total(self) -> float:
        return sum(float(c.mean()) for c in self.chamfers)

    def extend(self, more: TaskTrials) -> TaskTrials:
        return TaskTrials(
            tuple(np.concatenate([a, b]) for a, b in zip(self.chamfers, more.chamfers, strict=True))
        )

    def checks(self) -> list[TaskCheck]:
        return [TaskCheck(float(c.mean()), tuple(float(x) for x in c)) for c in self.chamfers]

    def rank(self) -> tuple[int, int, float]:
        """By the rule's defaults: `LoopConfig.success_chamfer` / `success_rate` decide when the
        closed loop stops and which round's answer it keeps, not a round's own pick."""
        return check_rank(self.checks())

    def stats(self) -> dict[str, Any]:
        """What a Solution records of its check (JSON-ready; read back by `results.task_checks`)."""
        checks = self.checks()
        return {
            "verified_chamfer": [c.mean for c in checks],
            "verified_trials": [list(c.trials or ()) for c in checks],
        }


class CheckRun:
    """Executes candidates on one simulated rig and counts every trial it runs.

    On a real rig each trial is a push a person resets, which is why the count is kept here,
    where the trials happen, and not estimated by the caller.
    """

    def __init__(
        self,
        problem: Problem,
        seed: int,
        on_execution: ExecutionCallback | None,
        perturbation: Perturbation | None = None,
        world_rig: RigConfig | None = None,
        engine: str = "pymunk",
        pool: TrialPool | None = None,
    ):
        from toolstudio.rig.backends import simulator

        self.problem = problem
        self.perturbation = perturbation or Perturbation()
        self.world_rig = world_rig or problem.rig  # where the trials happen
        self.seed = seed
        self.on_execution = on_execution
        self.rig = simulator(self.world_rig, engine)
        self.engine = engine
        # the trials spread over worker processes; a heard check's moves come back from them
        # and are heard here in the order of `trials` (the closed loop learns the same samples)
        self.pool = pool
        self.executed = 0

    def trials_of(self, recs: list[Any], trials: int, first: int = 0) -> list[TaskTrials]:
        """`trials` of each record (as `trials`), over the pool where there is one; the moves
        heard record by record, task by task, trial by trial either way."""
        if self.pool is None:
            return [self.trials(rec, trials, first) for rec in recs]
        n = recs[0].u.shape[-1] // 2 if recs else 0
        per = self.problem.n_tasks
        jobs = [
            TrialJob(
                self.world_rig,
                cast(Wire, rec.member.wire),
                rec.u[k, :n],
                rec.u[k, n:],
                task,
                trials,
                self.seed,
                self.perturbation,
                Stream.CHECK,
                first,
                self.engine,
                record=self.on_execution is not None,
            )
            for rec in recs
            for k, task in enumerate(self.problem.tasks)
        ]
        on_move: Callable[[int, Any], None] | None = None
        if self.on_execution is not None:
            on_execution = self.on_execution

            def on_move(job: int, move: Any) -> None:
                on_execution(recs[job // per].member.image, move)

        flat = run_jobs(jobs, self.pool, on_move=on_move)
        self.executed += trials * len(jobs)
        return [TaskTrials(tuple(flat[i * per : (i + 1) * per])) for i in range(len(recs))]

    def trials(self, rec: Any, trials: int, first: int = 0) -> TaskTrials:
        """`trials` perturbed trials per task of a record (its wire and u), numbered from `first`."""
        from toolstudio.execute import execute_task

        on_move: Callable[[Any], None] | None = None
        if self.on_execution is not None:
            image, on_execution = rec.member.image, self.on_execution

            def on_move(move: Any) -> None:
                on_execution(image, move)

        n = rec.u.shape[-1] // 2
        out = []
        for k, task in enumerate(self.problem.tasks):
            ex = execute_task(
                self.world_rig,
                cast(Wire, rec.member.wire),  # the toolstudio variant's candidates are wires
                rec.u[k, :n],
                rec.u[k, n:],
                task,
                trials=trials,
                seed=self.seed,
                perturbation=self.perturbation,
                rig=self.rig,
                on_move=on_move,
                first_trial=first,
                stream=Stream.CHECK,
            )
            out.append(np.asarray(ex.chamfers, dtype=float))
            self.executed += trials
        return TaskTrials(tuple(out))
