"""The arm with its wire as URDF: the robot description ROS, PyBullet, Drake and MuJoCo read.

URDF describes one robot, so `rig.urdf` is the arm and its tool only: a fixed `base` link at the
arm's base, two links on revolute joints about z (the rig's limits, its joint speed, the servo's
stall torque), and the wire a fixed child `tool` link at link 2's tip (the tool frame: mount at
the origin, y_t along link 2), one cylinder per straight piece. The table and the object are not
in it: URDF has no free bodies beside the robot, no planes and no friction (contact coefficients
are simulator extensions), which are what makes the task. The whole scene, table, object and
friction included, is `mujoco.xml` (`mjcf.rig_mjcf`); the masses, damping and heights here are
that file's, so both describe one arm.

A `<mujoco>` element keeps the fixed tool link a body of its own when MuJoCo loads the URDF
(it fuses fixed links by default); other URDF readers ignore it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from xml.sax.saxutils import quoteattr

import numpy as np
from numpy.typing import NDArray

from toolstudio.config import RigConfig
from toolstudio.rig.mujoco.mjcf import (
    ARM_HEIGHT,
    JOINT_DAMPING,
    LINK_MASSES,
    WIRE_SEGMENT_MASS,
    wire_segments,
)
from toolstudio.wire import Wire

STALL_TORQUE = 4.1  # [N·m] a Dynamixel XM430-W350-R's at 12 V (its datasheet): the joints' effort
TOOL_LINK = "tool"  # the wire's link; its frame is the tool frame (mount at its origin)

Segment = tuple[NDArray[np.float64], NDArray[np.float64]]


def rig_urdf(config: RigConfig, wire: Wire | None) -> str:
    """The URDF of `config`'s arm with `wire` on the mount (None: a bare mount)."""
    arm = config.arm
    lengths = [float(v) for v in arm.link_lengths]
    links = [_link("base", [], 0.0, 0.0)]
    joints = []
    parent = "base"
    origin = (float(arm.base[0]), float(arm.base[1]), ARM_HEIGHT)
    for k, length in enumerate(lengths):
        name = f"link{k + 1}"
        mass = LINK_MASSES[min(k, len(LINK_MASSES) - 1)]
        rod = (np.zeros(2), np.array([0.0, length]))
        links.append(_link(name, [rod], arm.link_radius, mass))
        joints.append(_revolute(f"j{k + 1}", parent, name, origin, config, k))
        parent, origin = name, (0.0, length, 0.0)
    segments = [] if wire is None else [(a, b) for _, a, b in wire_segments(wire)]
    radius = config.tool.wire_diameter / 2
    links.append(_link(TOOL_LINK, segments, radius, WIRE_SEGMENT_MASS * len(segments)))
    joints.append(
        f'  <joint name="mount" type="fixed">\n    <parent link="{parent}"/>'
        f'<child link="{TOOL_LINK}"/>\n    <origin xyz="{_xyz(origin)}" rpy="0 0 0"/>\n  </joint>'
    )
    body = "\n".join([*links, *joints])
    return (
        f'<?xml version="1.0"?>\n<robot name={quoteattr("toolstudio arm")}>\n'
        '  <mujoco><compiler fusestatic="false"/></mujoco>\n'
        f"{body}\n</robot>\n"
    )


def _revolute(
    name: str, parent: str, child: str, origin: Sequence[float], config: RigConfig, k: int
) -> str:
    arm = config.arm
    return (
        f'  <joint name="{name}" type="revolute">\n'
        f'    <parent link="{parent}"/><child link="{child}"/>\n'
        f'    <origin xyz="{_xyz(origin)}" rpy="0 0 0"/>\n    <axis xyz="0 0 1"/>\n'
        f'    <limit lower="{arm.theta_min[k]:.9g}" upper="{arm.theta_max[k]:.9g}" '
        f'effort="{STALL_TORQUE}" velocity="{arm.joint_speed:.9g}"/>\n'
        f'    <dynamics damping="{JOINT_DAMPING}"/>\n  </joint>'
    )


def _link(name: str, segments: Sequence[Segment], radius: float, mass: float) -> str:
    """A link of straight cylinders (`segments` in its frame, z = 0) and their mass, spread
    along them; a link without pieces carries no inertia (a fixed frame)."""
    if not segments or mass <= 0:
        return f'  <link name="{name}"/>'
    com, inertia = rods_inertia(segments, radius, mass)
    ixx, ixy, iyy, izz = inertia[0, 0], inertia[0, 1], inertia[1, 1], inertia[2, 2]
    parts = [
        f'  <link name="{name}">',
        f'    <inertial><origin xyz="{_xyz((*com, 0.0))}" rpy="0 0 0"/><mass value="{mass:.9g}"/>',
        f'      <inertia ixx="{ixx:.9g}" ixy="{ixy:.9g}" ixz="0" iyy="{iyy:.9g}" iyz="0" '
        f'izz="{izz:.9g}"/></inertial>',
    ]
    for a, b in segments:
        parts += [
            f"    <{kind}>{_cylinder(a, b, radius)}</{kind}>" for kind in ("visual", "collision")
        ]
    return "\n".join([*parts, "  </link>"])


def _cylinder(a: NDArray[np.float64], b: NDArray[np.float64], radius: float) -> str:
    """A cylinder from a to b in the link's plane: URDF's cylinders lie along their z axis, so
    pitch π/2 turns z onto x and yaw turns x onto a → b."""
    mid, d = (a + b) / 2, b - a
    yaw = math.atan2(float(d[1]), float(d[0]))
    return (
        f'<origin xyz="{_xyz((*mid, 0.0))}" rpy="0 {math.pi / 2:.9g} {yaw:.9g}"/>'
        f'<geometry><cylinder radius="{radius:.9g}" length="{float(np.linalg.norm(d)):.9g}"/>'
        "</geometry>"
    )


def rods_inertia(
    segments: Sequence[Segment], radius: float, mass: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Centre of mass (2,) and inertia tensor (3, 3) about it of solid rods of one `radius`,
    `mass` spread over them by length (a bent wire, or a link as one rod)."""
    starts = np.array([np.append(a, 0.0) for a, _ in segments])
    ends = np.array([np.append(b, 0.0) for _, b in segments])
    lengths = np.linalg.norm(ends - starts, axis=1)
    masses = mass * lengths / lengths.sum()
    mids = (starts + ends) / 2
    com = masses @ mids / mass
    inertia = np.zeros((3, 3))
    eye = np.eye(3)
    for m, length, mid, a, b in zip(masses, lengths, mids, starts, ends, strict=True):
        u = (b - a) / length
        along = np.outer(u, u)
        # a solid cylinder about its centre: m r²/2 about its axis, m(3r² + l²)/12 across it
        own = m * radius**2 / 2 * along + m * (3 * radius**2 + length**2) / 12 * (eye - along)
        r = mid - com
        inertia += own + m * (r @ r * eye - np.outer(r, r))
    return com[:2], inertia


def _xyz(v: Sequence[float]) -> str:
    return " ".join(f"{float(x):.9g}" for x in v)
