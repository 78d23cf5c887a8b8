"""Round 1's early answer and the trial pool: the early answer is told while the round still
runs, a pool gives the very trials of one process, and the studio ends its pool when it
closes. Real optimiser, real pymunk, real worker processes; an untrained Tool-Net."""

from __future__ import annotations

import threading
from dataclasses import replace
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from toolstudio.execute import Perturbation, Stream, execute_task
from toolstudio.layout import Layout
from toolstudio.optimize.check import CheckRun
from toolstudio.optimize.final_pick import FINALIST_TRIALS, FINALISTS, VERIFY_TRIALS
from toolstudio.optimize.trial_pool import TrialJob, TrialPool, run_jobs
from toolstudio.rig.base import MoveRecord
from toolstudio.run import AnswerSoFar, RunSettings, run_layout
from toolstudio.run.progress import EARLY_ITERATION
from toolstudio.studio.controller import StudioController
from toolstudio.wire import Wire, random_wire, rasterize

LAYOUT = Layout.from_dict(
    {"name": "early", "task": [{"name": "a", "start": [0.10, 0.38], "target": [-0.04, 0.40]}]}
)
# one round, a few iterations past the early answer's
SMALL = {"batch": 4, "iters": EARLY_ITERATION + 2, "verify": 2, "rounds": 1}


def _trials(outcome: Any) -> list[list[float]]:
    return [t.confirmation_trials for t in outcome.result.tasks]


def test_the_early_answer_arrives_while_the_round_goes_on(untrained_toolnet, counted_pool) -> None:
    """Iteration EARLY_ITERATION + 1 waits until the early answer is told: it arrives, made
    and confirmed (its rate over 10 trials), before the round's later iterations, so it runs
    beside the round, not after it (were it after, it would never come and this would fail).
    The run's answer and its confirmation trials are those of the same run with no watcher and
    no pool (which picks the early answer too, told to no one)."""
    told = threading.Event()
    events: list[Any] = []

    def on_event(event: Any) -> None:
        events.append(event)
        if isinstance(event, AnswerSoFar):
            told.set()

    def on_iteration(state: Any) -> None:
        events.append(("iteration", state.iteration))
        if state.iteration == EARLY_ITERATION + 1:
            told.wait(timeout=300)

    outcome = run_layout(
        LAYOUT, RunSettings(**SMALL), model=untrained_toolnet(0), on_event=on_event,
        on_iteration=on_iteration, pool=counted_pool,
    )  # fmt: skip
    # the round's own check (heard: its moves counted) ran in the workers, as the early one
    assert {j.record for j in counted_pool.jobs if j.stream == Stream.CHECK} == {False, True}
    answers = [i for i, e in enumerate(events) if isinstance(e, AnswerSoFar)]
    assert answers and answers[0] < events.index(("iteration", EARLY_ITERATION + 2))
    early = events[answers[0]]
    assert early.round == 0 and "of 10 confirmation trials" in early.result.sentence
    assert early.result.extra["stats"]["early_answer"]["iteration"] == EARLY_ITERATION
    plain = run_layout(LAYOUT, RunSettings(**SMALL), model=untrained_toolnet(0))
    # no watcher, no pool: the same answer, picked the same way, and the same trials
    assert np.array_equal(outcome.answer.tool, plain.answer.tool)
    assert np.array_equal(outcome.answer.u, plain.answer.u)
    assert _trials(outcome) == _trials(plain)  # pooled confirmation = one process's
    assert outcome.result.sentence == plain.result.sentence
    # Both checks' trials are counted, whichever answer is kept: the round's and the early one.
    stats = plain.result.extra["stats"]
    check = SMALL["verify"] * VERIFY_TRIALS + FINALISTS * FINALIST_TRIALS
    assert stats["early_answer"]["executions"] == check
    assert stats["executions"] == 2 * check


def test_a_pool_runs_the_trials_one_process_runs(tmp_path) -> None:
    """The same seeds give the same chamfers split over two workers as in one call here; the
    studio's pool is spawned with its first run and gone when the studio closes."""
    layout = LAYOUT
    wire = random_wire(np.random.default_rng(3), layout.rig)
    th_s, th_e = np.array([0.3, 0.5]), np.array([0.7, -0.2])
    task = layout.tasks[0]
    here = execute_task(
        layout.rig, wire, th_s, th_e, task, trials=3, seed=4, stream=Stream.CONFIRM
    ).chamfers
    job = TrialJob(layout.rig, wire, th_s, th_e, task, 3, 4, Perturbation(), Stream.CONFIRM)
    c = StudioController(
        layout=layout, layouts_dir=tmp_path / "l", recordings_dir=tmp_path / "r", record=False
    )
    pool = c._pool
    assert pool is not None and pool.running() == 0  # nothing spawned before a run
    moves_here: list[MoveRecord] = []
    execute_task(
        layout.rig, wire, th_s, th_e, task, trials=3, seed=4, stream=Stream.CONFIRM,
        on_move=moves_here.append,
    )  # fmt: skip
    heard: list[tuple[int, MoveRecord]] = []
    try:
        pool.start()
        assert pool.running() == 2
        (pooled,) = run_jobs([job], pool)
        # recorded, the same trials split 2 + 1 over the workers: each move sent back, heard
        # in trial order (and recording changes no chamfer)
        (recorded,) = run_jobs(
            [replace(job, record=True)], pool, on_move=lambda *m: heard.append(m)
        )
    finally:
        c.close()
    assert pooled.tolist() == here.tolist() == recorded.tolist()
    assert pool.running() == 0 and pool.closed
    assert len(heard) == len(moves_here) == 3
    for (i, move), mine in zip(heard, moves_here, strict=True):
        assert i == 0 and move.events == mine.events
        np.testing.assert_array_equal(np.stack(move.images), np.stack(mine.images))
        np.testing.assert_array_equal(np.stack(move.thetas), np.stack(mine.thetas))


def test_a_heard_check_on_a_pool_whose_worker_died_says_so() -> None:
    """A trial worker gone (killed, crashed) fails the check that needs it with the pool's
    one error, as a confirmation does, instead of waiting forever for its moves."""
    from toolstudio.optimize.problem import Problem

    blade = Wire(np.array([[0.0, 0.0], [0.0, 0.2]]))
    rec = SimpleNamespace(
        member=SimpleNamespace(wire=blade, image=rasterize(blade, LAYOUT.rig)),
        u=np.radians([[35.0, 0.0, -10.0, 0.0]]),
    )
    pool = TrialPool(1)  # one worker, so the check cannot go round the dead one
    run = CheckRun(Problem.from_layout(LAYOUT), 5, lambda _i, _m: None, pool=pool)
    try:
        pool.start()
        pool._procs[0].kill()
        pool._procs[0].wait()
        with pytest.raises(RuntimeError, match="a trial worker stopped"):
            run.trials_of([rec, rec], 2)
    finally:
        pool.close()
    assert pool.running() == 0 and run.executed == 0
