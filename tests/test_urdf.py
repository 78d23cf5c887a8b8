"""The arm with its wire as URDF: well-formed, and MuJoCo loads it as the rig's arm (its joint
limits, its link lengths, the wire on the mount, the masses of mujoco.xml)."""

from __future__ import annotations

from pathlib import Path
from xml.etree import ElementTree

import numpy as np
import pytest

from toolstudio.config import DEFAULT_RIG, RigConfig
from toolstudio.geometry import tip_pose, tool_to_world
from toolstudio.optimize.chain import Chain
from toolstudio.rig.mujoco import rig_mjcf, rig_urdf

HOOK = Chain(0.0, (0.12, 0.05), (np.radians(-90),))
# Not the default rig: other lengths, base and asymmetric limits, so a hard-coded value fails.
RIG = RigConfig.from_dict(
    {
        **DEFAULT_RIG.to_dict(),
        "arm": {
            **DEFAULT_RIG.to_dict()["arm"],
            "base": [0.02, -0.01],
            "link_lengths": [0.17, 0.09],
            "theta_min": [-0.7, -1.1],
            "theta_max": [0.9, 0.6],
        },
    }
)
POSE = np.array([0.5, -0.8])


def _mujoco():
    return pytest.importorskip(
        "mujoco", reason="MuJoCo loads the URDF: pip install 'toolstudio[mujoco]'"
    )


def _load(tmp_path: Path, text: str, name: str = "rig.urdf"):
    path = tmp_path / name
    path.write_text(text)
    return _mujoco().MjModel.from_xml_path(str(path))


def test_the_urdf_is_one_robot_of_links_and_joints() -> None:
    wire = HOOK.wire(RIG)
    root = ElementTree.fromstring(rig_urdf(RIG, wire))
    assert root.tag == "robot"
    joints = {j.get("name"): j for j in root.iter("joint")}
    assert [j.get("type") for j in joints.values()] == ["revolute", "revolute", "fixed"]
    for k, name in enumerate(("j1", "j2")):
        limit = joints[name].find("limit")
        assert limit is not None
        assert float(limit.get("lower", "nan")) == pytest.approx(RIG.arm.theta_min[k])
        assert float(limit.get("upper", "nan")) == pytest.approx(RIG.arm.theta_max[k])
    tool = next(link for link in root.iter("link") if link.get("name") == "tool")
    pieces = len(tool.findall("collision"))
    assert 0 < pieces <= len(wire.points) - 1
    bare = ElementTree.fromstring(rig_urdf(RIG, None))
    assert not [c for link in bare.iter("link") if link.get("name") == "tool" for c in link]


def test_mujoco_loads_the_urdf_as_the_rigs_arm(tmp_path: Path) -> None:
    mujoco = _mujoco()
    wire = HOOK.wire(RIG)
    model = _load(tmp_path, rig_urdf(RIG, wire))
    hinges = [j for j in range(model.njnt) if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE]
    assert len(hinges) == model.njnt == 2
    np.testing.assert_allclose(
        model.jnt_range, np.array([RIG.arm.theta_min, RIG.arm.theta_max]).T, atol=1e-9
    )
    assert all(model.jnt_limited)
    data = mujoco.MjData(model)
    data.qpos[:] = POSE
    mujoco.mj_kinematics(model, data)
    tool = data.body("tool")
    tip, _ = tip_pose(RIG, POSE)
    np.testing.assert_allclose(tool.xpos[:2], tip, atol=1e-9)  # the mount: the link lengths
    end = tool.xpos[:2] + tool.xmat.reshape(3, 3)[:2, :2] @ wire.points[-1]
    np.testing.assert_allclose(end, tool_to_world(RIG, POSE, [wire.points[-1]])[0], atol=1e-9)


def test_the_urdf_arm_weighs_what_the_mjcf_arm_weighs(tmp_path: Path) -> None:
    wire = HOOK.wire(RIG)
    urdf = _load(tmp_path, rig_urdf(RIG, wire))
    mjcf = _load(tmp_path, rig_mjcf(RIG, wire), "rig.xml")
    assert urdf.body("link1").mass[0] == pytest.approx(mjcf.body("link1").mass[0])
    carried = urdf.body("link2").mass[0] + urdf.body("tool").mass[0]  # the wire on link 2
    assert carried == pytest.approx(mjcf.body("link2").mass[0])
    assert urdf.body("tool").mass[0] > 0 and min(urdf.body("tool").inertia) > 0
