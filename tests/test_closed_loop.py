"""The closed loop: executed moves become samples, fine-tuning learns them, rounds stop on success.

Real components: the pymunk rig executes the moves, a real (untrained) Tool-Net is fine-tuned.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from toolstudio import paper
from toolstudio.config import DEFAULT_RIG
from toolstudio.execute import Perturbation, execute_task
from toolstudio.imaging import blur, chamfer
from toolstudio.layout import Layout, Task
from toolstudio.optimize.closed_loop import LoopConfig, _round_line, closed_loop, fine_tune
from toolstudio.optimize.experience import Experience
from toolstudio.optimize.optimizer import OptimizeConfig, OptimizeError, Problem, optimize
from toolstudio.optimize.toolstudio_variant import FINALIST_TRIALS, VERIFY_TRIALS
from toolstudio.rig.base import MoveRecord
from toolstudio.rig.sim import render_object_image
from toolstudio.wire import Wire, rasterize

PUSH = Task("a", (-0.08, 0.38), (0.08, 0.38))
BLADE = Wire(np.array([[0.0, 0.0], [0.0, 0.2]]))
SWEEP = (np.radians([35.0, 0.0]), np.radians([-10.0, 0.0]))  # the blade pushes it to the target


MOVES: list[MoveRecord] = []


@pytest.fixture(scope="module")
def experience() -> Experience:
    exp = Experience(seed=3)
    image = rasterize(BLADE, DEFAULT_RIG)

    def record(move: MoveRecord) -> None:
        MOVES.append(move)
        exp.add(image, move)

    execute_task(
        DEFAULT_RIG,
        BLADE,
        *SWEEP,
        PUSH,
        trials=2,
        on_move=record,
        perturbation=Perturbation.nominal(),
    )
    return exp


@pytest.fixture(scope="module")
def problem() -> Problem:
    return Problem.from_layout(
        Layout.from_dict(
            {"name": "p", "task": [{"name": "a", "start": [-0.08, 0.38], "target": [0.08, 0.38]}]}
        )
    )


def test_an_executed_move_gives_the_collections_samples(experience: Experience) -> None:
    per_move = 2 * (1 + paper.C_seq)
    assert experience.moves == 2 and len(experience) == 2 * per_move
    arr = experience.arrays()
    # sample 0 is the whole move, sample 1 its mirror: images flipped left↔right, u negated
    np.testing.assert_array_equal(arr.s_initial[1], arr.s_initial[0][:, ::-1])
    np.testing.assert_allclose(arr.u[1], -arr.u[0])
    np.testing.assert_allclose(arr.u[0], np.concatenate(SWEEP), atol=1e-6)
    np.testing.assert_array_equal(arr.tools[arr.tool_key[1]], arr.tools[arr.tool_key[0]][:, ::-1])
    assert arr.changed[0]  # the blade pushed the object: a changed move, as collection counts it
    # the whole move: from the execution's first frame to its last, the target blurred
    np.testing.assert_array_equal(arr.s_initial[0], MOVES[0].images[0])
    np.testing.assert_allclose(arr.target[0], blur(MOVES[0].images[-1]), atol=1e-3)
    assert chamfer(MOVES[0].images[-1], render_object_image(DEFAULT_RIG, PUSH.target)) < 100


def test_fine_tuning_learns_the_moves_and_keeps_batchnorm_statistics(
    untrained_toolnet,
    experience: Experience,
) -> None:
    model = untrained_toolnet(seed=1)
    bn = {k: v.clone() for k, v in model.state_dict().items() if "running" in k}
    arr = experience.arrays()

    def loss() -> float:
        with torch.no_grad():
            s = torch.from_numpy(arr.s_initial).unsqueeze(1).float()
            t = torch.from_numpy(arr.tools[arr.tool_key]).unsqueeze(1).float()
            y = torch.from_numpy(arr.target.astype(np.float32)).unsqueeze(1)
            return float(torch.nn.functional.mse_loss(model(s, t, torch.from_numpy(arr.u)), y))

    before = loss()
    fine_tune(
        model,
        experience,
        LoopConfig(steps=30, epochs=100, lr=1e-3),
        np.random.default_rng(0),
        torch.device("cpu"),
    )
    assert loss() < 0.5 * before
    for k, v in model.state_dict().items():
        if k in bn:
            torch.testing.assert_close(v, bn[k])


def test_fine_tuning_runs_on_one_thread_and_restores_the_callers_threads(
    untrained_toolnet, experience: Experience
) -> None:
    """A batch of 64 on two OpenMP threads was 8× slower than on one on a busy machine."""
    model = untrained_toolnet(seed=1)
    seen: list[int] = []
    model.register_forward_hook(lambda *_: seen.append(torch.get_num_threads()))
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        fine_tune(
            model, experience, LoopConfig(steps=3), np.random.default_rng(0), torch.device("cpu")
        )
        assert seen and set(seen) == {1}
        assert torch.get_num_threads() == 2
        seen.clear()
        model.register_forward_hook(lambda *_: (_ for _ in ()).throw(RuntimeError("boom")))
        with pytest.raises(RuntimeError, match="boom"):
            fine_tune(
                model,
                experience,
                LoopConfig(steps=3),
                np.random.default_rng(0),
                torch.device("cpu"),
            )
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


def test_rounds_fine_tune_until_the_check_succeeds(untrained_toolnet, problem: Problem) -> None:
    model = untrained_toolnet(seed=2)
    weights = {k: v.clone() for k, v in model.state_dict().items()}
    seen: list[tuple[int, int]] = []
    cfg = OptimizeConfig(mode="both", batch=4, iters=2, starts=2, verify=2, rounds=3, seed=1)
    res = closed_loop(
        model,
        problem,
        cfg,
        LoopConfig(steps=5, success_chamfer=-1.0),  # never succeeds: every round runs
        callback=lambda s: seen.append((s.round, s.iteration)) and None,
    )
    assert [r.round for r in res.rounds] == [0, 1, 2]
    moves = 2 * VERIFY_TRIALS + 2 * FINALIST_TRIALS  # per round: verify 2, both confirmed
    assert [r.samples for r in res.rounds] == [
        k * moves * 2 * (1 + paper.C_seq) for k in (1, 2, 3)
    ]  # 2(1 + C_seq) samples per move
    assert [r.fine_tune_loss is not None for r in res.rounds] == [True, True, False]
    assert res.executions == 3 * moves == res.solution.stats["executions"]
    best = min(res.rounds, key=lambda r: sum(r.verified_chamfer))
    assert res.solution.stats["loop_round"] == best.round
    assert (res.model is None) == (best.round == 0)
    # one run for a watcher: iterations number on across rounds
    assert [i for _, i in seen] == list(range(3 * (cfg.iters + 1)))
    assert sorted({r for r, _ in seen}) == [0, 1, 2]
    for k, v in model.state_dict().items():  # the caller's model is never changed
        torch.testing.assert_close(v, weights[k])


def test_a_successful_check_ends_the_loop_at_once(untrained_toolnet, problem: Problem) -> None:
    cfg = OptimizeConfig(mode="both", batch=4, iters=1, starts=2, verify=2, rounds=3)
    res = closed_loop(untrained_toolnet(), problem, cfg, LoopConfig(success_chamfer=1e9))
    assert len(res.rounds) == 1 and res.model is None
    assert res.rounds[0].fine_tune_loss is None


def test_optimize_runs_the_loop_only_where_it_can_learn(
    untrained_toolnet, problem: Problem
) -> None:
    model = untrained_toolnet()
    sol = optimize(model, problem, OptimizeConfig(batch=4, iters=1, starts=2, verify=0, rounds=3))
    assert "loop" not in sol.stats  # nothing executed: nothing to learn from
    sol = optimize(model, problem, OptimizeConfig(variant="paper", batch=4, iters=1, rounds=3))
    assert "loop" not in sol.stats
    with pytest.raises(OptimizeError, match="rounds"):
        OptimizeConfig(rounds=0)
    with pytest.raises(OptimizeError, match="verify"):
        closed_loop(model, problem, OptimizeConfig(verify=0))


def test_physics_glitches_teach_nothing_but_a_flung_object_does(experience) -> None:
    exp = Experience(seed=0)
    image = rasterize(BLADE, DEFAULT_RIG)
    move = MOVES[0]  # recorded by the experience fixture
    for glitch in ("pinched", "ejected", "overlap"):
        exp.add(image, MoveRecord(move.thetas, move.images, ["contact", glitch]))
    assert exp.moves == 0 and len(exp) == 0
    # pushed out of the view: the failure the loop must learn about
    gone = MoveRecord(move.thetas, [*move.images[:-1], np.zeros_like(move.images[-1])], [])
    exp.add(image, gone)
    assert exp.moves == 1 and len(exp) == 2 * (1 + paper.C_seq)


def test_a_cancel_starts_no_check_no_fine_tuning_and_no_round(
    untrained_toolnet, problem: Problem, counted_pool
) -> None:
    cfg = OptimizeConfig(mode="both", batch=4, iters=1, starts=2, verify=2, rounds=3)
    res = closed_loop(
        untrained_toolnet(),
        problem,
        cfg,
        LoopConfig(success_chamfer=-1.0),
        should_stop=lambda: True,
        pool=counted_pool,
    )
    assert len(res.rounds) == 1 and res.rounds[0].fine_tune_loss is None
    # Cancel means stop executing: the check's 2 candidates × 2 trials are not run either,
    # here or in the trial pool's workers (never even spawned).
    assert res.solution.cancelled and res.executions == 0
    assert counted_pool.jobs == [] and counted_pool.running() == 0


def test_a_fixed_tool_image_has_nothing_to_execute_so_one_round(
    untrained_toolnet, problem: Problem
) -> None:
    cfg = OptimizeConfig(mode="trajectory", batch=4, iters=1, starts=2, verify=2, rounds=3)
    image = rasterize(BLADE, DEFAULT_RIG)
    res = closed_loop(
        untrained_toolnet(), problem, cfg, LoopConfig(success_chamfer=-1.0), tool=image
    )
    assert len(res.rounds) == 1 and res.executions == 0
    doc = json.dumps(res.to_json(), allow_nan=False)  # strict JSON: no distance is written as inf
    assert json.loads(doc)["rounds"][0]["verified_chamfer"] == [None]


def test_a_round_stopped_before_its_check_says_so() -> None:
    """Ctrl-C before the first check: no "ends at inf px after 0 executed moves"."""
    assert _round_line(0, 3, [float("inf")], 0, None, 0) == (
        "round 1/3: stopped before any answer was checked"
    )
    assert _round_line(1, 3, [42.0], 6, 0.1, 120) == (
        "round 2/3: checked answer ends at 42 px after 6 executed moves; fine-tuned on 120 samples"
    )


TWO_TASKS = Layout.from_dict(
    {
        "name": "two",
        "task": [
            {"name": "a", "start": [-0.08, 0.38], "target": [0.08, 0.38]},
            {"name": "b", "start": [0.10, 0.38], "target": [-0.04, 0.40]},
        ],
    }
)


def _loop_run(model, monkeypatch, pool) -> tuple[list, list, object]:
    """Two rounds of the closed loop on two tasks: every move heard (image, move) in order,
    the weights each fine-tuning left, and the result."""
    from toolstudio.optimize import closed_loop as loop_module

    tuned = []

    def keep_weights(model, *args, **kwargs):
        loss = fine_tune(model, *args, **kwargs)  # the real one
        tuned.append({k: v.clone() for k, v in model.state_dict().items()})
        return loss

    monkeypatch.setattr(loop_module, "fine_tune", keep_weights)
    heard: list = []
    cfg = OptimizeConfig(mode="both", batch=4, iters=1, starts=2, verify=2, rounds=2, seed=3)
    res = closed_loop(
        model, Problem.from_layout(TWO_TASKS), cfg, LoopConfig(steps=3, success_chamfer=-1.0),
        on_execution=lambda image, move: heard.append((image, move)), pool=pool,
    )  # fmt: skip
    return heard, tuned, res


def _without_wall(doc):
    """A result's JSON less its wall times (the one thing two identical runs differ in)."""
    if isinstance(doc, dict):
        return {k: _without_wall(v) for k, v in doc.items() if k != "wall_s"}
    if isinstance(doc, list):
        return [_without_wall(v) for v in doc]
    return doc


