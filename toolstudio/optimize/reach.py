"""Geometric reachability of a task, checked before any optimisation runs.

Some targets cannot be reached by any tool: with θ₂ ∈ ±45° the link-2 tip stays 0.232–0.25 m from
the base, so a tool point's distance from the base changes little over a move, and the tool frame
bounds where tool points can be. Two necessary conditions, both computed from the rig only:

1. *Position*: the object's start and target must lie where some tool point can be (within the
   tool frame, no farther from the mount than the longest wire) at some pose, inflated by the
   object radius plus the success tolerance.
2. *Carry*: one tool point must be able to go from touching the object at its start to touching it
   at its target in a single move. For a tool point q the pose enters only through θ₁ (a rotation
   about the base, which keeps distances) and θ₂, so q's distance from the base r_q(θ₂) sweeps an
   interval as θ₂ spans its limits, and its bearing spans θ₁'s range on top. A task is carried
   only if some q has r_q passing through both |start| + o and |target| + o (o: where on the
   object's rim it touches, the same at both ends; the target end within the success tolerance)
   while the bearing of each is reachable.

The carry condition ignores the object sliding along the wire, which can add a little radial
motion; only the success tolerance (`SUCCESS_CHAMFER` ≈ 2 cm at the target) is allowed for it. So a task
flagged unreachable needs a radial carry no tool point can make; a task that passes may still be
hard. This is a screen, not a proof of feasibility.

The same module draws it (`reachable_mask`, `region_outline`): the set of object centres within
one object radius of some point a wire can occupy (inside the tool frame, no farther from the
mount than the longest wire) at some pose within the joint limits, i.e. condition 1 pictured, on
a 2 mm grid over sampled poses. The studio's scene and the Rerun recording both draw this
region, so a target outside it is one `check_task` flags, whoever shows it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np
from numpy.typing import NDArray

from toolstudio.config import RigConfig
from toolstudio.geometry import ImageFrame, joint_positions, task_frame
from toolstudio.layout import Layout, Task

SUCCESS_TOLERANCE = 0.02  # [m] centre error that still scores below SUCCESS_CHAMFER (≈ 100 px)
GRID_TOLERANCE = 0.006  # [m] the resolution of the tool-point grid below


@dataclass(frozen=True)
class Reach:
    """The screen's answer for one task. `decided` False: the screen does not model this rig
    (not a 2-joint arm), so it proves nothing and `reachable` stays True: only a task the screen
    can prove out of reach is ever flagged or refused."""

    reachable: bool
    reason: str  # empty when reachable
    radial_change: float  # |target| − |start| from the base [m]
    max_radial_carry: float  # the largest radial change any tool point can make in one move [m]
    decided: bool = True


def _tool_points(rig: RigConfig, n: int = 41) -> NDArray[np.float64]:
    """Candidate tool points: a grid over the tool frame within a wire length of the mount."""
    tc = rig.tool
    xs = np.linspace(tc.x_range[0], tc.x_range[1], n)
    ys = np.linspace(tc.y_range[0], tc.y_range[1], n)
    q = np.stack(np.meshgrid(xs, ys), axis=-1).reshape(-1, 2)
    return q[np.linalg.norm(q, axis=1) <= tc.max_length]


def _polar_sweeps(rig: RigConfig, q: NDArray, n_theta: int = 61) -> tuple[NDArray, NDArray]:
    """Distance from the base and bearing of each tool point, for θ₁ = 0 and θ₂ on a grid.

    Returns r (Q, n_theta) and bearing (Q, n_theta) [rad, CCW from +y]; θ₁ adds to the bearing.
    """
    if rig.arm.n_joints != 2:
        raise ValueError("the reachability screen models a 2-joint arm")
    l1, l2 = rig.arm.link_lengths
    th2 = np.linspace(rig.arm.theta_min[1], rig.arm.theta_max[1], n_theta)
    c, s = np.cos(th2)[None, :], np.sin(th2)[None, :]
    # tool frame at θ₁ = 0: origin at joint 2 + l2 along link 2, rotated by θ₂ (see geometry).
    px = q[:, :1] + 0.0
    py = q[:, 1:] + l2
    wx = c * px - s * py
    wy = s * px + c * py + l1
    wx = wx + rig.arm.base[0]
    wy = wy + rig.arm.base[1]
    r = np.hypot(wx - rig.arm.base[0], wy - rig.arm.base[1])
    bearing = np.arctan2(-(wx - rig.arm.base[0]), wy - rig.arm.base[1])
    return r, bearing


@lru_cache(maxsize=4)
def _sweeps(rig: RigConfig) -> tuple[NDArray, NDArray]:
    """`_polar_sweeps` of the tool-point grid, once per rig: half of a screen's cost, and the
    nearest-target search screens a dozen targets on the same rig."""
    r, bearing = _polar_sweeps(rig, _tool_points(rig))
    r.setflags(write=False)
    bearing.setflags(write=False)
    return r, bearing


def check_task(
    rig: RigConfig,
    task: Task,
    tolerance: float = SUCCESS_TOLERANCE,
    grid_tolerance: float = GRID_TOLERANCE,
) -> Reach:
    """Screen one task; `tolerance` is how far from the target the object may end."""
    if rig.arm.n_joints != 2:
        return Reach(True, "", 0.0, 0.0, decided=False)
    r, bearing = _sweeps(rig)
    base = np.asarray(rig.arm.base)
    th1_lo, th1_hi = rig.arm.theta_min[0], rig.arm.theta_max[0]
    radius = rig.object.radius

    def near(xy: tuple[float, float], offset: float, slack: float) -> NDArray[np.bool_]:
        """(Q, n_theta): q at that θ₂ can be `offset` beyond xy (radially) for some θ₁."""
        d = np.asarray(xy) - base
        r_xy = float(np.hypot(*d))
        b_xy = np.arctan2(-d[0], d[1])
        ang_slack = (radius + slack) / max(r_xy, 1e-6)  # contact anywhere on the object's rim
        th1 = b_xy - bearing
        ang_ok = (th1 >= th1_lo - ang_slack) & (th1 <= th1_hi + ang_slack)
        return (np.abs(r - (r_xy + offset)) <= slack) & ang_ok

    r_start = float(np.hypot(*(np.asarray(task.start) - base)))
    r_target = float(np.hypot(*(np.asarray(task.target) - base)))
    carry = float(np.max(r.max(axis=1) - r.min(axis=1)))
    change = r_target - r_start
    offsets = np.linspace(-radius, radius, 9)  # where on the rim the carrying point touches
    for name, xy, slack in (
        ("start", task.start, grid_tolerance),
        ("target", task.target, tolerance),
    ):
        if not any(near(xy, o, slack + radius).any() for o in (0.0,)):
            return Reach(
                False,
                f"the object's {name} {list(xy)} lies where no tool point can be (tool frame "
                f"{list(rig.tool.x_range)} × {list(rig.tool.y_range)} m, joints within limits)",
                change,
                carry,
            )
    for o in offsets:
        a = near(task.start, o, grid_tolerance).any(axis=1)
        b = near(task.target, o, tolerance).any(axis=1)
        if (a & b).any():
            return Reach(True, "", change, carry)
    return Reach(
        False,
        f"the task needs a radial carry of {change * 100:+.1f} cm from the base "
        f"({r_start:.3f} → {r_target:.3f} m); with the joints within their limits a tool point's "
        f"distance from the base changes by at most {carry * 100:.1f} cm in one move, and no "
        f"point passes both radii at reachable bearings (within {tolerance * 100:.0f} cm)",
        change,
        carry,
    )


NEAREST_SAMPLES = 8  # coarse steps along start → target, then bisection between two of them
NEAREST_BISECTIONS = 8  # ≈ 0.5 mm on a 13 cm move


def nearest_target(rig: RigConfig, task: Task) -> tuple[float, float] | None:
    """The reachable target closest to `task.target` on the line from the object's start to it
    (None: the start itself is out of reach, so no target helps; move the start).

    Why along the line: a user who asked for a move wants as much of it as the rig can give,
    in the same direction, and the screen is monotone enough along it that a coarse scan then
    a bisection finds the far end of the reachable stretch in ~16 screens (≈ 0.1 s). The answer
    is always one `check_task` accepts.
    """
    start, target = np.asarray(task.start, float), np.asarray(task.target, float)

    def at(s: float) -> tuple[float, float]:
        p = start + s * (target - start)
        return float(p[0]), float(p[1])

    def ok(s: float) -> bool:
        return check_task(rig, Task(task.name, task.start, at(s))).reachable

    if ok(1.0):
        return at(1.0)
    if not ok(0.0):
        return None
    steps = np.linspace(0.0, 1.0, NEAREST_SAMPLES + 1)
    lo = next(float(s) for s in steps[-2::-1] if ok(float(s)))  # steps[0] is ok
    hi = lo + 1.0 / NEAREST_SAMPLES
    for _ in range(NEAREST_BISECTIONS):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if ok(mid) else (lo, mid)
    return at(lo)


@dataclass(frozen=True)
class ReachScreen:
    """The screen of a whole layout: each task's `Reach` and, for those out of reach, the
    nearest reachable target (`nearest_target`). A layout is refused when any task is out of
    reach: its tool must do every task (docs/optimizer.md, "Out of reach")."""

    reach: dict[str, Reach]
    nearest: dict[str, tuple[float, float] | None]

    @property
    def refused(self) -> bool:
        return not all(r.reachable for r in self.reach.values())

    def unreachable(self) -> dict[str, str]:
        """Task name → why no tool can do it."""
        return {name: r.reason for name, r in self.reach.items() if not r.reachable}


def screen_layout(
    layout: Layout,
    check: Callable[[RigConfig, Task], Reach] = check_task,
    nearest_of: Callable[[RigConfig, Task], tuple[float, float] | None] = nearest_target,
) -> ReachScreen:
    """Every task screened, and the nearest target searched for each one out of reach.

    `check` / `nearest_of`: `check_task` / `nearest_target` or a cache of them (the studio's
    editor: each task's screen is computed once per start and target)."""
    reach = {t.name: check(layout.rig, t) for t in layout.tasks}
    nearest = {
        t.name: nearest_of(layout.rig, t) for t in layout.tasks if not reach[t.name].reachable
    }
    return ReachScreen(reach, nearest)


# --- the region, drawn ----------------------------------------------------------------------
_SUPERSAMPLE = 4  # region grid = task image × 4 (≈ 2 mm cells)


def region_frame(rig: RigConfig) -> ImageFrame:
    return task_frame(rig).scaled(_SUPERSAMPLE)


@lru_cache(maxsize=4)
def reachable_mask(rig: RigConfig, n_tool: int = 31, n_theta: int = 61) -> NDArray[np.uint8]:
    """(H, W) 0/1 over `region_frame(rig)`: 1 where an object centre can be touched by a tool."""
    tc = rig.tool
    xs = np.linspace(tc.x_range[0], tc.x_range[1], n_tool)
    ys = np.linspace(max(tc.y_range[0], 0.0), tc.y_range[1], n_tool)
    q = np.stack(np.meshgrid(xs, ys), axis=-1).reshape(-1, 2)
    q = q[np.linalg.norm(q, axis=1) <= tc.max_length]
    grids = [
        np.linspace(lo, hi, n_theta if i == 0 else max(3, n_theta // 2))
        for i, (lo, hi) in enumerate(zip(rig.arm.theta_min, rig.arm.theta_max, strict=True))
    ]
    theta = np.stack(np.meshgrid(*grids, indexing="ij"), axis=-1).reshape(-1, rig.arm.n_joints)
    tips = joint_positions(rig, theta)[:, -1, :]  # (P, 2)
    phi = theta.sum(axis=1)
    c, s = np.cos(phi)[:, None], np.sin(phi)[:, None]
    # tool frame → table (geometry.tool_to_world, vectorised over poses)
    wx = c * q[None, :, 0] - s * q[None, :, 1] + tips[:, :1]
    wy = s * q[None, :, 0] + c * q[None, :, 1] + tips[:, 1:]
    frame = region_frame(rig)
    colrow = frame.to_pixel(np.stack([wx.ravel(), wy.ravel()], axis=-1))
    col, row = np.floor(colrow[:, 0]).astype(int), np.floor(colrow[:, 1]).astype(int)
    inside = (col >= 0) & (col < frame.size) & (row >= 0) & (row < frame.size)
    mask = np.zeros((frame.size, frame.size), np.uint8)
    mask[row[inside], col[inside]] = 1
    # Fill the gaps between sampled poses, then grow by the object radius (centres, not tools).
    px = frame.pixel_size[0]
    gap = max(3, int(np.ceil(0.03 / px)) | 1)
    mask = cv2.morphologyEx(
        mask, cv2.MORPH_CLOSE, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (gap, gap))
    )
    grow = int(np.ceil(rig.object.radius / px))
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * grow + 1, 2 * grow + 1))
    return cv2.dilate(mask, kernel)


def region_outline(rig: RigConfig) -> list[NDArray[np.float64]]:
    """Closed outlines of the reachable region, each (N, 2) in table metres."""
    mask = reachable_mask(rig)
    contours, _ = cv2.findContours(mask, cv2.RETR_LIST, cv2.CHAIN_APPROX_SIMPLE)
    frame = region_frame(rig)
    out = []
    for cnt in contours:
        if len(cnt) < 3:
            continue
        pts = frame.to_metres(cnt.reshape(-1, 2).astype(float) + 0.5)
        out.append(np.vstack([pts, pts[:1]]))
    return out
