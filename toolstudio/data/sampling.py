"""The random draws of collection steps (c), (d) and (f): joint angles and object placements.

(c) θ_start is uniform within the joint limits; (f) θ_end is uniform within the limits subject to
‖θ_start − θ_end‖₁ > θ_thre (rejection sampling, as the paper states the constraint).

(d) Placement. With a uniform placement only about a third of the moves touch the object, so most
simulated moves would be surplus unchanged ones. With probability `near_fraction` the object is
put near the path the tool sweeps during the coming move (a random point of the wire at a random
instant, plus Gaussian jitter), otherwise uniformly over the visible table. The paper's balance
is untouched: (h) still keeps exactly C_changed changed and C_unchanged unchanged moves per tool,
judged by d_chamfer. Every placement keeps the object fully inside the task image and clear of the
arm and the tool at θ_start (`toolstudio.collision.clearance` ≥ `min_clearance`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from toolstudio import paper
from toolstudio.collision import clearance
from toolstudio.config import RigConfig
from toolstudio.geometry import task_frame, tool_to_world
from toolstudio.wire import Wire


@dataclass(frozen=True)
class PlacementConfig:
    near_fraction: float = 0.8  # share of placements near the swept tool path
    near_jitter: float = 0.025  # [m] standard deviation of the offset from the swept wire point
    min_clearance: float = 0.001  # [m] gap to arm and tool at θ_start
    tries: int = 50  # draws before giving up on a placement (the attempt is then discarded)


def random_theta(rng: np.random.Generator, rig: RigConfig) -> NDArray[np.float64]:
    """(c): θ uniform within the joint limits."""
    return rng.uniform(rig.arm.theta_min, rig.arm.theta_max)


def random_theta_end(
    rng: np.random.Generator,
    rig: RigConfig,
    theta_start: NDArray[np.float64],
    theta_thre: float = paper.theta_thre,
    max_tries: int = 10_000,
) -> NDArray[np.float64]:
    """(f): θ_end uniform within the limits with ‖θ_start − θ_end‖₁ > θ_thre."""
    for _ in range(max_tries):
        theta_end = random_theta(rng, rig)
        if np.abs(theta_end - theta_start).sum() > theta_thre:
            return theta_end
    raise ValueError(
        f"no θ_end within the joint limits is more than θ_thre = {np.degrees(theta_thre):.1f}° "
        "(L1) from θ_start; lower theta_thre or widen the joint limits"
    )


def place_object(
    rng: np.random.Generator,
    rig: RigConfig,
    wire: Wire | None,
    theta_start: NDArray[np.float64],
    theta_end: NDArray[np.float64],
    cfg: PlacementConfig,
) -> NDArray[np.float64] | None:
    """(d): an object position (near the swept tool or uniform), None if no valid spot was drawn."""
    frame = task_frame(rig)
    r = rig.object.radius
    (x0, x1), (y0, y1) = frame.x_range, frame.y_range
    near = wire is not None and rng.random() < cfg.near_fraction
    for _ in range(cfg.tries):
        if near:
            assert wire is not None
            theta = theta_start + rng.random() * (theta_end - theta_start)
            point_t = _point_along(wire.points, rng.random())
            xy = tool_to_world(rig, theta, point_t[None])[0] + rng.normal(0.0, cfg.near_jitter, 2)
        else:
            xy = np.array([rng.uniform(x0 + r, x1 - r), rng.uniform(y0 + r, y1 - r)])
        if not frame.contains(xy, margin=r):
            continue
        if clearance(rig, wire, theta_start, xy) < cfg.min_clearance:
            continue
        return xy
    return None


def _point_along(points: NDArray[np.float64], fraction: float) -> NDArray[np.float64]:
    """The point at `fraction` of the polyline's arc length (uniform along the wire)."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    target = fraction * s[-1]
    return np.array([np.interp(target, s, points[:, 0]), np.interp(target, s, points[:, 1])])


def draw_pairs(rng: np.random.Generator, n_frames: int, c_seq: int) -> NDArray[np.int64]:
    """Pair 0 = (start, end); then C_seq pairs F_from < F_to uniform over distinct frame pairs."""
    if n_frames < 2:
        raise ValueError("a kept move needs at least two frames (start and end)")
    a = rng.integers(0, n_frames, c_seq)
    b = rng.integers(0, n_frames - 1, c_seq)
    b = b + (b >= a)
    seq = np.stack([np.minimum(a, b), np.maximum(a, b)], axis=1)
    return np.concatenate([[[0, n_frames - 1]], seq]).astype(np.int64)
