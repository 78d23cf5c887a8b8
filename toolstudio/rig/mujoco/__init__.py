"""The rig in a second physics engine, MuJoCo: its MJCF export and a `Rig` that runs in it."""

from toolstudio.rig.mujoco.mjcf import rig_mjcf
from toolstudio.rig.mujoco.rig import MujocoError, MujocoRig

__all__ = ["MujocoError", "MujocoRig", "rig_mjcf"]
