"""The rig in a second physics engine, MuJoCo: its MJCF and URDF exports and a `Rig` that runs
in it."""

from toolstudio.rig.mujoco.mjcf import rig_mjcf
from toolstudio.rig.mujoco.rig import MujocoError, MujocoRig
from toolstudio.rig.mujoco.urdf import rig_urdf

__all__ = ["MujocoError", "MujocoRig", "rig_mjcf", "rig_urdf"]
