"""A verdict with a number: decided on confirmation trials that chose nothing, stated with its
Wilson interval in the same words everywhere, over the robust perturbation model.

Real components: the pymunk world for every trial, the run service with the shipped model, the
CLI's `main`.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from toolstudio.cli import main
from toolstudio.config import RigConfig
from toolstudio.execute import Perturbation, Stream, draw_trial, execute_task, hand_bent
from toolstudio.layout import Layout, Task
from toolstudio.optimize.chain import Chain
from toolstudio.results import (
    CONFIRM_SUCCESS_RATE,
    FAILED_CHECK,
    SUCCESS,
    Confirmation,
    ConfirmationRun,
    OptimizeResult,
    wilson_interval,
)
from toolstudio.rig.base import ObjectVariation
from toolstudio.rig.sim import SimRig
from toolstudio.run import RunSettings, run_layout

RIG = RigConfig()
ROOT = Path(__file__).resolve().parents[1]
LATERAL = ROOT / "layouts" / "push-lateral.toml"
HOOK = Chain(0.0, (0.12, 0.05), (np.radians(-90),))
PUSH = Task("a", (0.1, 0.3), (0.0, 0.3))
SWEEP = np.radians([40.0, 10.0, -10.0, -10.0])


@pytest.mark.parametrize(
    ("k", "n", "interval"),
    [(5, 5, (65, 100)), (4, 5, (44, 95)), (10, 10, (79, 100)), (9, 10, (65, 98)),
     (8, 10, (54, 93)), (18, 20, (74, 97)), (12, 20, (42, 76)), (0, 10, (0, 21))],
)  # fmt: skip
def test_the_interval_is_wilsons_at_90_percent(k: int, n: int, interval) -> None:
    lo, hi = wilson_interval(k, n)
    assert (round(100 * lo), round(100 * hi)) == interval


def test_a_confirmation_says_its_rate_in_one_wording() -> None:
    c = Confirmation((10.0,) * 9 + (150.0,))
    assert c.successes == 9 and c.rate == 0.9 and c.passed()
    assert c.describe() == "9 of 10 confirmation trials (90 %, 65–98 %)"
    assert not Confirmation((10.0,) * 7 + (150.0,) * 3).passed()  # 70 % < CONFIRM_SUCCESS_RATE
    assert Confirmation((10.0,) * 8 + (150.0,) * 2).passed(CONFIRM_SUCCESS_RATE)
    assert not Confirmation(()).passed()


def test_the_streams_never_share_a_draw() -> None:
    """The check (its seed + 7919, stream CHECK) and the confirmation and Execute (the run's
    seed) draw different worlds for every seed and trial number."""
    wire = HOOK.wire(RIG)
    p = Perturbation()

    def starts(seed: int, stream: Stream) -> set[tuple[float, float]]:
        return {
            draw_trial(
                p, np.random.default_rng([seed, int(stream), k]), PUSH.start, wire, RIG
            ).start
            for k in range(20)
        }

    for seed in range(5):
        check = starts(seed + 7919, Stream.CHECK) | starts(seed, Stream.CHECK)
        confirm, execute = starts(seed, Stream.CONFIRM), starts(seed, Stream.EXECUTE)
        assert not check & confirm and not check & execute and not confirm & execute


def test_each_term_of_the_perturbation_is_applied_and_seeded() -> None:
    wire = HOOK.wire(RIG)
    nothing = Perturbation(0.0, 0.0, (1.0, 1.0), 0.0, 0.0, 0.0, 0.0, 0.0)

    def draw(**term):
        return draw_trial(replace(nothing, **term), np.random.default_rng(3), PUSH.start, wire, RIG)

    base = draw()
    assert base.start == PUSH.start and base.variation == ObjectVariation()
    assert base.wire is wire and base.theta_offset == (0.0, 0.0)
    assert np.hypot(*np.subtract(draw(position=0.005).start, PUSH.start)) <= 0.005
    v = draw(friction=0.4).variation
    assert v.table_mu != v.contact_mu and all(0.6 <= f <= 1.4 for f in (v.table_mu, v.contact_mu))
    assert 0.7 <= draw(mass=(0.7, 1.5)).variation.mass <= 1.5
    assert 0.9 <= draw(diameter=0.1).variation.diameter <= 1.1
    assert max(map(abs, draw(tracking_deg=0.5).theta_offset)) <= np.radians(0.5)
    for term in ({"bend_deg": 4.0}, {"straight_mm": 2.0}, {"springback": 0.05}):
        bent = draw(**term).wire
        assert bent is not wire and bent.corners is not None
        assert not np.array_equal(bent.corners, wire.corners)
    bent = draw(bend_deg=4.0).wire  # the bend off by at most 4°
    turn = np.diff(np.arctan2(*np.diff(bent.corners, axis=0).T[::-1]))
    assert abs(abs(np.degrees(turn[0])) - 90) <= 4.0 + 1e-6
    # the same seed draws the same trial
    full = Perturbation()
    a, b = (draw_trial(full, np.random.default_rng(7), PUSH.start, wire, RIG) for _ in range(2))
    assert a.start == b.start and a.variation == b.variation and a.theta_offset == b.theta_offset
    np.testing.assert_array_equal(a.wire.points, b.wire.points)
    # a wire with no bend plan is not bent
    assert hand_bent(type(wire)(wire.points), full, np.random.default_rng(0), RIG).corners is None


def test_a_varied_object_is_simulated_and_seen_as_it_is() -> None:
    rig = SimRig(RIG)
    rig.place_object((0.0, 0.3), variation=ObjectVariation(diameter=1.1))
    big = int(rig.task_image().sum())
    rig.place_object((0.0, 0.3))
    assert big > int(rig.task_image().sum())  # drawn its size, not the nominal one
    # a heavier, grippier object on a slipperier table goes elsewhere under the same push
    ends = []
    for variation in (ObjectVariation(), ObjectVariation(0.6, 1.4, 1.5, 1.0)):
        rig = SimRig(RIG)
        rig.attach_tool(HOOK.wire(RIG))
        rig.go_to(SWEEP[:2])
        rig.place_object(PUSH.start, variation=variation)
        rig.move(SWEEP[2:])
        ends.append(rig.object_position())
    assert not np.allclose(ends[0], ends[1])


def test_the_confirmation_decides_whatever_the_check_said(tmp_path: Path) -> None:
    """A run whose check passed but whose made wire fails its confirmation is failed_check."""
    from toolstudio.optimize.result import write_result
    from toolstudio.run.confirm import confirm, fabricate_solution

    layout = Layout.load(LATERAL)
    outcome = run_layout(layout, RunSettings(batch=4, iters=3, seed=1, rounds=1))
    sol, problem = outcome.solution, outcome.problem
    config = RunSettings(batch=4, iters=3, seed=1, rounds=1).optimize_config("cpu")
    made = fabricate_solution(sol, layout)
    good = confirm(sol, problem, made, outcome.reach, 10, 1)
    assert good.tasks is not None and len(good.tasks[0].chamfers) == 10
    # the confirmation's trials are the made wire's on its own stream, not the check's
    th_s, th_e = sol.theta(0)
    task = layout.tasks[0]

    def trials(stream: Stream) -> list[float]:
        ex = execute_task(RIG, made.wire, th_s, th_e, task, 10, seed=1, stream=stream)
        return list(ex.chamfers)

    assert list(good.tasks[0].chamfers) == trials(Stream.CONFIRM)
    assert list(good.tasks[0].chamfers) != trials(Stream.CHECK)
    missed = ConfirmationRun((Confirmation((150.0,) * 7 + (10.0,) * 3),), None, good.settings)
    checked = sol.stats["verified_chamfer"][0]
    result = write_result(tmp_path / "r", problem, layout, config, sol, "m", confirmation=missed)
    assert checked < 100 and result.verdict == FAILED_CHECK
    assert result.verdict_text == "failed_check: 3 of 10 confirmation trials (30 %, 13–56 %)"
    assert any("failed its confirmation" in w for w in result.warnings)
    # recorded per task and for the run: the trials, the rate, the interval, how it was drawn
    data = json.loads((tmp_path / "r" / "result.json").read_text())
    task = data["tasks"][0]
    assert task["confirmation_trials"] == [150.0] * 7 + [10.0] * 3
    assert task["success_rate"] == 0.3 and task["success_interval"] == pytest.approx(
        [0.13, 0.56], abs=0.005
    )
    assert data["confirmation"]["perturbation"] == Perturbation().to_json()
    assert data["confirmation"]["stream"] == "confirm" and data["confirmation"]["trials"] == 10


def test_the_verdicts_words_are_the_same_in_the_cli_result_script_and_studio(
    tmp_path: Path, capsys
) -> None:
    from toolstudio.studio.controller import StudioController

    small = ["--batch", "4", "--iters", "3", "--seed", "1", "--rounds", "1", "--device", "cpu"]
    assert main(["optimize", str(LATERAL), *small, "--out", str(tmp_path / "cli")]) == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    result = OptimizeResult.load(tmp_path / "cli")
    assert result.verdict == SUCCESS
    assert last == f"verdict: {result.verdict_text}"
    assert result.verdict_text.startswith("success: ") and "confirmation trials (" in last

    with StudioController(layout=LATERAL, recordings_dir=tmp_path / "s", record=False) as studio:
        studio.set_settings(batch=4, iterations=3, seed=1, rounds=1)
        run = studio.optimize()
    assert run.sentence == result.verdict_text and run.verdict == result.verdict

    script = tmp_path / "run.toml"
    script.write_text(
        f'[studio]\nlayout = "{LATERAL}"\n\n[[step]]\naction = "settings"\n'
        'batch = 4\niterations = 3\nseed = 1\nrounds = 1\n\n[[step]]\naction = "optimize"\n'
    )
    summary = tmp_path / "summary.json"
    args = ["script", str(script), "--no-record", "--summary", str(summary)]
    assert main([*args, "--output-dir", str(tmp_path), "--recordings", str(tmp_path / "x")]) == 0
    assert capsys.readouterr().out.strip().splitlines()[-1] == last
    step = json.loads(summary.read_text())["steps"][1]
    assert step["verdict_text"] == result.verdict_text


@pytest.mark.parametrize(
    ("reachable", "passed", "cancelled", "verdict"),
    [
        ([False], [False], True, "cancelled"),  # cancelled wins: the answer is only the best so far
        ([False], [True], False, "out_of_reach"),  # then out of reach, whatever the trials say
        ([True, True], [True, False], False, "failed_check"),  # every task must be confirmed
        ([True, True], [True, True], False, "success"),
    ],
)
def test_the_verdicts_precedence(reachable, passed, cancelled, verdict) -> None:
    from toolstudio.results import verdict_of

    assert verdict_of(reachable, passed, cancelled) == verdict


def test_no_confirmation_trials_say_nothing_and_pass_nothing() -> None:
    """Zero trials: the interval is all of 0..1, the rate 0 and the task not confirmed."""
    assert wilson_interval(0, 0) == (0.0, 1.0)
    none = Confirmation(())
    assert none.rate == 0.0 and not none.passed()
    assert none.describe() == "0 of 0 confirmation trials (0 %, 0–100 %)"
