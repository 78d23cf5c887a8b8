"""A second physics engine: the rig and its wire exported as MJCF, loaded by MuJoCo itself,
executing a known push; and the `mujoco` world behind the same interfaces as the simulator."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from toolstudio.cli import main
from toolstudio.config import DEFAULT_RIG
from toolstudio.execute import Perturbation, execute_task
from toolstudio.layout import Task
from toolstudio.optimize.chain import Chain
from toolstudio.rig.base import JointLimitError
from toolstudio.rig.mujoco import MujocoRig, rig_mjcf
from toolstudio.rig.sim import SimRig

mujoco = pytest.importorskip("mujoco", reason="pip install 'toolstudio[mujoco]'")

ROOT = Path(__file__).resolve().parents[1]
HOOK = Chain(0.0, (0.12, 0.05), (np.radians(-90),))
PUSH = Task("a", (0.1, 0.3), (0.0, 0.3))
SWEEP = np.radians([40.0, 10.0, -10.0, -10.0])
NOTHING = Perturbation(0.0, 0.0, (1.0, 1.0), 0.0, 0.0, 0.0, 0.0, 0.0)


def test_the_mjcf_export_loads_in_mujoco_with_the_rig_and_its_wire(tmp_path: Path) -> None:
    wire = HOOK.wire(DEFAULT_RIG)
    path = tmp_path / "rig.xml"
    path.write_text(rig_mjcf(DEFAULT_RIG, wire))
    model = mujoco.MjModel.from_xml_path(str(path))
    kinds = [int(model.jnt_type[j]) for j in range(model.njnt)]
    assert kinds == [
        mujoco.mjtJoint.mjJNT_FREE,
        mujoco.mjtJoint.mjJNT_HINGE,
        mujoco.mjtJoint.mjJNT_HINGE,
    ]
    assert model.nu == 2  # position-controlled joints
    wire_geoms = [
        model.geom(g).name for g in range(model.ngeom) if model.geom(g).name.startswith("wire")
    ]
    assert len(wire_geoms) == len(wire.points) - 1
    table = model.geom("table")
    assert table.friction[0] == pytest.approx(DEFAULT_RIG.object.table_mu)
    assert model.body("object").mass[0] == pytest.approx(DEFAULT_RIG.object.mass)


def test_a_known_push_executes_in_mujoco_as_in_pymunk() -> None:
    ends = {}
    for rig in (SimRig(DEFAULT_RIG), MujocoRig(DEFAULT_RIG)):
        ex = execute_task(
            DEFAULT_RIG, HOOK.wire(DEFAULT_RIG), SWEEP[:2], SWEEP[2:], PUSH, 1,
            perturbation=NOTHING, rig=rig,
        )  # fmt: skip
        (trial,) = ex.trials
        assert not trial.infeasible
        ends[type(rig).__name__] = np.asarray(trial.final_xy)
    moved = np.linalg.norm(ends["MujocoRig"] - np.asarray(PUSH.start))
    assert moved > 0.003  # the wire pushed the object in MuJoCo too
    assert np.linalg.norm(ends["MujocoRig"] - ends["SimRig"]) < 0.01  # and about as far


def test_the_mujoco_rig_refuses_what_the_simulator_refuses() -> None:
    rig = MujocoRig(DEFAULT_RIG)
    rig.attach_tool(HOOK.wire(DEFAULT_RIG))
    rig.go_to([0.0, 0.0])
    assert rig.place_object((0.0, 0.3)) == ["overlap"]  # the wire covers that spot
    with pytest.raises(JointLimitError, match="outside the limits"):
        rig.go_to(np.radians([80.0, 0.0]))


def test_execute_in_the_mujoco_world(tmp_path: Path, capsys) -> None:
    result = tmp_path / "run"
    layout = ROOT / "layouts" / "push-lateral.toml"
    small = ["--batch", "4", "--iters", "3", "--seed", "1", "--rounds", "1", "--device", "cpu"]
    assert main(["optimize", str(layout), *small, "--out", str(result)]) == 0
    argv = ["execute", str(result), "--trials", "2", "--world", "mujoco", "--allow-failure"]
    assert main(argv) == 0
    record = json.loads((result / "execution.json").read_text())
    assert record["world"]["engine"] == "mujoco" and record["runs"] == 2
    # the trials are MuJoCo's: the same draws on a MuJoCo rig give the same distances
    from toolstudio.execution_record import execute_result

    again = execute_result(result, trials=2, rig=MujocoRig(DEFAULT_RIG))
    pymunk = execute_result(result, trials=2)
    chamfers = [t["final_chamfer"]["trials"] for t in record["tasks"]]
    assert chamfers == [t["final_chamfer"]["trials"] for t in again["tasks"]]
    assert chamfers != [t["final_chamfer"]["trials"] for t in pymunk["tasks"]]
