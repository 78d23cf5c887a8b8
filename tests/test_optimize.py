"""The optimisation phase: objective, selection, modes, multi-task, callback, reach, variants, CLI.

Mechanics are tested on a real ToolNet with fixed random weights (they do not depend on training);
that the optimiser actually improves a trained model's prediction is tested with the shipped model.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from readme_check import assert_self_describing
from toolnet_fixtures import ONE, TWO

from toolstudio.checkpoint import save_checkpoint, shipped_model_path
from toolstudio.cli import main
from toolstudio.config import DEFAULT_RIG
from toolstudio.layout import Layout
from toolstudio.model import ToolNet
from toolstudio.optimize.chain import mutate, random_chain
from toolstudio.optimize.objective import Objective, frozen_eval
from toolstudio.optimize.optimizer import (
    OptimizeConfig,
    OptimizeError,
    Problem,
    judge,
    optimize,
)
from toolstudio.optimize.pixels import optimize_tool
from toolstudio.optimize.reach import check_task
from toolstudio.optimize.state import IterationState
from toolstudio.optimize.toolstudio_variant import FINALIST_TRIALS, VERIFY_TRIALS
from toolstudio.results import OptimizeResult
from toolstudio.wire import Wire, rasterize

LAYOUTS = Path(__file__).resolve().parents[1] / "layouts"


@pytest.fixture(scope="module")
def model(untrained_toolnet) -> ToolNet:
    return untrained_toolnet(0)


@pytest.fixture(scope="module")
def one() -> Problem:
    return Problem.from_layout(Layout.from_dict(ONE))


@pytest.fixture(scope="module")
def two() -> Problem:
    return Problem.from_layout(Layout.from_dict(TWO))


class Keep:
    """A callback that copies what it is shown (the state's arrays are the optimiser's own)."""

    def __init__(self, stop_at: int | None = None) -> None:
        self.states: list[IterationState] = []
        self.stop_at = stop_at

    def __call__(self, s: IterationState) -> bool:
        self.states.append(
            IterationState(
                s.iteration,
                s.iterations,
                s.tools.copy(),
                s.u.copy(),
                s.losses.copy(),
                s.predictions.copy(),
                s.best,
                s.task_names,
            )
        )
        return self.stop_at is not None and s.iteration >= self.stop_at


def test_objective_shapes_and_finite_gradients_to_t_and_u(model, two) -> None:
    obj = Objective(model, two.images)
    t = torch.rand(5, 64, 64, requires_grad=True)
    u = (torch.rand(5, 2, 4) - 0.5).requires_grad_(True)
    with frozen_eval(model):
        pred = obj.predict(obj.encode_tools(t), u)
        losses = obj.task_losses(pred)
        losses.sum().backward()
    assert pred.shape == (5, 2, 64, 64) and losses.shape == (5, 2)
    for g in (t.grad, u.grad):
        assert g is not None and torch.isfinite(g).all() and g.abs().sum() > 0
    # no weight gradients were computed, and the model's flags are restored
    assert all(p.grad is None for p in model.parameters())
    assert all(p.requires_grad for p in model.parameters())
    # the split forward equals the model's own forward
    with torch.no_grad():
        s = torch.as_tensor(two.images.s_current[1], dtype=torch.float32)[None, None]
        direct = model(s, t[:1, None].detach(), u[:1, 1].detach())
    torch.testing.assert_close(pred[0, 1].detach(), direct[0, 0], atol=1e-5, rtol=1e-4)


def test_paper_answer_is_the_minimum_over_all_iterations_and_members(model, one) -> None:
    keep = Keep()
    cfg = OptimizeConfig(mode="both", variant="paper", batch=6, iters=8, seed=3)
    sol = optimize(model, one, cfg, callback=keep)
    assert [s.iteration for s in keep.states] == list(range(9))
    losses = np.stack([s.losses for s in keep.states])  # (iters + 1, B)
    it, k = np.unravel_index(np.argmin(losses), losses.shape)
    assert sol.loss == pytest.approx(losses.min())
    assert (sol.iteration, sol.index) == (it, k)
    np.testing.assert_array_equal(sol.tool, keep.states[it].tools[k])
    np.testing.assert_allclose(sol.u, keep.states[it].u[k], atol=1e-6)
    # each Algorithm-2 iteration changes at most C_add + C_del pixels per candidate
    for a, b in zip(keep.states, keep.states[1:], strict=False):
        assert np.all((a.tools != b.tools).sum(axis=(1, 2)) <= 20)


def test_modes_keep_the_fixed_part_fixed(model, one) -> None:
    wire = Wire(np.array([[0.0, 0.0], [0.0, 0.2]]))
    keep = Keep()
    cfg = OptimizeConfig(mode="trajectory", variant="paper", batch=4, iters=3)
    sol = optimize(model, one, cfg, tool=wire, callback=keep)
    for s in keep.states:
        assert np.all(s.tools == rasterize(wire, DEFAULT_RIG))
    assert sol.wire is wire
    u = np.radians([[-30.0, 0.0, 20.0, 0.0]])
    keep = Keep()
    cfg = OptimizeConfig(mode="tool", variant="paper", batch=4, iters=3)
    optimize(model, one, cfg, trajectory=u, callback=keep)
    for s in keep.states:
        np.testing.assert_allclose(s.u, np.broadcast_to(u, s.u.shape), atol=1e-6)
    assert not np.array_equal(keep.states[0].tools, keep.states[-1].tools)
    with pytest.raises(OptimizeError, match="needs a tool"):
        optimize(model, one, OptimizeConfig(mode="trajectory"))
    with pytest.raises(OptimizeError, match="joint limits"):
        optimize(model, one, OptimizeConfig(mode="tool"), trajectory=np.array([2.0, 0, 0, 0]))


def test_multi_task_shares_the_tool_and_sums_the_gradients(model, two) -> None:
    keep = Keep()
    cfg = OptimizeConfig(mode="both", variant="paper", batch=3, iters=1, seed=1)
    sol = optimize(model, two, cfg, callback=keep)
    first, second = keep.states
    assert first.tools.shape == (3, 64, 64) and first.u.shape == (3, 2, 4)
    assert sol.u.shape == (2, 4) and sol.predictions.shape == (2, 64, 64)
    # redo the tool update by hand: Algorithm 2 on the gradient of L_a + L_b
    obj = Objective(model, two.images)
    t = torch.as_tensor(first.tools, dtype=torch.float32).requires_grad_(True)
    u = torch.as_tensor(first.u, dtype=torch.float32)
    with frozen_eval(model):
        per_task = obj.task_losses(obj.predict(obj.encode_tools(t), u))
        (g_a,) = torch.autograd.grad(per_task[:, 0].sum(), t, retain_graph=True)
        (g_b,) = torch.autograd.grad(per_task[:, 1].sum(), t)
    np.testing.assert_allclose(first.losses, per_task.detach().sum(1).numpy(), rtol=1e-5)
    expected = optimize_tool(t.detach(), g_a + g_b).numpy().astype(np.uint8)
    assert (expected != second.tools).sum() <= 2  # float summation order may flip a tie


def test_the_callback_can_cancel(model, one) -> None:
    for variant in ("paper", "toolstudio"):
        keep = Keep(stop_at=2)
        cfg = OptimizeConfig(mode="both", variant=variant, batch=4, iters=20, verify=0)
        sol = optimize(model, one, cfg, callback=keep)
        assert [s.iteration for s in keep.states] == [0, 1, 2]
        assert sol.cancelled and sol.stats["iterations_run"] == 2


def test_chains_stay_manufacturable_under_mutation() -> None:
    rng = np.random.default_rng(0)
    tc = DEFAULT_RIG.tool
    for _ in range(30):
        c = random_chain(rng, DEFAULT_RIG)
        for _ in range(10):
            c = mutate(c, rng, DEFAULT_RIG)
            c.wire(DEFAULT_RIG).check_fits(DEFAULT_RIG)
            assert min(c.lengths) >= tc.min_straight - 1e-12
            assert c.length <= tc.max_length + 1e-9
            assert all(abs(a) <= tc.max_bend_angle + 1e-12 for a in c.turns)


def test_toolstudio_candidates_are_wires_and_the_answer_starts_clear(model, two) -> None:
    keep = Keep()
    cfg = OptimizeConfig(mode="both", batch=8, iters=4, starts=2, verify=2, seed=2)
    sol = optimize(model, two, cfg, callback=keep)
    assert sol.wire is not None
    np.testing.assert_array_equal(sol.tool, rasterize(sol.wire, DEFAULT_RIG))
    rounds = len(sol.stats["loop"]["rounds"])  # the closed loop ran 1 to `rounds` rounds
    assert 1 <= rounds <= cfg.rounds
    per_round = 2 * (2 * VERIFY_TRIALS + 2 * FINALIST_TRIALS)  # tasks × (verify + confirm) trials
    assert sol.stats["executions"] == rounds * per_round
    assert [len(t) for t in sol.stats["verified_trials"]] == [VERIFY_TRIALS + FINALIST_TRIALS] * 2
    for s in keep.states:
        assert s.tools.shape == (8, 64, 64) and s.u.shape == (8, 2, 4)
    results = judge(two, sol)
    assert all(r.feasible for r in results)


def test_reachability_flags_a_target_no_tool_can_reach() -> None:
    far = Layout.load(LAYOUTS / "reach-far.toml")
    r = check_task(far.rig, far.tasks[0])
    assert not r.reachable and "radial" in r.reason
    assert r.max_radial_carry == pytest.approx(0.12, abs=0.01)
    lateral = Layout.load(LAYOUTS / "push-lateral.toml")
    assert check_task(lateral.rig, lateral.tasks[0]).reachable
    for path in LAYOUTS.rglob("*.toml"):  # every shipped layout loads, known failures too
        Layout.load(path)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory, model) -> Path:
    path = tmp_path_factory.mktemp("model") / "random.pt"
    return save_checkpoint(path, model, DEFAULT_RIG, {"note": "random weights, for the CLI test"})


def test_cli_writes_a_well_formed_result(tmp_path, checkpoint) -> None:
    """A reachable layout (an out-of-reach one is refused without a tool: test_reach_refusal)."""
    out = tmp_path / "res"
    layout = LAYOUTS / "push-lateral.toml"
    code = main(
        [
            "optimize",
            str(layout),
            "--variant",
            "paper",
            "--batch",
            "3",
            "--iters",
            "2",
            "--model",
            str(checkpoint),
            "--out",
            str(out),
            "--allow-failure",
        ]
    )
    assert code == 0  # random weights: any verdict, and --allow-failure
    data = json.loads((out / "result.json").read_text())
    assert data["verdict"] in ("success", "failed_check")
    for key in ("mode", "tool_image", "tasks", "variant", "warnings"):
        assert key in data
    task = data["tasks"][0]
    for key in ("name", "theta_start", "theta_end", "loss", "predicted_chamfer"):
        assert key in task
    assert len(task["theta_start"]) == 2 and len(task["theta_end"]) == 2
    assert task["reachable"] is True and task["nearest_target"] is None
    res = OptimizeResult.load(out)
    assert res.tool(out).shape == (64, 64)
    assert (out / "task-a.png").exists()
    # recorded by default, into the result directory, and nothing left beside it
    from rerun.chunk import RrdReader

    from toolstudio.record import blueprint

    store = RrdReader(out / "recording.rrd").stream().collect()
    tools = store.reader(index="iteration", contents=blueprint.BEST_TOOL).to_arrow_table()
    assert tools.column("iteration").to_pylist() == [0, 1, 2]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["res"]
    # The directory says what it is: the verdict first, the command recorded, every file.
    command = f"toolstudio optimize {layout} --variant paper --batch 3 --iters 2 --model "
    command += f"{checkpoint} --out {out} --allow-failure"
    assert data["extra"]["command"] == command
    assert (out / "README.md").read_text().startswith(f"# {data['verdict_text']}\n")
    assert_self_describing(out, command)


def test_cli_toolstudio_writes_the_wire_and_refuses_bad_input(tmp_path, checkpoint) -> None:
    out = tmp_path / "ts"
    args = ["optimize", str(LAYOUTS / "push-lateral.toml"), "--batch", "4", "--iters", "2"]
    run = [*args, "--verify", "1", "--rounds", "2", "--allow-failure"]  # random weights
    assert main([*run, "--model", str(checkpoint), "--out", str(out), "--no-record"]) == 0
    assert not (out / "recording.rrd").exists()
    res = OptimizeResult.load(out)
    assert res.variant == "toolstudio" and res.wire == "wire.json"
    wire = Wire.load(out / "wire.json")
    wire.check_fits(DEFAULT_RIG)
    assert main([*args, "--mode", "tool", "--out", str(tmp_path / "x")]) == 2
    bad = ["--mode", "tool", "--trajectory", "1,2,3", "--out", str(tmp_path / "y")]
    assert main([*args, *bad, "--model", str(checkpoint)]) == 2


@pytest.mark.skipif(not shipped_model_path().exists(), reason="no shipped model yet")
def test_with_the_shipped_model_the_optimizer_lowers_l_and_the_predicted_chamfer(one) -> None:
    from toolstudio.checkpoint import load_model

    trained, _ = load_model(None, rig=DEFAULT_RIG)
    for variant in ("paper", "toolstudio"):
        keep = Keep()
        cfg = OptimizeConfig(mode="both", variant=variant, batch=8, iters=10, verify=0)
        sol = optimize(trained, one, cfg, callback=keep)
        first = keep.states[0]
        k0 = int(np.argmin(first.losses))
        assert sol.loss < first.losses.min() if variant == "paper" else sol.loss <= first.losses[k0]
        from toolstudio.optimize.objective import predicted_chamfer

        im = one.images
        before = predicted_chamfer(first.predictions[k0, 0], im.s_current[0], im.s_target[0])
        after = judge(one, sol)[0].predicted_chamfer
        assert after < before


def test_a_prediction_that_loses_the_object_pays_and_a_moved_one_does_not(model, one) -> None:
    obj = Objective(model, one.images)
    target = torch.as_tensor(one.images.target_blur)  # (1, H, W)
    moved = torch.roll(target, shifts=10, dims=-1)  # same mass elsewhere: the MSE's business
    half = target * 0.5
    empty = torch.zeros_like(target)
    preds = torch.stack([target, moved, half, empty])  # (4, 1, H, W)
    lost = obj.lost_object(preds)[:, 0]
    assert lost[0] == pytest.approx(0, abs=1e-6) and lost[1] == pytest.approx(0, abs=1e-6)
    assert lost[2] == pytest.approx(0.25, rel=1e-4) and lost[3] == pytest.approx(1.0)
    # why it exists: against the blurred target an empty image beats the object left in place
    in_place = torch.as_tensor(one.images.s_current, dtype=torch.float32)
    mse = obj.task_losses(torch.stack([in_place, empty]))[:, 0]
    assert mse[1] < mse[0]


def test_keep_object_leaves_the_paper_variant_exactly_as_written(model, one) -> None:
    runs = [
        optimize(model, one, OptimizeConfig(variant="paper", batch=3, iters=2, keep_object=w))
        for w in (0.0, 5.0)
    ]
    assert np.array_equal(runs[0].tool, runs[1].tool) and np.allclose(runs[0].u, runs[1].u)
    assert runs[0].loss == runs[1].loss


def test_a_given_trajectory_is_one_start_of_a_trajectory_run(model, one) -> None:
    """Mode trajectory takes a given u as an initial guess (toolstudio: its first start)."""
    from toolstudio.optimize.toolstudio_variant import _fixed_member

    wire = Wire(np.array([[0.0, 0.0], [0.0, 0.2]]))
    guess = np.radians([[30.0, 0.0, -10.0, 0.0]])
    cfg = OptimizeConfig(mode="trajectory", batch=8, iters=1, starts=3, verify=0)
    m = _fixed_member(np.random.default_rng(0), one, cfg, wire, 3, guess)
    assert m.u.shape == (3, 1, 4)
    np.testing.assert_allclose(m.u[0], guess)
    assert not np.allclose(m.u[1], guess)  # the other starts are drawn as usual
    sol = optimize(model, one, cfg, tool=wire, trajectory=guess)
    assert sol.u.shape == (1, 4) and sol.wire is wire


def test_the_check_of_a_trajectory_run_executes_the_given_move_as_it_came(model, one) -> None:
    """The evaluation re-optimises a fabricated wire's move from the one its check executed:
    that move is checked again unrefined, whatever the model now scores it."""
    wire = Wire(np.array([[0.0, 0.0], [0.0, 0.2]]))
    guess = np.radians([[30.0, 0.0, -10.0, 0.0]])
    cfg = OptimizeConfig(mode="trajectory", batch=8, iters=3, starts=3, verify=2, rounds=1)
    sol = optimize(model, one, cfg, tool=wire, trajectory=guess)
    assert len(sol.checked) == 2
    np.testing.assert_allclose(sol.checked[0].u, guess)  # checked first, unrefined
    assert not np.allclose(sol.checked[1].u, guess)
    per_task = VERIFY_TRIALS * 2 + FINALIST_TRIALS * 2
    assert sol.stats["executions"] == per_task
