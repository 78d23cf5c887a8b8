"""The final check of toolstudio's optimiser: the best distinct candidates executed in the sim.

`final_pick` runs them (`check.CheckRun`: perturbed trials on seeds an evaluation does not use),
gives the finalists as many trials as an evaluation gives a tool, and answers with the one that
passes on most tasks, then ends closest (the rationale: `toolstudio_variant`'s docstring).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from toolstudio.optimize.check import CheckRun
from toolstudio.optimize.problem import OptimizeConfig, Problem
from toolstudio.optimize.state import Checked, ExecutionCallback
from toolstudio.optimize.trial_pool import TrialPool

if TYPE_CHECKING:
    from toolstudio.optimize.toolstudio_variant import Record

VERIFY_TRIALS = 2  # perturbed simulator trials per verified candidate and task
FINALISTS = 2  # best checked candidates that get FINALIST_TRIALS more trials before one answers
FINALIST_TRIALS = 3  # … so the answer is judged on 5 trials, as an evaluation judges a tool
DIVERSE_GAP = 0.1  # [rad] verified candidates differ by at least this in some joint angle


def final_pick(
    problem: Problem,
    archive: dict[int, Record],
    cfg: OptimizeConfig,
    on_execution: ExecutionCallback | None = None,
    pinned: Record | None = None,
    pool: TrialPool | None = None,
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

    `pool`: the trials spread over its workers (the same trials, the same pick, and the same
    moves heard in the same order: `check.CheckRun.trials_of`). Returns (record, executions, the record's check per task or None, every checked candidate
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
        problem, cfg.seed + 7919, on_execution, cfg.perturbation, cfg.world_rig, cfg.world_engine,
        pool,
    )  # fmt: skip
    trials = run.trials_of(ranked, VERIFY_TRIALS)
    # Finalists by their mean over 2 trials: one trial's pass or miss decides little (the rule's
    # 4 of 5 needs the finalists' 5), while the mean says which candidates are near a solution.
    order = sorted(range(len(ranked)), key=lambda i: trials[i].total)
    finalists = order[:FINALISTS]
    more = run.trials_of([ranked[i] for i in finalists], FINALIST_TRIALS, first=VERIFY_TRIALS)
    for i, extra in zip(finalists, more, strict=True):
        trials[i] = trials[i].extend(extra)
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
