"""The made wire and its confirmation: what decides a run's verdict.

A person bends the wire that `fabricate` writes, not the optimiser's candidate, and acts on the
verdict before bending it. So the answer is first made into that wire (from memory, as
`toolstudio fabricate DIR` would from the files), and the wire is then executed on
`RunSettings.confirm` fresh trials per task, drawn from the confirmation's own random stream
(`execute.Stream.CONFIRM`) with the robust perturbation model, in the simulator (or the run's
world), never on a physical rig: trials that played no part in
choosing the answer. The verdict is success when every task's share of successes reaches
`results.CONFIRM_SUCCESS_RATE`, and it states each rate with its 90 % Wilson interval.

A wire the optimiser designed is fabricable by construction (`optimize.chain`): if fabrication
had to change it, the wire that was checked is not the wire that is made. That is a bug, said
loudly, and the verdict is failed_check whatever the trials say.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from toolstudio.execute import Perturbation, Stream, execute_task
from toolstudio.layout import Layout
from toolstudio.optimize.optimizer import Problem, Solution
from toolstudio.optimize.reach import Reach
from toolstudio.optimize.trial_pool import TrialJob, TrialPool, run_jobs
from toolstudio.results import CONFIRM_SUCCESS_RATE, INTERVAL_Z, Confirmation, ConfirmationRun
from toolstudio.rig.backends import simulator
from toolstudio.wire import Wire
from toolstudio.world import World

DESIGNED = "chain"  # the family of the wires the toolstudio variant designs


@dataclass
class Fabrication:
    """The answer made into a wire a person can bend (or why it could not be)."""

    wire: Wire | None  # what Execute mounts: the fabricated wire, else the optimiser's own
    report: Any = None  # fabricate.FabricationReport, None when fabrication failed
    directory: Any = None  # <run>/fabrication once written (a Path)
    warnings: list[str] = field(default_factory=list)

    @property
    def summary(self) -> str:
        return "" if self.report is None else self.report.summary()

    @property
    def sha256(self) -> str | None:
        return None if self.report is None else self.report.plan.sha256


NOT_MADE_WHEN_CANCELLED = (
    "a cancelled run is saved as it stood, not made into a wire: `toolstudio fabricate` on its "
    "result directory makes the wire and its files"
)


def fabricate_solution(sol: Solution, layout: Layout) -> Fabrication:
    """The answer's wire as fabrication makes it, from memory; a failure is a warning.

    A cancelled answer is not made (the trace and the fabrication files were most of the time
    from Cancel to the written answer): the optimiser's own wire, if it has one, stays mountable.
    """
    from toolstudio.fabricate import FabricationError
    from toolstudio.fabricate.pipeline import wire_for_tool

    if sol.cancelled:
        return Fabrication(sol.wire, warnings=[NOT_MADE_WHEN_CANCELLED])

    # The tool and wire exactly as the result directory stores them (tool.png is binary,
    # wire.json rounds to µm), so this gives the wire `toolstudio fabricate DIR` gives.
    image = (np.asarray(sol.tool) > 0).astype(np.uint8)
    wire = None if sol.wire is None else Wire.from_json(sol.wire.to_json())
    try:
        report = wire_for_tool(image, layout.rig, wire)
    except FabricationError as exc:
        return Fabrication(sol.wire, warnings=[f"fabrication failed: {exc}"])
    return Fabrication(report.wire, report, warnings=[f"fabrication: {w}" for w in report.warnings])


def made_problem(sol: Solution, fab: Fabrication) -> str | None:
    """Why the made wire cannot carry the verdict: it could not be made, or (for a wire the
    optimiser designed) it is not the wire that was checked."""
    if fab.report is None:
        reason = "; ".join(fab.warnings) or "fabrication failed"
        return f"the answer cannot be made into a wire ({reason}); nothing was confirmed"
    if sol.wire is None or sol.wire.family != DESIGNED:
        return None
    checked = Wire.from_json(sol.wire.to_json())
    repaired = fab.report.adjustments
    same = checked.corners is not None and np.array_equal(checked.corners, fab.report.plan.points)
    if repaired or not same:
        what = "; ".join(repaired[:3]) or "its corners differ"
        return (
            f"OPTIMIZER BUG: fabrication had to change the checked wire ({what}), so the wire "
            "a person bends is not the wire that was checked; please report it with this "
            "result directory"
        )
    return None


def confirm(
    sol: Solution,
    problem: Problem,
    fab: Fabrication,
    reach: Mapping[str, Reach],
    trials: int,
    seed: int,
    perturbation: Perturbation | None = None,
    world: World | None = None,
    on_trial: Callable[[int, int], None] | None = None,
    pool: TrialPool | None = None,
) -> ConfirmationRun:
    """The made wire on `trials` fresh trials per task (none for a cancelled answer or a task
    out of reach: their verdict is already known, and the trials would cost time for nothing), in
    `world` where given (with its trial model), else on the layout's rig. `on_trial(done,
    total)` hears each trial (over all tasks) as it ends. `pool`: the trials spread over its
    worker processes (the same chamfers: `optimize.trial_pool`)."""
    perturbation = world.perturbation if world is not None else perturbation or Perturbation()
    rig_config = problem.rig if world is None else world.rig
    settings = {
        "trials": trials,
        "seed": seed,
        "stream": Stream.CONFIRM.name.lower(),
        "perturbation": perturbation.to_json(),
        "success_rate_needed": CONFIRM_SUCCESS_RATE,
        "interval": f"Wilson, z = {INTERVAL_Z}",
        "world": None if world is None else world.to_json(),
    }
    if sol.cancelled:  # nothing to confirm: the verdict is `cancelled`, and nothing was made
        return ConfirmationRun(None, fab.sha256, settings, None)
    problem_text = made_problem(sol, fab)
    skip = not all(r.reachable for r in reach.values())
    if skip or problem_text is not None or fab.wire is None:
        return ConfirmationRun(None, fab.sha256, settings, problem_text)
    if pool is not None:
        chamfers = _pooled(
            sol, problem, fab.wire, trials, seed, perturbation, world, pool, on_trial
        )
        out = [Confirmation(tuple(float(c) for c in ch)) for ch in chamfers]
        return ConfirmationRun(tuple(out), fab.sha256, settings)
    rig = simulator(rig_config, World.engine_of(world))
    out = []
    total = trials * len(problem.tasks)
    for k, task in enumerate(problem.tasks):
        th_s, th_e = sol.theta(k)
        tell = None
        if on_trial is not None:
            tell = functools.partial(_trial_done, on_trial, k * trials, total)
        ex = execute_task(
            rig_config,
            fab.wire,
            th_s,
            th_e,
            task,
            trials=trials,
            seed=seed,
            perturbation=perturbation,
            rig=rig,
            stream=Stream.CONFIRM,
            on_trial=tell,
        )
        out.append(Confirmation(tuple(float(c) for c in ex.chamfers)))
    return ConfirmationRun(tuple(out), fab.sha256, settings)


def _pooled(
    sol: Solution,
    problem: Problem,
    wire: Wire,
    trials: int,
    seed: int,
    perturbation: Perturbation,
    world: World | None,
    pool: TrialPool,
    on_trial: Callable[[int, int], None] | None,
) -> list[NDArray[np.float64]]:
    """Each task's confirmation chamfers, its trials spread over the pool's workers."""
    rig_config = problem.rig if world is None else world.rig
    engine = World.engine_of(world)
    jobs = [
        TrialJob(
            rig_config,
            wire,
            *sol.theta(k),
            task,
            trials,
            seed,
            perturbation,
            Stream.CONFIRM,
            engine=engine,
        )
        for k, task in enumerate(problem.tasks)
    ]
    return run_jobs(jobs, pool, on_trial)


def _trial_done(on_trial: Callable[[int, int], None], before: int, total: int, n: int) -> None:
    on_trial(before + n, total)
