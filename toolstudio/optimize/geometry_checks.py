"""Cheap, model-free checks of candidates: does the start clear the object, does the move touch it.

Tool-Net can predict a push from a tool that never reaches the object, or from a start pose
parked on top of it (in the first prototype 17 % of the paper's B = 100 answers
were infeasible). Geometry answers both questions exactly and costs microseconds per candidate, so the
toolstudio variant applies them to every candidate of every iteration, and the paper variant's
answer is judged with them.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from toolstudio.collision import clearance_groups, clearance_poses
from toolstudio.config import RigConfig
from toolstudio.geometry import tool_frame
from toolstudio.optimize import wire_geometry
from toolstudio.wire import Wire

SWEEP_POSES = 16  # poses along a move at which contact is checked (≈ 3° apart for a 45° move)


class ToolShape:
    """The tool as geometry: a wire (capsules) or the white pixels of a tool image."""

    def __init__(self, rig: RigConfig, wire: Wire | None = None, image: NDArray | None = None):
        self.rig = rig
        self.wire = wire
        self._pixels: NDArray[np.float64] | None = None
        self._reach: float | None = None
        self._table: tuple[wire_geometry.Clouds, int] | None = None
        if wire is None and image is not None:
            rows, cols = np.nonzero(np.asarray(image) > 0)
            frame = tool_frame(rig)
            self._pixels = frame.to_metres(np.stack([cols + 0.5, rows + 0.5], axis=1))
            self._half = min(frame.pixel_size) / 2

    @property
    def reach(self) -> float:
        """The wire's farthest point from the mount, as `collision._maybe_near` measures it;
        kept, since a wire is screened every generation it survives."""
        if self._reach is None:
            q = self.wire.points if self.wire is not None else np.zeros((1, 2))
            self._reach = float(np.sqrt((q * q).sum(axis=1)).max())
        return self._reach

    def table(self) -> tuple[wire_geometry.Clouds, int]:
        """Its wire alone as `clearance_rows`'s table, and its slot there (−1: no wire); kept,
        since a new wire's 48 starts per task are screened against it alone (`penalties`)."""
        if self._table is None:
            if self.wire is None:
                self._table = wire_geometry.clouds([], []), -1
            else:
                self._table = wire_geometry.clouds([self.wire.points], [self.reach]), 0
        return self._table

    def clearance(self, thetas: NDArray, xy: NDArray) -> NDArray[np.float64]:
        """(N,) gap [m] between the object at xy and arm + tool at each pose (N, n)."""
        thetas = np.atleast_2d(thetas)
        return self.with_pixels(thetas, xy, clearance_poses(self.rig, self.wire, thetas, xy))

    def with_pixels(self, thetas: NDArray, xy: NDArray, gap: NDArray) -> NDArray[np.float64]:
        """`gap` (N,) of arm + wire at poses θ (N, n), lowered by a tool image's pixels."""
        if self._pixels is None or not len(self._pixels):
            return gap
        from toolstudio.geometry import joint_positions

        tip = joint_positions(self.rig, thetas)[:, -1]
        phi = thetas.sum(axis=1)
        c, s = np.cos(phi)[:, None], np.sin(phi)[:, None]
        q = self._pixels
        wx = tip[:, :1] + c * q[None, :, 0] - s * q[None, :, 1]
        wy = tip[:, 1:] + s * q[None, :, 0] + c * q[None, :, 1]
        d = np.hypot(wx - xy[0], wy - xy[1]).min(axis=1) - self._half - self.rig.object.radius
        return np.minimum(gap, d)


def sweep(u: NDArray, n_poses: int = SWEEP_POSES) -> NDArray[np.float64]:
    """The poses (..., P, n) along trajectories u (..., 2n), from θ_start to θ_end."""
    n = u.shape[-1] // 2
    s = _steps(n_poses)
    return u[..., None, :n] + s * (u[..., None, n:] - u[..., None, :n])


@functools.lru_cache(maxsize=8)
def _steps(n_poses: int) -> NDArray[np.float64]:
    s = np.linspace(0.0, 1.0, n_poses)[:, None]
    s.flags.writeable = False
    return s


