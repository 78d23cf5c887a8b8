"""The optimiser's wire geometry as it was written first: one bend, one wire, one task at a time.

Kept as the reference the faster versions (all bends, all candidates and tasks at once; a crop
of the raster) must match bit for bit: the same seeds must give the same wires, rasters, scores
and answers. Used by tests/test_geometry_exact.py only.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
from numpy.typing import NDArray

from toolstudio.config import RigConfig
from toolstudio.fabricate.rules import _dedupe
from toolstudio.geometry import joint_positions, tool_frame
from toolstudio.imaging import clean_and_resize
from toolstudio.optimize.geometry_checks import SWEEP_POSES, ToolShape
from toolstudio.wire import Wire


def fillet(pts: NDArray, angles: NDArray, t: NDArray, r: float, step: float) -> NDArray:
    """`BendPlan.fillet`'s first loop: a bend at a time, in numpy."""
    out = [pts[0]]
    for i in range(1, len(pts) - 1):
        u1 = (pts[i] - pts[i - 1]) / max(np.linalg.norm(pts[i] - pts[i - 1]), 1e-12)
        a = float(angles[i - 1])
        t1 = pts[i] - t[i] * u1
        normal = np.array([-u1[1], u1[0]]) * math.copysign(1.0, a)
        centre = t1 + r * normal
        start = math.atan2(*(t1 - centre)[::-1])
        n = max(1, math.ceil(abs(a) / step))
        phi = start + np.linspace(0.0, a, n + 1)
        out.extend(centre + r * np.stack([np.cos(phi), np.sin(phi)], axis=1))
    out.append(pts[-1])
    return _dedupe(np.asarray(out))


def rasterize(wire: Wire, rig: RigConfig) -> NDArray[np.uint8]:
    """`rasterize` cleaning and resizing the whole supersampled mask."""
    cam = rig.camera
    frame = tool_frame(rig).scaled(cam.supersample)
    thickness = max(1, round(rig.tool.wire_diameter / frame.pixel_size[0]))
    pts = np.round((frame.to_pixel(wire.points) - 0.5) * (1 << 4)).astype(np.int32)
    mask = np.zeros((frame.size, frame.size), np.uint8)
    cv2.polylines(mask, [pts], False, 255, thickness, cv2.LINE_8, 4)
    return clean_and_resize(mask, rig.tool.image_size, cam.tool_coverage, cam.morph_kernel)


def point_segment_distance(p: NDArray, a: NDArray, b: NDArray) -> NDArray:
    p = np.asarray(p, dtype=float)
    ax, ay, bx, by = a[..., 0], a[..., 1], b[..., 0], b[..., 1]
    abx, aby = bx - ax, by - ay
    px, py = p[..., 0], p[..., 1]
    denom = np.maximum(abx * abx + aby * aby, 1e-18)
    t = np.clip(((px - ax) * abx + (py - ay) * aby) / denom, 0.0, 1.0)
    dx, dy = px - (ax + t * abx), py - (ay + t * aby)
    return np.sqrt(dx * dx + dy * dy)


def clearance_poses(rig: RigConfig, wire: Wire | None, thetas: NDArray, xy: NDArray) -> NDArray:
    """`collision.clearance_poses` for one wire."""
    thetas = np.atleast_2d(np.asarray(thetas, dtype=float))
    p = np.asarray(xy, dtype=float)
    joints = joint_positions(rig, thetas)
    d = point_segment_distance(p, joints[:, :-1], joints[:, 1:]) - rig.arm.link_radius
    gap = d.min(axis=1)
    if wire is not None:
        tip, phi = joints[:, -1], thetas.sum(axis=1)
        c, s = np.cos(phi)[:, None], np.sin(phi)[:, None]
        q = wire.points
        wx = tip[:, :1] + c * q[None, :, 0] - s * q[None, :, 1]
        wy = tip[:, 1:] + s * q[None, :, 0] + c * q[None, :, 1]
        pts = np.stack([wx, wy], axis=-1)
        dw = point_segment_distance(p, pts[:, :-1], pts[:, 1:]) - rig.tool.wire_diameter / 2
        gap = np.minimum(gap, dw.min(axis=1))
    return gap - rig.object.radius


def start_and_contact(shape: ToolShape, u: NDArray, xy: NDArray) -> tuple[NDArray, NDArray]:
    """`geometry_checks.start_and_contact` for one tool, every pose measured."""
    u = np.atleast_2d(u)
    n = u.shape[1] // 2
    s = np.linspace(0.0, 1.0, SWEEP_POSES)[None, :, None]
    poses = (u[:, None, :n] + s * (u[:, None, n:] - u[:, None, :n])).reshape(-1, n)
    xy = np.asarray(xy, dtype=float)
    gap = clearance_poses(shape.rig, shape.wire, poses, xy)
    if shape._pixels is not None and len(shape._pixels):  # a tool image: its white pixels
        tip, phi = joint_positions(shape.rig, poses)[:, -1], poses.sum(axis=1)
        c, s = np.cos(phi)[:, None], np.sin(phi)[:, None]
        q = shape._pixels
        wx = tip[:, :1] + c * q[None, :, 0] - s * q[None, :, 1]
        wy = tip[:, 1:] + s * q[None, :, 0] + c * q[None, :, 1]
        d = np.hypot(wx - xy[0], wy - xy[1]).min(axis=1) - shape._half - shape.rig.object.radius
        gap = np.minimum(gap, d)
    gap = gap.reshape(len(u), -1)
    return gap[:, 0], gap[:, 1:].min(axis=1)


def penalties(
    shape: ToolShape, u: NDArray, start: NDArray, moves: bool, margin: float, penalty: float
) -> tuple[NDArray, NDArray, NDArray]:
    gap0, gap_move = start_and_contact(shape, u, start)
    infeasible = gap0 < margin
    no_contact = (gap_move > 0) if moves else np.zeros(len(gap0), dtype=bool)
    return penalty * (infeasible.astype(float) + no_contact.astype(float)), infeasible, no_contact


def search_penalties(search, population, u_np: NDArray, lost: NDArray) -> tuple[NDArray, int, int]:
    """`_Search._penalties` as first written: a member and a task at a time."""
    starts, cfg = search.starts, search.cfg
    n_infeasible = n_no_contact = 0
    pen = lost.copy()
    for i, m in enumerate(population):
        m.u = u_np[i * starts : (i + 1) * starts]
        for k, task in enumerate(search.problem.tasks):
            pk, inf, noc = penalties(
                m.shape, m.u[:, k], np.asarray(task.start), search.moves[k],
                cfg.start_margin, cfg.penalty,
            )  # fmt: skip
            pen[i * starts : (i + 1) * starts, k] += pk
            n_infeasible += int(inf.sum())
            n_no_contact += int(noc.sum())
    return pen, n_infeasible, n_no_contact
