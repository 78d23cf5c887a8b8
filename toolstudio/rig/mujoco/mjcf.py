"""The rig with its wire as MJCF (MuJoCo's model format): a second physics engine's world.

A design that only works in pymunk is a pymunk artefact. The same rig in MuJoCo: the table a
plane with the object's table friction, the object a cylinder (or a box, for a square object)
with a free joint (its mass and size), the arm two links on hinge joints about z driven by position actuators, the wire a chain
of capsules on link 2 (the tool frame: mount at link 2's tip, y_t along the link). Friction in
MuJoCo is the larger of two touching geoms' values, so the object's own is 0: the table then
sets table ↔ object friction and the arm and wire set object ↔ tool friction, as in pymunk.
"""

from __future__ import annotations

import itertools
from xml.sax.saxutils import quoteattr

import numpy as np
from numpy.typing import NDArray

from toolstudio.config import ObjectConfig, RigConfig
from toolstudio.rig.base import ObjectVariation
from toolstudio.wire import Wire

OBJECT_HALF_HEIGHT = 0.015  # [m] of the cylinder; the planar task does not depend on it
ARM_HEIGHT = 0.012  # [m] the links' and wire's height above the table (they touch the object)
PARK = (5.0, 5.0)  # where the object waits while it is off the table (no contact with anything)
KP = 50.0  # position actuators' stiffness [N·m/rad]: they track the constant-velocity reference
LINK_MASSES = (0.2, 0.1)  # [kg] of link 1 and link 2 (a servo and its horn ride on link 1)
WIRE_SEGMENT_MASS = 0.001  # [kg] of each straight piece of the wire
JOINT_DAMPING = 0.5  # [N·m·s/rad] of each hinge (the servos' own friction, roughly)


def wire_segments(wire: Wire) -> list[tuple[int, NDArray[np.float64], NDArray[np.float64]]]:
    """(index, start, end) of each straight piece of `wire` in the tool frame (mount at the
    origin, y_t along link 2); zero-length pieces left out (an engine refuses them)."""
    pts = np.asarray(wire.points, dtype=float)
    return [
        (k, a, b)
        for k, (a, b) in enumerate(itertools.pairwise(pts))
        if np.linalg.norm(b - a) >= 1e-6
    ]


def _object_geom(o: ObjectConfig, factor: float) -> str:
    """The object's geom type and size: a cylinder, or a box for a square (× `factor` in size)."""
    placed = o.scaled(factor)
    if placed.shape == "square":
        half = placed.side / 2
        return f'type="box" size="{half:.6f} {half:.6f} {OBJECT_HALF_HEIGHT}"'
    return f'type="cylinder" size="{o.radius * factor:.6f} {OBJECT_HALF_HEIGHT}"'


def rig_mjcf(config: RigConfig, wire: Wire | None, variation: ObjectVariation | None = None) -> str:
    """The MJCF of `config` with `wire` on the mount and the object as `variation` makes it."""
    v = variation or ObjectVariation()
    o, arm = config.object, config.arm
    mass = o.mass * v.mass
    table_mu, contact_mu = o.table_mu * v.table_mu, o.contact_mu * v.contact_mu
    l1, l2 = arm.link_lengths
    lr = arm.link_radius
    z = ARM_HEIGHT
    wire_geoms = []
    if wire is not None:
        r = config.tool.wire_diameter / 2
        mount = np.array([0.0, l2])
        for k, a, b in ((k, a + mount, b + mount) for k, a, b in wire_segments(wire)):
            wire_geoms.append(
                f'<geom name="wire{k}" type="capsule" size="{r:.6f}" '
                f'fromto="{a[0]:.6f} {a[1]:.6f} 0 {b[0]:.6f} {b[1]:.6f} 0" '
                f'friction="{contact_mu:.6f} 0.005 0.0001" mass="{WIRE_SEGMENT_MASS}" contype="2" '
                'conaffinity="0"/>'
            )
    lo, hi = np.degrees(arm.theta_min), np.degrees(arm.theta_max)
    bx, by = arm.base
    return f"""<mujoco model={quoteattr("toolstudio rig")}>
  <compiler angle="degree"/>
  <option timestep="{config.sim.dt / 4:.6f}" cone="elliptic" impratio="10" gravity="0 0 -{o.gravity}"/>
  <default><joint damping="{JOINT_DAMPING}" armature="0.01"/></default>
  <worldbody>
    <geom name="table" type="plane" size="1 1 0.01" friction="{table_mu:.6f} 0.005 0.0001"
          contype="1" conaffinity="1"/>
    <body name="object" pos="{PARK[0]} {PARK[1]} {OBJECT_HALF_HEIGHT + 1e-4:.6f}">
      <freejoint name="object"/>
      <geom name="object" {_object_geom(o, v.diameter)} mass="{mass:.6f}"
            friction="0 0 0" contype="1" conaffinity="3" rgba="0.8 0.1 0.1 1"/>
    </body>
    <body name="link1" pos="{bx:.6f} {by:.6f} {z:.6f}">
      <joint name="j1" type="hinge" axis="0 0 1" range="{lo[0]:.4f} {hi[0]:.4f}"/>
      <geom type="capsule" size="{lr:.6f}" fromto="0 0 0 0 {l1:.6f} 0" mass="{LINK_MASSES[0]}"
            friction="{contact_mu:.6f} 0.005 0.0001" contype="2" conaffinity="0"/>
      <body name="link2" pos="0 {l1:.6f} 0">
        <joint name="j2" type="hinge" axis="0 0 1" range="{lo[1]:.4f} {hi[1]:.4f}"/>
        <geom type="capsule" size="{lr:.6f}" fromto="0 0 0 0 {l2:.6f} 0" mass="{LINK_MASSES[1]}"
              friction="{contact_mu:.6f} 0.005 0.0001" contype="2" conaffinity="0"/>
        {"".join(wire_geoms)}
      </body>
    </body>
  </worldbody>
  <contact><exclude body1="link1" body2="link2"/></contact>
  <actuator>
    <position name="a1" joint="j1" kp="{KP}" ctrllimited="false"/>
    <position name="a2" joint="j2" kp="{KP}" ctrllimited="false"/>
  </actuator>
</mujoco>
"""