def test_the_check_over_the_trial_pool_teaches_the_loop_what_one_process_does(
    untrained_toolnet, monkeypatch, counted_pool
) -> None:
    """Each round's check through the real pool's two workers: the same moves heard in the
    same order (record by record, task by task, trial by trial), so the same experience, the
    same fine-tuned weights, the same second round and answer as one trial after another here.
    A move dropped or heard out of order changes the list compared first."""
    counted_pool.start()  # the workers load beside the run here
    here = _loop_run(untrained_toolnet(seed=4), monkeypatch, None)
    pooled = _loop_run(untrained_toolnet(seed=4), monkeypatch, counted_pool)
    # every trial of both rounds' checks ran in the workers, its moves sent back
    assert sum(j.trials for j in counted_pool.jobs) == pooled[2].executions
    assert counted_pool.jobs and all(j.record for j in counted_pool.jobs)
    (heard, tuned, res), (p_heard, p_tuned, p_res) = here, pooled
    per_round = 2 * (2 * VERIFY_TRIALS + 2 * FINALIST_TRIALS)  # trials, 2 tasks (a few infeasible)
    assert res.executions == p_res.executions == 2 * per_round
    assert len(heard) == len(p_heard) > per_round  # both rounds' moves
    for (image, move), (p_image, p_move) in zip(heard, p_heard, strict=True):
        np.testing.assert_array_equal(p_image, image)
        assert p_move.events == move.events
        np.testing.assert_array_equal(np.stack(p_move.thetas), np.stack(move.thetas))
        np.testing.assert_array_equal(np.stack(p_move.images), np.stack(move.images))
        np.testing.assert_array_equal(np.stack(p_move.positions), np.stack(move.positions))
    assert len(tuned) == len(p_tuned) == 1  # after round 1, not after the last
    for k, v in tuned[0].items():
        torch.testing.assert_close(p_tuned[0][k], v, rtol=0, atol=0)
    sol, p_sol = res.solution, p_res.solution
    np.testing.assert_array_equal(p_sol.tool, sol.tool)
    np.testing.assert_array_equal(p_sol.u, sol.u)
    assert json.dumps(_without_wall(p_res.to_json())) == json.dumps(_without_wall(res.to_json()))
    assert p_sol.stats["verified_trials"] == sol.stats["verified_trials"]
    stats = json.dumps(_without_wall(sol.stats), default=str, sort_keys=True)
    assert json.dumps(_without_wall(p_sol.stats), default=str, sort_keys=True) == stats
    assert p_sol.history == sol.history
