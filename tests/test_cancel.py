"""A stop asked mid-iteration lands between chunks of candidates, not at the iteration's end.

Real optimisations (both variants, an untrained seeded ToolNet) at batches of several chunks;
the stop is a function the optimiser asks, so the tests count what ran after it said yes
instead of timing anything.
"""

from __future__ import annotations

import threading

import numpy as np
import pytest
from toolnet_fixtures import ONE

from toolstudio.layout import Layout
from toolstudio.model import ToolNet
from toolstudio.optimize.optimizer import OptimizeConfig, Problem, optimize
from toolstudio.optimize.state import IterationState

# rounds=1, verify=0: the toolstudio variant without its closed loop and simulator check
VARIANTS = {
    "paper": {"variant": "paper", "batch": 256},
    "toolstudio": {"variant": "toolstudio", "batch": 32, "rounds": 1, "verify": 0},
}


@pytest.fixture(scope="module")
def problem() -> Problem:
    return Problem.from_layout(Layout.from_dict(ONE))


@pytest.fixture(scope="module")
def model(untrained_toolnet) -> ToolNet:
    return untrained_toolnet()


class StopAfter:
    """Says "stop" from its n-th question on; counts the questions asked after the first yes."""

    def __init__(self, n: int) -> None:
        self.n, self.calls, self.after = n, 0, 0
        self.lock = threading.Lock()

    def __call__(self) -> bool:
        with self.lock:
            self.calls += 1
            if self.calls > self.n:
                self.after += 1
            return self.calls >= self.n


class Keep:
    """The iteration callback: a copy of every state (the optimiser's arrays are its own)."""

    def __init__(self, on_iteration=None) -> None:
        self.states: list[IterationState] = []
        self.on_iteration = on_iteration

    def __call__(self, state: IterationState) -> bool:
        self.states.append(
            IterationState(
                state.iteration,
                state.iterations,
                None,
                None,
                None,
                None,
                type(state.best)(
                    state.best.loss,
                    state.best.iteration,
                    state.best.index,
                    state.best.tool.copy(),
                    state.best.u.copy(),
                    state.best.prediction.copy(),
                ),
            )
        )
        if self.on_iteration is not None:
            self.on_iteration(state)
        return False


def questions_by_iteration(model, problem, cfg) -> list[int]:
    """How often a run asks to stop up to the end of each iteration (its chunk boundaries)."""
    stop = StopAfter(10**9)  # never says yes
    seen: list[int] = []
    keep = Keep(lambda _state: seen.append(stop.calls))
    optimize(model, problem, OptimizeConfig(**cfg, iters=3), callback=keep, should_stop=stop)
    return seen


@pytest.mark.parametrize("name", VARIANTS)
def test_a_stop_mid_iteration_discards_it_and_keeps_the_best_so_far(name, model, problem):
    cfg = {**VARIANTS[name], "threads": 1, "seed": 1}
    seen = questions_by_iteration(model, problem, cfg)
    assert seen[0] == 0  # iteration 0, the initial scoring, is never stopped
    in_second = seen[2] - seen[1]
    assert in_second >= 4  # several chunks per iteration: a stop can land inside one
    stop = StopAfter(seen[1] + in_second // 2)  # yes in the middle of iteration 2
    keep = Keep()
    sol = optimize(model, problem, OptimizeConfig(**cfg, iters=20), callback=keep, should_stop=stop)
    assert sol.cancelled
    assert [s.iteration for s in keep.states] == [0, 1]  # iteration 2 was discarded
    assert sol.stats["iterations_run"] == 1
    assert stop.after == 0  # no chunk asked again, i.e. none ran after the yes
    best = keep.states[-1].best
    assert sol.loss == pytest.approx(best.loss, rel=1e-9)
    np.testing.assert_array_equal(sol.tool, best.tool)
    np.testing.assert_allclose(sol.u, best.u)


@pytest.mark.parametrize("name", VARIANTS)
def test_a_stop_never_asked_changes_nothing(name, model, problem):
    # the paper variant's 256 rows on two row workers (the pool's path); the toolstudio one on one
    cfg = OptimizeConfig(**VARIANTS[name], iters=2, seed=2, threads=2 if name == "paper" else 1)
    plain = optimize(model, problem, cfg)
    asked = optimize(model, problem, cfg, should_stop=lambda: False)
    assert asked.loss == plain.loss and not asked.cancelled
    np.testing.assert_array_equal(asked.tool, plain.tool)
    np.testing.assert_array_equal(asked.u, plain.u)
    assert asked.history == plain.history


def test_a_cancel_from_another_thread_stops_within_the_next_chunk(model, problem):
    """As the studio's Cancel does: an event set by another thread, two row workers."""
    cancel = threading.Event()
    asked_after = []

    def should_stop() -> bool:
        if cancel.is_set():
            asked_after.append(1)
        return cancel.is_set()

    def on_iteration(state: IterationState) -> None:
        if state.iteration == 1:
            setter = threading.Thread(target=cancel.set)
            setter.start()
            setter.join()

    keep = Keep(on_iteration)
    cfg = OptimizeConfig(variant="paper", batch=512, iters=50, threads=2, seed=3)
    sol = optimize(model, problem, cfg, callback=keep, should_stop=should_stop)
    assert sol.cancelled and sol.stats["iterations_run"] == 1
    assert [s.iteration for s in keep.states] == [0, 1]
    assert len(asked_after) <= 2  # the first chunk of iteration 2 (one per worker at most)


def test_a_cancelled_studio_run_is_saved_as_it_stood_and_not_made(model, tmp_path):
    """What follows a cancel is only the writing of the answer so far: no trace into a wire,
    no fabrication files (those were most of the time from Cancel to the written answer); the
    run says how to make it."""
    from toolstudio.run import RunSettings, run_layout
    from toolstudio.run.confirm import NOT_MADE_WHEN_CANCELLED

    settings = RunSettings(variant="paper", batch=8, iters=50)
    outcome = run_layout(
        Layout.from_dict(ONE),
        settings,
        tmp_path / "run",
        model=model,
        name="untrained",
        on_iteration=lambda state: state.iteration == 2,
        fabricate=True,
        force=True,
    )
    assert outcome.cancelled and outcome.verdict == "cancelled"
    assert (tmp_path / "run" / "result.json").is_file()
    assert not (tmp_path / "run" / "fabrication").exists()
    assert NOT_MADE_WHEN_CANCELLED in outcome.warnings
