"""Worlds the model never saw: world files, the shipped worlds, and a run executed in one.

Real components: the TOML files shipped in the package, the CLI's `main`, the run service with
the shipped model, and the pymunk world built from each world's rig.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from toolstudio.cli import main
from toolstudio.config import DEFAULT_RIG
from toolstudio.execute import Perturbation, execute_task
from toolstudio.layout import Layout, Task
from toolstudio.optimize.chain import Chain
from toolstudio.results import OptimizeResult
from toolstudio.run import RunSettings, run_layout
from toolstudio.world import WorldError, load_world, shipped_worlds, world_from_dict

ROOT = Path(__file__).resolve().parents[1]
LATERAL = ROOT / "layouts" / "push-lateral.toml"
HOOK = Chain(0.0, (0.12, 0.05), (np.radians(-90),))
PUSH = Task("a", (0.1, 0.3), (0.0, 0.3))
SWEEP = np.radians([40.0, 10.0, -10.0, -10.0])


def test_the_shipped_worlds_load_and_each_differs_from_the_simulator() -> None:
    names = shipped_worlds()
    assert len(names) >= 6
    for name in names:
        world = load_world(name, DEFAULT_RIG)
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
