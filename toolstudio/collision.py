"""The arm and its wire as capsules on the table, and the clearance of an object from them.

Used where no physics should run: placing an object so it does not overlap the arm (collection
step (d)), refusing infeasible start poses in the optimiser and in `execute` (an arm parked on
top of the object cannot push it), and flagging layouts. Vectorised over many poses because the
optimiser asks for whole batches.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from toolstudio.config import RigConfig
from toolstudio.geometry import joint_positions, tool_to_world
from toolstudio.wire import Wire


def capsules(rig: RigConfig, wire: Wire | None, theta: ArrayLike) -> NDArray[np.float64]:
    """(K, 5) rows of (ax, ay, bx, by, radius): each link, then each wire segment, at pose θ."""
    joints = joint_positions(rig, theta)
    n = rig.arm.n_joints
    pts = None if wire is None else tool_to_world(rig, theta, wire.points)
    caps = np.empty((n + (0 if pts is None else len(pts) - 1), 5))
    caps[:n, 0:2], caps[:n, 2:4], caps[:n, 4] = joints[:-1], joints[1:], rig.arm.link_radius
    if pts is not None:
        caps[n:, 0:2], caps[n:, 2:4], caps[n:, 4] = pts[:-1], pts[1:], rig.tool.wire_diameter / 2
    return caps


def point_segment_distance(p: NDArray, a: NDArray, b: NDArray) -> NDArray[np.float64]:
    """Distance of points p (..., 2) to segments a–b (..., 2), broadcasting.

    Written per coordinate (x·x + y·y is what the sums over the last axis and `np.linalg.norm`
    compute, in the same order): this runs for every placement and swept-clearance check.
    """
    p = np.asarray(p, dtype=float)
    ax, ay, bx, by = a[..., 0], a[..., 1], b[..., 0], b[..., 1]
    abx, aby = bx - ax, by - ay
    px, py = p[..., 0], p[..., 1]
    denom = np.maximum(abx * abx + aby * aby, 1e-18)
    t = np.clip(((px - ax) * abx + (py - ay) * aby) / denom, 0.0, 1.0)
    dx, dy = px - (ax + t * abx), py - (ay + t * aby)
    return np.sqrt(dx * dx + dy * dy)


def clearance(rig: RigConfig, wire: Wire | None, theta: ArrayLike, xy: ArrayLike) -> float:
    """Gap [m] between the object at `xy` and the arm + wire at θ (negative = overlap).

    The minimum over the capsules of (distance − radius), taken per kind of capsule: the same
    number as over `capsules` (subtracting a constant keeps the order), without building them.
    """
    p = np.asarray(xy, dtype=float)
    joints = joint_positions(rig, theta)
    d = point_segment_distance(p, joints[:-1], joints[1:])
    gap = float(np.min(d)) - rig.arm.link_radius
    if wire is not None:
        pts = tool_to_world(rig, theta, wire.points)
        dw = point_segment_distance(p, pts[:-1], pts[1:])
        gap = min(gap, float(np.min(dw)) - rig.tool.wire_diameter / 2)
    return gap - rig.object.radius


def overlaps(
    rig: RigConfig, wire: Wire | None, theta: ArrayLike, xy: ArrayLike, margin: float = 0.0
) -> bool:
    return clearance(rig, wire, theta, xy) < margin


def clearance_poses(
    rig: RigConfig, wire: Wire | None, thetas: ArrayLike, xy: ArrayLike
) -> NDArray[np.float64]:
    """`clearance` for many poses θ (N, n) at once → (N,) [m]; the optimiser's batch screen."""
    thetas = np.atleast_2d(np.asarray(thetas, dtype=float))
    p = np.asarray(xy, dtype=float)
    joints = joint_positions(rig, thetas)  # (N, n + 1, 2)
    d = point_segment_distance(p, joints[:, :-1], joints[:, 1:]) - rig.arm.link_radius
    gap = d.min(axis=1)
    if wire is not None:
        tip = joints[:, -1]
        phi = thetas.sum(axis=1)
        c, s = np.cos(phi)[:, None], np.sin(phi)[:, None]
        q = wire.points
        wx = tip[:, :1] + c * q[None, :, 0] - s * q[None, :, 1]
        wy = tip[:, 1:] + s * q[None, :, 0] + c * q[None, :, 1]
        pts = np.stack([wx, wy], axis=-1)  # (N, K, 2)
        dw = point_segment_distance(p, pts[:, :-1], pts[:, 1:]) - rig.tool.wire_diameter / 2
        gap = np.minimum(gap, dw.min(axis=1))
    return gap - rig.object.radius