def start_and_contact(
    shape: ToolShape, u: NDArray, xy: NDArray, n_poses: int = SWEEP_POSES
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """For trajectories u (N, 2n): clearance at θ_start, and the least clearance along the move.

    A move touches the object when the least clearance over the interpolated poses is ≤ 0
    (the object is considered where it starts: a necessary condition for moving it at all).
    """
    u = np.atleast_2d(u)
    gap0, gap_move = sweep_groups([shape], u[None], np.asarray(xy, dtype=float)[None], n_poses)
    return gap0[0], gap_move[0]


def sweep_groups(
    shapes: Sequence[ToolShape],
    u: NDArray,
    xy: NDArray,
    n_poses: int = SWEEP_POSES,
    floors: tuple[NDArray, NDArray] | None = None,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """`start_and_contact` of G (tool, object) groups in one pass: u (G, N, 2n), xy (G, 2) →
    (G, N) each. The toolstudio variant screens every wire and task of an iteration at once.
    `floors` (G,) for the start pose and for the move: the gaps are then exact only where that
    decides their side of the floor (`clearance_groups`)."""
    g, m, n = u.shape[0], u.shape[1], u.shape[2] // 2
    poses = sweep(u, n_poses).reshape(g, m * n_poses, n)
    floor: NDArray | None = None
    if floors is not None:
        floor = np.empty((g, m, n_poses))
        floor[..., 0], floor[..., 1:] = floors[0][:, None], floors[1][:, None, None]
        floor = floor.reshape(g, m * n_poses)
    gap = _gaps(shapes, poses, xy, floor)
    for k, sh in enumerate(shapes):
        gap[k] = sh.with_pixels(poses[k], xy[k], gap[k])
    gap = gap.reshape(g, m, n_poses)
    return gap[..., 0], gap[..., 1:].min(axis=-1)


def _gaps(
    shapes: Sequence[ToolShape], poses: NDArray, xy: NDArray, floor: NDArray | None
) -> NDArray[np.float64]:
    """`clearance_groups` of the shapes' wires (G, N) at poses (G, N, n): the compiled loop
    where it runs (the same bits), else numpy's."""
    rig, (g, n_poses) = shapes[0].rig, poses.shape[:2]
    if g == 1:  # one shape's screen: its own table, kept
        table, slot = shapes[0].table()
        rows = np.full(n_poses, slot, np.int32)
    else:
        table, rows = _table(shapes, n_poses)
    p = np.repeat(np.asarray(xy, dtype=float), n_poses, axis=0)
    fl = None if floor is None else floor.reshape(-1)
    out = wire_geometry.clearance_rows(rig, table, rows, poses.reshape(g * n_poses, -1), p, fl)
    if out is None:
        return clearance_groups(rig, [sh.wire for sh in shapes], poses, xy, floor)
    return out.reshape(g, n_poses)


def _table(
    shapes: Sequence[ToolShape], n_poses: int
) -> tuple[wire_geometry.Clouds, NDArray[np.int32]]:
    """The shapes' distinct wires as one table, and each of the G × `n_poses` rows' slot."""
    distinct: dict[int, Wire] = {}  # a member's shape is repeated for each of its tasks
    reach: list[float] = []
    for sh in shapes:
        if sh.wire is not None and id(sh) not in distinct:
            distinct[id(sh)] = sh.wire
            reach.append(sh.reach)
    slot = {key: k for k, key in enumerate(distinct)}
    table = wire_geometry.clouds([w.points for w in distinct.values()], reach)
    wire = np.array([-1 if sh.wire is None else slot[id(sh)] for sh in shapes], np.int32)
    return table, np.repeat(wire, n_poses)


def penalties(
    shape: ToolShape,
    u: NDArray,
    start: NDArray,
    moves: bool,
    margin: float,
    penalty: float,
) -> tuple[NDArray[np.float64], NDArray[np.bool_], NDArray[np.bool_]]:
    """Penalty per trajectory (N,), and which start poses are infeasible / moves never touch."""
    u = np.atleast_2d(u)
    start = np.asarray(start, dtype=float)[None]
    pen, infeasible, no_contact = penalty_groups(
        [shape], u[None], start, np.array([moves]), margin, penalty
    )
    return pen[0], infeasible[0], no_contact[0]


def penalty_groups(
    shapes: Sequence[ToolShape],
    u: NDArray,
    start: NDArray,
    moves: NDArray[np.bool_],
    margin: float,
    penalty: float,
) -> tuple[NDArray[np.float64], NDArray[np.bool_], NDArray[np.bool_]]:
    """`penalties` of G (tool, task) groups: u (G, N, 2n), the objects' starts (G, 2), whether
    each task moves its object (G,) → (G, N) each."""
    moves = np.asarray(moves, dtype=bool)
    floors = np.full(len(moves), float(margin)), np.where(moves, 0.0, -np.inf)
    gap0, gap_move = sweep_groups(shapes, u, start, floors=floors)
    infeasible = gap0 < margin
    no_contact = (gap_move > 0) & moves[:, None]
    return penalty * (infeasible.astype(float) + no_contact.astype(float)), infeasible, no_contact
