"""The arm and its wire as capsules on the table, and the clearance of an object from them.

Used where no physics should run: placing an object so it does not overlap the arm (collection
step (d)), refusing infeasible start poses in the optimiser and in `execute` (an arm parked on
top of the object cannot push it), and flagging layouts. Vectorised over many poses because the
optimiser asks for whole batches.
"""

from __future__ import annotations

from collections.abc import Sequence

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
    return _distance_xy(p[..., 0], p[..., 1], a[..., 0], a[..., 1], b[..., 0], b[..., 1])


def _distance_xy(
    px: NDArray, py: NDArray, ax: NDArray, ay: NDArray, bx: NDArray, by: NDArray
) -> NDArray[np.float64]:
    """`point_segment_distance` on coordinate arrays (broadcasting)."""
    abx, aby = bx - ax, by - ay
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
    """`clearance` for many poses θ (N, n) at once → (N,) [m]; the placement checks' screen."""
    thetas = np.atleast_2d(np.asarray(thetas, dtype=float))
    return clearance_groups(rig, [wire], thetas[None], np.asarray(xy, dtype=float)[None])[0]


SURE = 1e-9  # [m] a wire bound this far past the floor cannot be rounding (errors ≈ 1e-15 m)


def clearance_groups(
    rig: RigConfig,
    wires: Sequence[Wire | None],
    thetas: NDArray,
    xy: NDArray,
    floor: NDArray | None = None,
) -> NDArray[np.float64]:
    """`clearance_poses` of G (wire, object) groups at once: poses θ (G, N, n), objects at
    xy (G, 2) → (G, N) [m]. The optimiser screens every wire's starts of every task per
    iteration; one pass over all of them instead of a numpy pass per wire and task. Per pose the
    same float operations as one group alone (elementwise, then exact minima), so the same bits.

    With `floor` (G, N): a pose whose wire is surely farther than its floor (the object beyond
    the wire's reach from the mount) has only its arm measured. Its gap is then the arm's, on
    the same side of the floor as the exact gap: what the penalties ask, at a fraction of the
    work, since most starts are nowhere near the object.
    """
    g, n_poses = thetas.shape[:2]
    flat = thetas.reshape(g * n_poses, -1)
    p = np.repeat(np.asarray(xy, dtype=float), n_poses, axis=0)  # (G·N, 2)
    joints = joint_positions(rig, flat)  # (G·N, n + 1, 2)
    d = point_segment_distance(p[:, None], joints[:, :-1], joints[:, 1:]) - rig.arm.link_radius
    gap = d.min(axis=1)
    has = [k for k, w in enumerate(wires) if w is not None]
    if has:
        clouds = [wires[k].points for k in has]  # type: ignore[union-attr]
        group = np.repeat(np.arange(len(has)), n_poses)  # into `clouds`, per row below
        rows = (np.asarray(has)[:, None] * n_poses + np.arange(n_poses)).ravel()
        if floor is not None:
            near = _maybe_near(rig, clouds, group, joints[rows, -1], p[rows], floor.ravel()[rows])
            rows, group = rows[near], group[near]
        dw = _wire_gaps(rig, flat[rows], joints[rows, -1], p[rows], clouds, group)
        gap[rows] = np.minimum(gap[rows], dw)
    return (gap - rig.object.radius).reshape(g, n_poses)


def _maybe_near(
    rig: RigConfig, clouds: list[NDArray], group: NDArray, tip: NDArray, p: NDArray, floor: NDArray
) -> NDArray[np.bool_]:
    """Rows whose wire might come within `floor` of the object: every wire point lies within
    its farthest point's distance of the mount (the tip), so a wire gap is at least the
    object's distance from the tip less that reach and the two radii."""
    reach = np.array([np.sqrt((q * q).sum(axis=1)).max() for q in clouds])[group]
    dist = np.sqrt(((p - tip) ** 2).sum(axis=1))
    radii = rig.tool.wire_diameter / 2 + rig.object.radius
    return dist - reach - radii <= floor + SURE


def _wire_gaps(
    rig: RigConfig, thetas: NDArray, tip: NDArray, p: NDArray, clouds: list[NDArray], group: NDArray
) -> NDArray[np.float64]:
    """Least (distance − wire radius) from p to each pose's wire segments, row r's wire being
    `clouds[group[r]]` (points (K, 2) in the tool frame). The clouds are padded to the longest,
    and the padding's segments left out of the minimum (never counted: a made-up segment could
    come out a last bit nearer than the real ones)."""
    if not len(group):
        return np.zeros(0)
    sizes = np.array([len(q) for q in clouds])
    k_max = int(sizes.max())
    q = np.empty((len(clouds), k_max, 2))
    for g, cloud in enumerate(clouds):
        q[g, : len(cloud)], q[g, len(cloud) :] = cloud, cloud[-1]
    q = q[group]  # (R, K, 2)
    phi = thetas.sum(axis=1)[:, None]
    c, s = np.cos(phi), np.sin(phi)
    qx, qy = q[..., 0], q[..., 1]
    wx = tip[:, :1] + c * qx - s * qy  # (R, K)
    wy = tip[:, 1:] + s * qx + c * qy
    d = _distance_xy(p[:, :1], p[:, 1:], wx[:, :-1], wy[:, :-1], wx[:, 1:], wy[:, 1:])
    d -= rig.tool.wire_diameter / 2
    sizes = sizes[group]
    if (sizes < k_max).any():
        d = np.where(np.arange(k_max - 1)[None, :] < (sizes - 1)[:, None], d, np.inf)
    return d.min(axis=1)
