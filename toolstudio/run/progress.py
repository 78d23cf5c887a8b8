"""A run's progress as events, and its best checked answer while the closed loop goes on.

A person watching a run wants to know what it is doing (optimising, checking, fine-tuning,
confirming: `Phase`) and what the best answer so far is worth. So each closed-loop round that
another round follows has its best checked answer made and confirmed at once (`AnswerSoFar`:
the verdict the run would give were it stopped now), exactly as the run's final answer is; the
run's end reuses that confirmation when the answer is the same (the same answer for the same
seed, and no trial run twice), and a Cancel keeps it (`Watch.kept`).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from toolstudio.layout import Layout
from toolstudio.optimize.final_pick import FINALIST_TRIALS, FINALISTS, VERIFY_TRIALS
from toolstudio.optimize.optimizer import OptimizeConfig, Problem, Solution, write_result
from toolstudio.optimize.reach import Reach
from toolstudio.optimize.state import IterationState, LoopEvent, Phase, PhaseName, RoundChecked
from toolstudio.results import ConfirmationRun, OptimizeResult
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
EventCallback = Callable[[RunEvent], None]


class Watch:
    """Turns the optimiser's callbacks into `RunEvent`s for `tell`, and confirms the best
    checked answer of each round that is not the last (the last one is the run's to confirm)."""

    def __init__(
        self,
        tell: EventCallback | None,
        layout: Layout,
        problem: Problem,
        config: OptimizeConfig,
        settings: RunSettings,
        reach: Mapping[str, Reach],
        name: str,
    ) -> None:
        self.tell = tell or (lambda _event: None)
        self.layout, self.problem, self.config = layout, problem, config
        self.settings, self.reach, self.name = settings, reach, name
        self.round = 0
        self.executed = 0
        self.made: tuple[Solution, Fabrication, ConfirmationRun] | None = None
        self.made_round = 0

    def iteration(self, state: IterationState) -> None:
        """An iteration ran: the check that follows a round counts its trials afresh."""
        self.round, self.executed = int(state.round), 0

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
        another follows has its best answer made and confirmed, and told."""
        if isinstance(event, Phase):
            self.tell(event)
            return
        assert isinstance(event, RoundChecked)
        best = event.best
        if event.last or best.cancelled or (self.made is not None and self.made[0] is best):
            return
        fab, confirmation = self.confirmed(best, event.round)
        result = write_result(
            None,
            self.problem,
            self.layout,
            self.config,
            best,
            self.name,
            confirmation=confirmation,
        )
        tool = np.asarray(best.tool, np.uint8).copy()
        self.made_round = int(best.stats.get("loop_round", event.round))
        self.tell(AnswerSoFar(self.made_round, result, tool, fab.wire))

    def confirmed(
        self, sol: Solution, rnd: int | None = None
    ) -> tuple[Fabrication, ConfirmationRun]:
        """`sol` made into its wire and confirmed (`run.confirm`), once: the same answer asked
        again gets the same wire and confirmation back."""
        if self.made is not None and self.made[0] is sol:
            return self.made[1], self.made[2]
        s = self.settings
        rnd = self.round if rnd is None else rnd
        made = fabricate_solution(sol, self.layout)

        def on_trial(done: int, total: int) -> None:
            self.tell(Phase(PhaseName.CONFIRMING, rnd, done, total))

        confirmation = confirm(
            sol,
            self.problem,
            made,
            self.reach,
            s.confirm,
            s.seed,
            s.perturbation,
            s.world,
            on_trial,
        )
        if not sol.cancelled:
            self.made = (sol, made, confirmation)
        return made, confirmation

    def kept(self, sol: Solution) -> bool:
        """Cancel after a confirmed answer: the answer is that one, whole (made, confirmed,
        with its verdict), not an unconfirmed best-so-far. True when `sol` is kept so."""
        if not sol.cancelled or self.made is None or self.made[0] is not sol:
            return False
        sol.cancelled = False
        sol.stats["kept_on_cancel"] = {"round": self.made_round}
        return True
