"""Cheap, model-free checks of candidates: does the start clear the object, does the move touch it.

Tool-Net can predict a push from a tool that never reaches the object, or from a start pose
parked on top of it (in the first prototype 17 % of the paper's B = 100 answers
were infeasible). Geometry answers both questions exactly and costs microseconds per candidate, so the
toolstudio variant applies them to every candidate of every iteration, and the paper variant's
answer is judged with them.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from toolstudio.collision import clearance_poses
from toolstudio.config import RigConfig
from toolstudio.geometry import tool_frame
from toolstudio.wire import Wire

SWEEP_POSES = 16  # poses along a move at which contact is checked (≈ 3° apart for a 45° move)


class ToolShape:
    """The tool as geometry: a wire (capsules) or the white pixels of a tool image."""

    def __init__(self, rig: RigConfig, wire: Wire | None = None, image: NDArray | None = None):
        self.rig = rig
        self.wire = wire
        self._pixels: NDArray[np.float64] | None = None
        if wire is None and image is not None:
            rows, cols = np.nonzero(np.asarray(image) > 0)
            frame = tool_frame(rig)
            self._pixels = frame.to_metres(np.stack([cols + 0.5, rows + 0.5], axis=1))
            self._half = min(frame.pixel_size) / 2

    def clearance(self, thetas: NDArray, xy: NDArray) -> NDArray[np.float64]:
        """(N,) gap [m] between the object at xy and arm + tool at each pose (N, n)."""
        thetas = np.atleast_2d(thetas)
        gap = clearance_poses(self.rig, self.wire, thetas, xy)
        if self._pixels is not None and len(self._pixels):
            from toolstudio.geometry import joint_positions

            tip = joint_positions(self.rig, thetas)[:, -1]
            phi = thetas.sum(axis=1)
            c, s = np.cos(phi)[:, None], np.sin(phi)[:, None]
            q = self._pixels
            wx = tip[:, :1] + c * q[None, :, 0] - s * q[None, :, 1]
            wy = tip[:, 1:] + s * q[None, :, 0] + c * q[None, :, 1]
            d = np.hypot(wx - xy[0], wy - xy[1]).min(axis=1) - self._half - self.rig.object.radius
            gap = np.minimum(gap, d)
        return gap


def start_and_contact(
    shape: ToolShape, u: NDArray, xy: NDArray, n_poses: int = SWEEP_POSES
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """For trajectories u (N, 2n): clearance at θ_start, and the least clearance along the move.

    A move touches the object when the least clearance over the interpolated poses is ≤ 0
    (the object is considered where it starts: a necessary condition for moving it at all).
    """
    u = np.atleast_2d(u)
    n = u.shape[1] // 2
    s = np.linspace(0.0, 1.0, n_poses)[None, :, None]
    poses = u[:, None, :n] + s * (u[:, None, n:] - u[:, None, :n])  # (N, P, n)
    gap = shape.clearance(poses.reshape(-1, n), np.asarray(xy, dtype=float)).reshape(len(u), -1)
    return gap[:, 0], gap[:, 1:].min(axis=1)


def penalties(
    shape: ToolShape,
    u: NDArray,
    start: NDArray,
    moves: bool,
    margin: float,
    penalty: float,
) -> tuple[NDArray[np.float64], NDArray[np.bool_], NDArray[np.bool_]]:
    """Penalty per trajectory (N,), and which start poses are infeasible / moves never touch."""
    gap0, gap_move = start_and_contact(shape, u, start)
    infeasible = gap0 < margin
    no_contact = (gap_move > 0) if moves else np.zeros(len(u), dtype=bool)
    return penalty * (infeasible.astype(float) + no_contact.astype(float)), infeasible, no_contact
