"""Worlds the model never saw: world files, the shipped worlds, and a run executed in one.

Real components: the TOML files shipped in the package, the CLI's `main`, the run service with
the shipped model, and the pymunk world built from each world's rig.
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from toolstudio.cli import main
from toolstudio.config import DEFAULT_RIG, RigConfig
from toolstudio.execute import Perturbation, execute_task
from toolstudio.geometry import task_frame
from toolstudio.layout import Layout, Task
from toolstudio.optimize.chain import Chain
from toolstudio.results import OptimizeResult
from toolstudio.rig.base import RigErrors
from toolstudio.rig.sim import SimRig
from toolstudio.run import RunSettings, run_layout
from toolstudio.world import WorldError, load_world, shipped_worlds, world_from_dict

ROOT = Path(__file__).resolve().parents[1]
LATERAL = ROOT / "layouts" / "push-lateral.toml"
HOOK = Chain(0.0, (0.12, 0.05), (np.radians(-90),))
PUSH = Task("a", (0.1, 0.3), (0.0, 0.3))
SWEEP = np.radians([40.0, 10.0, -10.0, -10.0])
FAR = np.radians([40.0, 10.0, -30.0, -10.0])  # the hook pushes the object ≈ 10 cm
NOTHING = Perturbation(0.0, 0.0, (1.0, 1.0), 0.0, 0.0, 0.0, 0.0, 0.0)
PX = task_frame(DEFAULT_RIG).pixel_size[0]  # 7.8125 mm: a task image's pixel
CENTRE = (0.0, 0.25)  # the workspace's centre, on a pixel corner of the task image


def _square(side: float) -> RigConfig:
    return world_from_dict({"object": {"shape": "square", "side": side}}, DEFAULT_RIG).rig


def _bbox(image: np.ndarray) -> tuple[int, int, int, int]:
    rows, cols = np.nonzero(image)
    return int(rows.min()), int(rows.max()), int(cols.min()), int(cols.max())


def test_the_shipped_worlds_load_and_each_differs_from_the_simulator() -> None:
    names = shipped_worlds()
    assert len(names) >= 6
    for name in names:
        try:
            world = load_world(name, DEFAULT_RIG)
        except WorldError as exc:  # a second engine that is not installed (`.[test]` alone)
            assert importlib.util.find_spec("mujoco") is None and "pip install" in str(exc)
            continue
        assert world.name == name and world.description
        differs = world.rig != DEFAULT_RIG or world.perturbation != Perturbation()
        assert differs or world.engine != "pymunk", name
    slippery = load_world("slippery", DEFAULT_RIG)
    assert slippery.rig.object.table_mu == 0.26 and slippery.rig.object.diameter == 0.044
    assert slippery.rig.arm == DEFAULT_RIG.arm  # what a world leaves out is the layout's
    hand = load_world("hand-bent", DEFAULT_RIG)
    assert hand.rig == DEFAULT_RIG and hand.perturbation.bend_deg == 8.0


@pytest.mark.parametrize(
    ("text", "words"),
    [
        ("[object]\nfriction = 0.3\n", "unknown key(s) friction"),
        ("[errors]\nbend = 3.0\n", "[errors] has unknown key(s) bend"),
        ("colour = 'red'\n", "unknown key(s) colour"),
        ("[object]\nmass = -0.01\n", "mass must be positive"),
        ("[object]\nmass = 'heavy'\n", "object.mass"),
        ("[errors]\nbend_deg = nan\n", "bend_deg must be a finite number"),
        ("[errors]\nmass = [1.5]\n", "mass must be two factors"),
        ("[errors]\nfriction = 1.5\n", "friction and diameter < 1"),
        ("object = 3\n", "[object] must be a table"),
        ("[object]\nshape = 'triangle'\n", "object.shape: expected one of circle, square"),
        ("[object]\nshape = 'square'\nside = -0.04\n", "object.side must be positive"),
        ("[object]\nshape = 'square'\nside = nan\n", "object.side: expected a number"),
        ("[object]\nside = 0.04\n", 'side of a square object; add shape = "square"'),
        ("[errors]\ncamera_offset_mm = 3.0\n", "camera_offset_mm must be two numbers"),
        ("[errors]\ncamera_offset_mm = [80.0, 0.0]\n", "camera offset must be within 50 mm"),
        ("[errors]\ncamera_rotation_deg = nan\n", "camera_rotation_deg must be a finite"),
        ("[errors]\nbacklash_deg = -1.0\n", "backlash must be in [0°, 10°)"),
        ("[errors]\nbacklash = 1.0\n", "[errors] has unknown key(s) backlash"),
    ],
)
def test_a_bad_world_file_is_one_line_and_exit_2(tmp_path: Path, capsys, text, words) -> None:
    world = tmp_path / "w.toml"
    world.write_text(text)
    with pytest.raises(WorldError, match=None) as err:
        load_world(world, DEFAULT_RIG)
    assert words in str(err.value)
    out = tmp_path / "out"
    assert main(["optimize", str(LATERAL), "--world", str(world), "--out", str(out)]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and words in lines[0] and not out.exists()


def test_a_world_file_sets_the_errors_in_the_units_it_names() -> None:
    world = world_from_dict(
        {"errors": {"placement_mm": 2.0, "bend_deg": 3.0, "mass": [0.9, 1.1]}}, DEFAULT_RIG
    )
    assert world.perturbation.position == pytest.approx(0.002)
    assert world.perturbation.mass == (0.9, 1.1) and world.perturbation.bend_deg == 3.0
    assert world.perturbation.friction == Perturbation().friction  # the rest: the robust model


def test_a_world_changes_what_the_same_push_does() -> None:
    nothing = Perturbation(0.0, 0.0, (1.0, 1.0), 0.0, 0.0, 0.0, 0.0, 0.0)
    wire = HOOK.wire(DEFAULT_RIG)
    finals = {}
    for name in ("slippery", "sticky", None):
        rig = DEFAULT_RIG if name is None else load_world(name, DEFAULT_RIG).rig
        ex = execute_task(rig, wire, SWEEP[:2], SWEEP[2:], PUSH, 1, perturbation=nothing)
        finals[name] = ex.trials[0].final_xy
    assert not np.allclose(finals["slippery"], finals[None])
    assert not np.allclose(finals["sticky"], finals[None])


def test_the_model_is_used_in_a_world_it_was_not_trained_for(tmp_path: Path, capsys) -> None:
    """No refusal: the run is made in the world, and its verdict and record say so."""
    layout = Layout.load(LATERAL)
    world = load_world("slippery", layout.rig)
    seen: list = []
    settings = RunSettings(batch=4, iters=3, seed=1, rounds=1, world=world)
    outcome = run_layout(
        layout, settings, tmp_path / "run", on_execution=lambda _t, move: seen.append(move)
    )
    assert seen and outcome.result.tasks[0].confirmation_trials is not None
    data = json.loads((tmp_path / "run" / "result.json").read_text())
    assert data["confirmation"]["world"]["name"] == "slippery"
    assert data["confirmation"]["world"]["rig"]["object"]["table_mu"] == 0.26
    assert data["extra"]["config"]["world_rig"]["object"]["table_mu"] == 0.26
    assert OptimizeResult.load(tmp_path / "run").rig_config() == layout.rig  # the model's rig
    # the confirmation really ran in the world: its trials are the world's, not the simulator's
    from toolstudio.execute import Stream
    from toolstudio.run.confirm import fabricate_solution

    made = fabricate_solution(outcome.solution, layout)
    th_s, th_e = outcome.solution.theta(0)
    task = layout.tasks[0]

    def trials(rig, perturbation) -> list[float]:
        ex = execute_task(
            rig, made.wire, th_s, th_e, task, 10, 1, perturbation, stream=Stream.CONFIRM
        )
        return list(ex.chamfers)

    stated = data["tasks"][0]["confirmation_trials"]
    assert stated == trials(world.rig, world.perturbation)
    assert stated != trials(layout.rig, Perturbation())
    # execute in the same world: the record names it
    args = ["execute", str(tmp_path / "run"), "--trials", "2", "--world", "slippery"]
    assert main([*args, "--allow-failure"]) == 0
    record = json.loads((tmp_path / "run" / "execution.json").read_text())
    assert record["world"]["name"] == "slippery"
    assert record["perturbation"] == world.perturbation.to_json()


def test_an_evaluation_in_a_world_runs_every_method_there(tmp_path: Path) -> None:
    from toolstudio.evaluate.protocol import reexecute_entry

    out = tmp_path / "eval"
    argv = ["evaluate", str(LATERAL), "--random-tools", "1", "--trials", "2", "--iters", "2"]
    argv += ["--batch", "4", "--rounds", "1", "--oracle-budget", "0", "--device", "cpu"]
    assert main([*argv, "--world", "sticky", "--allow-failure", "--out", str(out)]) == 0
    doc = json.loads((out / "evaluate.json").read_text())
    assert doc["world"]["name"] == "sticky"
    (task,) = doc["tasks"]
    for entry in [task["optimized"], *task["random"]]:
        record = json.loads((out / entry["execution"]).read_text())
        assert record["world"]["name"] == "sticky"
        # re-executed from its files alone, in the world it was made in
        again = reexecute_entry(out, entry)
        np.testing.assert_allclose(again.chamfers, entry["trial_chamfers"], atol=1e-6)


def test_fit_world_recovers_a_shifted_worlds_object_and_writes_a_usable_world(
    tmp_path: Path, capsys
) -> None:
    """A shifted world stands in for the rig: its object's size and frictions come back."""
    out = tmp_path / "fitted.toml"
    assert main(["fit-world", "--stand-in", "big-object", "--probes", "8", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    fitted = load_world(out, DEFAULT_RIG)
    truth = load_world("big-object", DEFAULT_RIG)
    assert fitted.rig.object.diameter == pytest.approx(truth.rig.object.diameter, abs=0.001)
    assert fitted.rig.object.contact_mu == pytest.approx(truth.rig.object.contact_mu, abs=0.05)
    assert "(truth 0.048)" in printed and f"--world {out}" in printed
    # bad input: one line, exit 2, nothing written
    assert main(["fit-world", "--out", str(tmp_path / "x.toml")]) == 2
    assert main(["fit-world", "--stand-in", "slippery", "--probes", "30", "--out", str(out)]) == 2
    assert "--probes" in capsys.readouterr().err and not (tmp_path / "x.toml").exists()


def test_the_new_shipped_worlds_set_what_they_name() -> None:
    square = load_world("square-object", DEFAULT_RIG)
    assert square.rig.object.shape == "square" and square.rig.object.side == 0.04
    assert square.rig.object.mass == DEFAULT_RIG.object.mass
    assert square.to_json()["rig"] == {"object": {"shape": "square", "side": 0.04}}
    camera = load_world("camera-offset", DEFAULT_RIG).perturbation
    assert camera.camera_offset == pytest.approx((0.006, -0.004))
    assert camera.camera_rotation_deg == 1.5
    assert load_world("worn-gears", DEFAULT_RIG).perturbation.backlash_deg == 2.0
    # the simulator's own rig and trial model have none of them: its records stay as they were
    assert "shape" not in DEFAULT_RIG.to_dict()["object"]
    assert Perturbation().rig_errors() == RigErrors()


def test_a_square_object_is_a_box_in_pymunk_pushed_and_turned_by_a_known_wire() -> None:
    rig = _square(0.04)
    wire = HOOK.wire(DEFAULT_RIG)
    ends = {}
    for name, config in (("circle", DEFAULT_RIG), ("square", rig)):
        sim = SimRig(config)
        ex = execute_task(config, wire, FAR[:2], FAR[2:], PUSH, 1, perturbation=NOTHING, rig=sim)
        (trial,) = ex.trials
        assert not trial.infeasible and not trial.events
        ends[name] = (np.asarray(trial.final_xy), sim.world.object_angle())
    sim.place_object(PUSH.start)
    (shape,) = [s for s in sim.world._object_parts if hasattr(s, "get_vertices")]
    assert sorted(map(tuple, np.round(shape.get_vertices(), 6))) == [
        (-0.02, -0.02), (-0.02, 0.02), (0.02, -0.02), (0.02, 0.02)
    ]  # fmt: skip
    assert sim.world.object.mass == DEFAULT_RIG.object.mass
    square_end, turned = ends["square"]
    assert np.linalg.norm(square_end - np.asarray(PUSH.start)) > 0.05  # pushed
    assert abs(turned) > 0.1 and abs(ends["circle"][1]) < 1e-6  # its corner turns it
    assert np.linalg.norm(square_end - ends["circle"][0]) > 0.003  # not the disc's push


def test_a_square_renders_as_a_square_that_turns_with_the_body() -> None:
    side = 8 * PX  # 8 task pixels, centred on a pixel corner
    sim = SimRig(_square(side))
    sim.place_object(CENTRE)
    upright = sim.task_image() > 0
    r0, r1, c0, c1 = _bbox(upright)
    assert (r1 - r0 + 1, c1 - c0 + 1) == (8, 8) and upright.sum() == 64  # every pixel, corners too
    sim.place_object(CENTRE, angle=np.pi / 4)
    turned = sim.task_image() > 0
    r0, r1, c0, c1 = _bbox(turned)
    assert r1 - r0 + 1 >= 10 and c1 - c0 + 1 >= 10  # the diagonal: 8√2 ≈ 11.3 px
    assert not (turned[r0, c0] or turned[r0, c1] or turned[r1, c0] or turned[r1, c1])
    assert abs(int(turned.sum()) - 64) <= 8  # the same area, ± its edge pixels


def test_a_camera_offset_shows_the_object_where_a_right_camera_shows_it_shifted() -> None:
    plain = SimRig(DEFAULT_RIG)
    plain.place_object(CENTRE)
    seen = SimRig(DEFAULT_RIG)
    seen.set_errors(RigErrors(camera_offset=(4 * PX, -2 * PX)))
    seen.place_object(CENTRE)
    # 4 pixels right (+x: columns), 2 back (−y: rows grow downward in the image)
    shifted = np.roll(np.roll(plain.task_image(), 4, axis=1), 2, axis=0)
    np.testing.assert_array_equal(seen.task_image(), shifted)
    assert seen.object_position().tolist() == list(CENTRE)  # the physics is where it was
    # a rotation turns the view about the workspace's centre
    seen.set_errors(RigErrors(camera_rotation=np.radians(20.0)))
    seen.place_object((0.15, 0.25))
    rows, cols = np.nonzero(seen.task_image())
    expect = task_frame(DEFAULT_RIG).to_pixel(
        np.array([[0.15 * np.cos(np.radians(20)), 0.25 + 0.15 * np.sin(np.radians(20))]])
    )[0]
    assert abs(cols.mean() + 0.5 - expect[0]) < 0.5 and abs(rows.mean() + 0.5 - expect[1]) < 0.5


def test_a_camera_offset_is_applied_in_a_worlds_executions_but_not_to_the_target() -> None:
    """An object the wire never reaches ends where it started: a right camera scores 0, the
    mis-calibrated one sees it off the target (the layout's target is where the task says)."""
    still = Task("still", (-0.15, 0.15), (-0.15, 0.15))
    wire = HOOK.wire(DEFAULT_RIG)
    off = Perturbation(0.0, 0.0, (1.0, 1.0), 0.0, 0.0, 0.0, 0.0, 0.0, (0.016, 0.0))
    chamfers = [
        execute_task(DEFAULT_RIG, wire, SWEEP[:2], SWEEP[:2], still, 1, perturbation=p).chamfers[0]
        for p in (NOTHING, off)
    ]
    assert chamfers[0] == 0.0 and chamfers[1] > 0.0


def test_backlash_makes_a_reversing_move_end_short_by_the_backlash() -> None:
    play = np.radians(2.0)
    sim = SimRig(DEFAULT_RIG)
    sim.set_errors(RigErrors(backlash=play))
    a, b = np.radians([10.0, -10.0]), np.radians([30.0, -30.0])
    sim.go_to(a)  # from home: the play is taken up on the side of home
    np.testing.assert_allclose(sim.arm.angles(), a - np.sign(a) * play / 2)
    sim.move(b)  # the same direction: the joints follow, half the play behind
    np.testing.assert_allclose(sim.arm.angles(), b - np.sign(b) * play / 2)
    sim.move(a)  # a reversal: the play is lost before the joints move
    travelled = sim.arm.angles() - (b - np.sign(b) * play / 2)
    np.testing.assert_allclose(np.abs(travelled), np.abs(a - b) - play)
    sim.set_errors(RigErrors())
    sim.go_to(a)
    sim.move(b)
    np.testing.assert_array_equal(sim.arm.angles(), b)  # no play: exactly there


def test_backlash_changes_a_known_push_in_the_worn_gears_world() -> None:
    world = load_world("worn-gears", DEFAULT_RIG)
    worn = Perturbation.from_json({**NOTHING.to_json(), "backlash_deg": 2.0})  # nothing drawn
    assert world.perturbation.backlash_deg == worn.backlash_deg
    wire = HOOK.wire(DEFAULT_RIG)
    ends = [
        execute_task(DEFAULT_RIG, wire, FAR[:2], FAR[2:], PUSH, 1, perturbation=p).trials[0]
        for p in (NOTHING, worn)
    ]
    assert np.linalg.norm(np.subtract(ends[0].final_xy, ends[1].final_xy)) > 0.002


def test_a_square_object_in_the_mujoco_world_is_a_box_pushed_like_in_pymunk() -> None:
    pytest.importorskip("mujoco", reason="pip install 'toolstudio[mujoco]'")
    from toolstudio.rig.mujoco import MujocoRig

    rig = _square(0.04)
    wire = HOOK.wire(rig)
    mj = MujocoRig(rig)
    assert 'type="box"' in mj.mjcf()
    ends = []
    for sim in (SimRig(rig), mj):
        ex = execute_task(rig, wire, FAR[:2], FAR[2:], PUSH, 1, perturbation=NOTHING, rig=sim)
        ends.append(np.asarray(ex.trials[0].final_xy))
    assert np.linalg.norm(ends[1] - np.asarray(PUSH.start)) > 0.05
    assert np.linalg.norm(ends[1] - ends[0]) < 0.02
