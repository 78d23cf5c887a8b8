"""A run's progress as events, and its best checked answer while the closed loop goes on.

A person watching a run wants to know what it is doing (optimising, checking, fine-tuning,
confirming: `Phase`) and what the best answer so far is worth. So each closed-loop round that
another round follows has its best checked answer made and confirmed at once (`AnswerSoFar`:
the verdict the run would give were it stopped now), exactly as the run's final answer is; the
run's end reuses that confirmation when the answer is the same (the same answer for the same
seed, and no trial run twice), and a Cancel keeps it (`Watch.answer_for`).

Round 1 would otherwise show nothing checked until it ends (most of a plain layout's run), so
at its `EARLY_ITERATION` the answer it would give were it to end there is picked, checked,
made and confirmed beside the iterations that go on (its trials in the run's `TrialPool` where
there is one), and told when it is the best so far. It is no shortcut of the verdict: the same
check and the same confirmation trials, and the round still ends with its own pick, which the
run keeps unless the early answer checked strictly better.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Mapping
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from toolstudio.layout import Layout
from toolstudio.optimize.check import check_rank
from toolstudio.optimize.final_pick import FINALIST_TRIALS, FINALISTS, VERIFY_TRIALS
from toolstudio.optimize.optimizer import OptimizeConfig, Problem, Solution, write_result
from toolstudio.optimize.reach import Reach
from toolstudio.optimize.state import IterationState, LoopEvent, Phase, PhaseName, RoundChecked
from toolstudio.optimize.toolstudio_variant import provisional
from toolstudio.optimize.trial_pool import TrialPool
from toolstudio.results import ConfirmationRun, OptimizeResult, TaskCheck, task_checks
from toolstudio.rig.base import MoveRecord
from toolstudio.run.confirm import Fabrication, confirm, fabricate_solution
from toolstudio.run.settings import RunSettings
from toolstudio.wire import Wire


@dataclass(frozen=True)
class AnswerSoFar:
    """The best checked answer of the rounds so far (found in `round`), made and confirmed:
    `result` is what result.json would say of it (written nowhere)."""

    round: int
    result: OptimizeResult
    tool: NDArray[np.uint8]
    wire: Wire | None


RunEvent = Phase | AnswerSoFar
# Round 1's early answer is checked and confirmed at this iteration, beside the iterations that
# follow: a fifth of the default 50, where the plain layouts' picks already succeed (measured:
# docs/studio.md "Time to an answer"); a round of no more iterations has none.
EARLY_ITERATION = 10
EventCallback = Callable[[RunEvent], None]


class Watch:
    """Turns the optimiser's callbacks into `RunEvent`s for `tell`; confirms the best checked
    answer of each round that is not the last (the last one is the run's to confirm) and, while
    round 1 goes on, its early answer (`EARLY_ITERATION`), each told when it is the best so far."""

    def __init__(
        self,
        tell: EventCallback | None,
        layout: Layout,
        problem: Problem,
        config: OptimizeConfig,
        settings: RunSettings,
        reach: Mapping[str, Reach],
        name: str,
        pool: TrialPool | None = None,
    ) -> None:
        self.early = tell is not None  # only a watcher has a headline to show it in, now
        self.tell = tell or (lambda _event: None)
        self.layout, self.problem, self.config = layout, problem, config
        self.settings, self.reach, self.name = settings, reach, name
        self.pool = pool
        self.round = 0
        self.executed = 0
        self.made: tuple[Solution, Fabrication, ConfirmationRun] | None = None
        self.made_round = 0
        self._offering = threading.RLock()  # one answer made, confirmed and told at a time
        self._background: ThreadPoolExecutor | None = None
        self._early: Future | None = None
        self._snapshot: dict | None = None  # round 1's archive at EARLY_ITERATION
        self._early_sol: Solution | None = None
        self._picking = threading.Lock()
        self._over = threading.Event()  # the run has its answer: an early one comes too late

    def iteration(self, state: IterationState) -> None:
        """An iteration ran: the check that follows a round counts its trials afresh; at round
        1's `EARLY_ITERATION` its archive is kept for the early answer, which a watcher gets
        checked, made and confirmed beside the iterations that follow."""
        self.round, self.executed = int(state.round), 0
        if self._wants_early(state):
            self._snapshot = dict(state.archive)  # the optimiser's own dict goes on changing
            if self.early:
                self._background = ThreadPoolExecutor(1, thread_name_prefix="run-early-answer")
                self._early = self._background.submit(self._early_answer)

    def _wants_early(self, state: IterationState) -> bool:
        cfg = self.config
        return (
            self._snapshot is None
            and state.archive is not None
            and cfg.verify > 0
            and state.round == 0
            and state.iteration == EARLY_ITERATION < cfg.iters
        )

    def _early_pick(self) -> Solution | None:
        """Round 1's answer were it to have ended at `EARLY_ITERATION`, picked by the check (its
        trials spread over the pool), once; None when the run had no such iteration."""
        with self._picking:
            if self._early_sol is None and self._snapshot is not None:
                sol = provisional(self.problem, self.config, self._snapshot, self.pool)
                sol.stats["loop_round"] = 0
                executions = sol.stats["executions"]
                sol.stats["early_answer"] = {"iteration": EARLY_ITERATION, "executions": executions}
                self._early_sol = sol
            return self._early_sol

    def _early_answer(self) -> None:
        """The early answer made, confirmed and told if it is the best so far; the round goes
        on meanwhile."""
        sol = self._early_pick()
        if sol is not None and not self._over.is_set():
            self._offer(sol, 0)

    def finish(self, wait: bool) -> None:
        """The run has its answer: an early answer still running is waited for (`wait`), else
        left to end unheard; the thread that ran it is let go."""
        if self._early is not None and wait:
            self._early.result()
        self._over.set()
        if self._background is not None:
            self._background.shutdown(wait=False, cancel_futures=True)

    def _check_total(self) -> int:
        """The check's trials at most (`final_pick`: fewer when fewer distinct candidates)."""
        per_task = self.config.verify * VERIFY_TRIALS + FINALISTS * FINALIST_TRIALS
        return per_task * self.problem.n_tasks

    def execution(self, _image: Any, _move: MoveRecord) -> None:
        """One executed trial of the check (`optimize(on_execution=...)`)."""
        self.executed += 1
        total = self._check_total()
        self.tell(Phase(PhaseName.CHECKING, self.round, min(self.executed, total), total))

    def loop(self, event: LoopEvent) -> None:
        """The closed loop's event: a fine-tuning step is passed on; a checked round that
        another follows has its best answer made, confirmed and told (if the best so far)."""
        if isinstance(event, Phase):
            self.tell(event)
            return
        assert isinstance(event, RoundChecked)
        if event.last or event.best.cancelled:
            return
        self._offer(event.best, event.round)

    def _offer(self, sol: Solution, rnd: int) -> None:
        """`sol` made, confirmed and told as the best checked answer so far, unless the answer
        shown already is it or checked better (`check_rank`: an answer checked as well, found
        later, replaces it)."""
        with self._offering:
            if self.made is not None and (
                self.made[0] is sol or answer_rank(self.made[0]) < answer_rank(sol)
            ):
                return
            fab, confirmation = self.confirmed(sol, rnd)
            result = write_result(
                None, self.problem, self.layout, self.config, sol, self.name,
                confirmation=confirmation,
            )  # fmt: skip
            tool = np.asarray(sol.tool, np.uint8).copy()
            self.made_round = int(sol.stats.get("loop_round", rnd))
            self.tell(AnswerSoFar(self.made_round, result, tool, fab.wire))

    def confirmed(
        self, sol: Solution, rnd: int | None = None
    ) -> tuple[Fabrication, ConfirmationRun]:
        """`sol` made into its wire and confirmed (`run.confirm`), once: the same answer asked
        again (the same wire and moves) gets the same wire and confirmation back."""
        with self._offering:
            if self.made is not None and same_answer(self.made[0], sol):
                return self.made[1], self.made[2]
            s = self.settings
            rnd = self.round if rnd is None else rnd
            made = fabricate_solution(sol, self.layout)

            def on_trial(done: int, total: int) -> None:
                self.tell(Phase(PhaseName.CONFIRMING, rnd, done, total))

            confirmation = confirm(
                sol, self.problem, made, self.reach, s.confirm, s.seed, s.perturbation, s.world,
                on_trial, self.pool,
            )  # fmt: skip
            if not sol.cancelled:
                self.made = (sol, made, confirmation)
            return made, confirmation

    def answer_for(self, sol: Solution) -> Solution:
        """The run's answer once the optimiser returned `sol`: after a Cancel, the confirmed
        answer shown (whole: made, confirmed, with its verdict), not an unconfirmed best so
        far; else `sol`, unless round 1's early answer checked strictly better (every run
        picks it, watched or not, so every face gives the same answer). An early answer still
        running is waited for, except on Cancel."""
        self.finish(wait=not sol.cancelled)
        if sol.cancelled:
            with self._offering:
                made = None if self.made is None else self.made[0]
            if made is None:
                return sol
            made.cancelled = False
            made.stats["kept_on_cancel"] = {"round": self.made_round}
            return made
        early = self._early_pick()
        if early is None:
            return sol
        spent = int(early.stats["early_answer"]["executions"])
        out = _adopted(early, sol) if answer_rank(early) < answer_rank(sol) else sol
        # The early check's trials were run whichever answer is kept: the run's count has them
        # (on a real rig they are pushes too, and the exam's execution budget counts them).
        out.stats["executions"] = int(sol.stats.get("executions", 0)) + spent
        out.stats["early_answer"] = {**early.stats["early_answer"], "kept": out is early}
        return out


def answer_rank(sol: Solution) -> tuple[int, int, float]:
    """An answer's place by its check (`optimize.check.check_rank`); never checked: last."""
    checks = task_checks(sol.stats) or [TaskCheck(float("inf"), ()) for _ in sol.task_losses]
    return check_rank(checks)


def same_answer(a: Solution, b: Solution) -> bool:
    """The same wire and the same moves: one wire made, one confirmation (its trials drawn from
    the wire and moves alone), whichever round or pick found it."""
    if a is b:
        return True
    wires = (a.wire is None) == (b.wire is None) and (
        a.wire is None or a.wire.to_json() == b.wire.to_json()  # type: ignore[union-attr]
    )
    return wires and np.array_equal(a.tool, b.tool) and np.array_equal(a.u, b.u)


def _adopted(early: Solution, final: Solution) -> Solution:
    """The early answer as the run's: its own pick and check, the run's history and counts."""
    own = {k: early.stats[k] for k in _OWN_STATS if k in early.stats}
    early.stats = {**final.stats, **own}
    early.history = final.history
    early.model = final.model if int(final.stats.get("loop_round", 0)) == 0 else None
    return early


_OWN_STATS = ("verified_chamfer", "verified_trials", "score", "loop_round", "early_answer")
