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
    rows = [(*joints[i], *joints[i + 1], rig.arm.link_radius) for i in range(rig.arm.n_joints)]
    if wire is not None:
        pts = tool_to_world(rig, theta, wire.points)
        r = rig.tool.wire_diameter / 2
        rows += [(*pts[i], *pts[i + 1], r) for i in range(len(pts) - 1)]
    return np.asarray(rows, dtype=float)


def point_segment_distance(p: NDArray, a: NDArray, b: NDArray) -> NDArray[np.float64]:
    """Distance of points p (..., 2) to segments a–b (..., 2), broadcasting."""
    ab = b - a
    denom = np.maximum(np.sum(ab * ab, axis=-1), 1e-18)
    t = np.clip(np.sum((p - a) * ab, axis=-1) / denom, 0.0, 1.0)
    closest = a + t[..., None] * ab
    return np.linalg.norm(p - closest, axis=-1)


def clearance(rig: RigConfig, wire: Wire | None, theta: ArrayLike, xy: ArrayLike) -> float:
    """Gap [m] between the object at `xy` and the arm + wire at θ (negative = overlap)."""
    caps = capsules(rig, wire, theta)
    d = point_segment_distance(np.asarray(xy, dtype=float), caps[:, 0:2], caps[:, 2:4])
    return float(np.min(d - caps[:, 4]) - rig.object.radius)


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
