"""The simulator check's rule and its executions: what lets an answer pass, and what it costs."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from toolstudio.config import DEFAULT_RIG
from toolstudio.execute import SUCCESS_CHAMFER, Stream, execute_task
from toolstudio.layout import Layout, Task
from toolstudio.optimize.check import CheckRun, check_rank
from toolstudio.optimize.closed_loop import LoopConfig, closed_loop
from toolstudio.optimize.optimizer import OptimizeConfig, Problem
from toolstudio.results import CHECK_SUCCESS_RATE, TaskCheck, task_checks
from toolstudio.wire import Wire, rasterize

PUSH = Task("a", (-0.08, 0.38), (0.08, 0.38))
BLADE = Wire(np.array([[0.0, 0.0], [0.0, 0.2]]))
SWEEP = np.concatenate([np.radians([35.0, 0.0]), np.radians([-10.0, 0.0])])  # θ_start, θ_end


@pytest.fixture(scope="module")
def problem() -> Problem:
    return Problem.from_layout(
        Layout.from_dict(
            {"name": "p", "task": [{"name": "a", "start": [-0.08, 0.38], "target": [0.08, 0.38]}]}
        )
    )


@pytest.mark.parametrize(
    ("trials", "passes"),
    [
        ((20.0, 20.0, 60.0, 150.0, 150.0), False),  # 80 px on average, only 3 of 5 below
        ((20.0, 20.0, 60.0, 90.0, 150.0), True),  # 4 of 5 below
        ((10.0, 10.0, 10.0, 10.0, 600.0), False),  # 4 of 5 below, but 128 px on average
        ((SUCCESS_CHAMFER,) * 5, False),  # at the threshold: a failure
        ((), False),  # nothing executed
    ],
)
def test_a_task_passes_on_its_mean_and_on_most_of_its_trials(trials, passes) -> None:
    mean = float(np.mean(trials)) if trials else float("inf")
    assert TaskCheck(mean, trials).passed() is passes
    assert not TaskCheck(50.0, ()).passed()  # a mean with no trial behind it is no pass


def test_a_result_without_trials_is_judged_on_its_mean_and_nothing_checked_is_none() -> None:
    assert task_checks({"verified_chamfer": [90.0]}) == [TaskCheck(90.0, None)]
    assert TaskCheck(90.0).passed() and not TaskCheck(100.0).passed()
    assert task_checks({}) is None and task_checks(None) is None
    recorded = task_checks({"verified_chamfer": [80.0], "verified_trials": [[60.0, 100.0]]})
    assert recorded == [TaskCheck(80.0, (60.0, 100.0))] and not recorded[0].passed()
    assert "1 of 2 trials below 100 px" in recorded[0].describe()


def test_an_answer_doing_every_task_ranks_before_a_closer_one_that_fails_one() -> None:
    def check(*means: float) -> list[TaskCheck]:
        return [TaskCheck(m, (m,) * 5) for m in means]

    answers = {
        "fails b": check(0.0, 120.0),
        "does both": check(90.0, 90.0),
        "fails both": check(101, 101),
    }
    assert sorted(answers, key=lambda k: check_rank(answers[k])) == [
        "does both",
        "fails b",
        "fails both",
    ]
    # 3 of 5 below: passes when the loop asks for 60 %, not at the default 80 %
    three = [TaskCheck(80.0, (20.0, 20.0, 60.0, 150.0, 150.0))]
    assert check_rank(three)[0] == 1 and check_rank(three, rate=0.6)[0] == 0
    four = [TaskCheck(80.0, (20.0, 20.0, 60.0, 90.0, 150.0))]
    assert check_rank(four, rate=CHECK_SUCCESS_RATE)[0] == 0  # 4 of 5 meets the default rate
    # among checks that pass alike, more successful trials rank first (the robust choice)
    many = [TaskCheck(76.0, (90.0, 90.0, 90.0, 90.0, 20.0))]  # 5 of 5, further on average
    few = [TaskCheck(34.0, (5.0, 5.0, 5.0, 5.0, 150.0))]  # 4 of 5, closer on average
    assert all(c.passed() for c in many + few)
    assert check_rank(many) < check_rank(few)


def test_more_trials_go_on_where_the_first_ones_stopped_and_every_one_is_counted(
    problem: Problem,
) -> None:
    seen: list[tuple[np.ndarray, object]] = []
    image = rasterize(BLADE, DEFAULT_RIG)
    rec = SimpleNamespace(member=SimpleNamespace(wire=BLADE, image=image), u=SWEEP[None])
    run = CheckRun(problem, seed=5, on_execution=lambda im, move: seen.append((im, move)))
    both = run.trials(rec, 2).extend(run.trials(rec, 3, first=2))
    assert run.executed == 5
    assert len(seen) == 5 and all(im is image for im, _ in seen)
    at_once = execute_task(
        DEFAULT_RIG, BLADE, SWEEP[:2], SWEEP[2:], PUSH, trials=5, seed=5, stream=Stream.CHECK
    )
    np.testing.assert_allclose(both.chamfers[0], at_once.chamfers)  # not the first two again
    assert len(set(np.round(both.chamfers[0], 6))) > 2  # the trials differ
    stats = both.stats()
    assert stats["verified_trials"] == [list(at_once.chamfers)]
    assert stats["verified_chamfer"] == [pytest.approx(float(at_once.chamfers.mean()))]


@pytest.mark.parametrize(("rate", "rounds"), [(0.0, 1), (1.01, 3)])
def test_the_loop_stops_only_when_the_check_passes_on_enough_trials(
    untrained_toolnet, problem: Problem, rate: float, rounds: int
) -> None:
    """Every trial ends below 1e9 px: the mean passes; a rate above 1 can never be met."""
    cfg = OptimizeConfig(mode="both", batch=4, iters=1, starts=2, verify=2, rounds=3)
    loop = LoopConfig(steps=2, success_chamfer=1e9, success_rate=rate)
    res = closed_loop(untrained_toolnet(), problem, cfg, loop)
    assert len(res.rounds) == rounds


def test_result_json_the_studio_and_fabrication_give_the_checks_one_verdict(tmp_path) -> None:
    """80 px on average but 3 of 5 trials below: every reader says the check failed."""
    from toolstudio.fabricate import verdict_of
    from toolstudio.optimize.problem import Solution
    from toolstudio.optimize.result import write_result
    from toolstudio.studio.state import RunSummary

    layout = Layout.from_dict(
        {"name": "p", "task": [{"name": "a", "start": [-0.08, 0.38], "target": [0.08, 0.38]}]}
    )
    problem = Problem.from_layout(layout)
    image = rasterize(BLADE, DEFAULT_RIG)
    trials = [20.0, 20.0, 60.0, 150.0, 150.0]
    sol = Solution(
        tool=image,
        u=SWEEP[None].copy(),
        loss=0.01,
        task_losses=np.array([0.01]),
        predictions=np.zeros((1, *image.shape), dtype=np.float32),
        iteration=0,
        index=0,
        wire=BLADE,
        stats={"verified_chamfer": [float(np.mean(trials))], "verified_trials": [trials]},
    )
    result = write_result(tmp_path / "r", problem, layout, OptimizeConfig(), sol, "test")
    assert result.verdict == "failed_check"
    assert any("3 of 5 trials below 100 px" in w for w in result.warnings)
    assert verdict_of(tmp_path / "r").value == "failed_check"  # read, never re-derived
    summary = RunSummary(tmp_path / "r", result, image, cancelled=False, seconds=1.0)
    assert summary.verdict == "failed_check" and summary.sentence == result.sentence
