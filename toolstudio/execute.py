"""Executing a tool + trajectory on the simulated rig, as a trial on the real rig would go.

The arm first goes to θ_start with no object on the table, then the object is placed at the
task's start; if the arm or wire already covers that spot the trial is infeasible and counts as
"object not moved" (d_chamfer of the start image to the target).

Trials differ by seeded perturbations (`Perturbation`) of what a real rig brings and the
simulator leaves out: where the object is put, table and contact friction, the object's mass and
size, the hand-bending error of the wire, and the arm's tracking error at θ_end. The check that
chooses an answer, the confirmation trials that judge it and `toolstudio execute` all draw from
this one model, each from its own random stream (`Stream`), so no trial that chose an answer
ever judges it.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from enum import IntEnum

import numpy as np
from numpy.typing import ArrayLike, NDArray

from toolstudio.config import RigConfig
from toolstudio.imaging import SUCCESS_CHAMFER, Image, chamfer
from toolstudio.layout import Task
from toolstudio.rig.base import MoveRecord, ObjectVariation, Rig, RigErrors
from toolstudio.rig.sim import SimRig, render_object_image
from toolstudio.wire import Wire, WireError

__all__ = [
    "SUCCESS_CHAMFER",
    "Perturbation",
    "Stream",
    "TaskExecution",
    "Trial",
    "draw_trial",
    "execute_task",
    "hand_bent",
    "run_trial",
]


class Stream(IntEnum):
    """Who draws a trial's perturbation: each has its own random stream, so the trials that
    choose an answer (the check) and those that judge it (the confirmation, `execute`) share no
    draw, whatever their seeds and trial numbers."""

    CHECK = 0
    CONFIRM = 1
    EXECUTE = 2


@dataclass(frozen=True)
class Perturbation:
    """The robust trial model: how one trial's world differs from the nominal simulator.

    Why these ranges: they are what a person's rig brings (a hand-placed object ±5 mm, a
    table and an object whose frictions, mass and size are not the simulator's, a wire bent by
    hand, servos that stop within their tolerance). An answer chosen and judged over them says
    how often it works on rigs like the simulator, not on the simulator alone. A physical rig
    applies only the placement; the rest is what it really is.
    """

    position: float = 0.005  # [m] radius of the object's start offset (uniform in a disc)
    friction: float = 0.4  # ± fraction of table friction, and independently of contact friction
    mass: tuple[float, float] = (0.7, 1.5)  # × the object's mass (uniform)
    diameter: float = 0.10  # ± fraction of the object's diameter
    bend_deg: float = 4.0  # ± [°] on each bend of the wire (hand bending)
    straight_mm: float = 2.0  # ± [mm] on each straight piece
    springback: float = 0.05  # every bend opens by up to this fraction (one draw per trial)
    tracking_deg: float = 0.5  # ± [°] on each joint at θ_end (the servos' tracking error)
    # A world's own hardware, the same in every trial (`RigErrors`): none in the simulator's.
    camera_offset: tuple[float, float] = (0.0, 0.0)  # [m] where the camera sees the table
    camera_rotation_deg: float = 0.0  # [°] how it sees it turned, about the workspace's centre
    backlash_deg: float = 0.0  # [°] the play of each joint's gears

    def __post_init__(self) -> None:
        lo, hi = self.mass
        numbers = (self.position, self.friction, self.diameter, self.bend_deg, self.straight_mm)
        if not all(math.isfinite(v) and v >= 0 for v in (*numbers, self.springback)):
            raise ValueError("perturbation ranges must be finite and ≥ 0")
        if not (0 < lo <= hi and math.isfinite(hi)) or self.friction >= 1 or self.diameter >= 1:
            raise ValueError("perturbation: mass factors 0 < lo ≤ hi, friction and diameter < 1")
        if not (0 <= self.springback < 1 and 0 <= self.tracking_deg < 10):
            raise ValueError("perturbation: springback in [0, 1), tracking under 10°")
        if not math.hypot(*self.camera_offset) <= 0.05:  # NaN too
            raise ValueError("perturbation: the camera offset must be within 50 mm")
        if not abs(self.camera_rotation_deg) <= 30:
            raise ValueError("perturbation: the camera rotation must be within ±30°")
        if not 0 <= self.backlash_deg < 10:
            raise ValueError("perturbation: the backlash must be in [0°, 10°)")

    def rig_errors(self) -> RigErrors:
        """What a simulated rig applies itself in every trial: the camera's and the gears'."""
        return RigErrors(
            self.camera_offset,
            math.radians(self.camera_rotation_deg),
            math.radians(self.backlash_deg),
        )

    @classmethod
    def nominal(cls) -> Perturbation:
        """Placement ±3 mm and friction ±20 % only, the ranges of toolstudio's trials before the
        robust model (table and contact friction are now drawn apart, so not the very draws):
        the world that trained the model, jittered."""
        return cls(0.003, 0.2, (1.0, 1.0), 0.0, 0.0, 0.0, 0.0, 0.0)

    @property
    def bends_wire(self) -> bool:
        return bool(self.bend_deg or self.straight_mm or self.springback)

    def to_json(self) -> dict:
        return asdict(self) | {"mass": list(self.mass), "camera_offset": list(self.camera_offset)}

    @classmethod
    def from_json(cls, data: dict) -> Perturbation:
        data = dict(data)
        for key in ("mass", "camera_offset"):
            if key in data:
                data[key] = tuple(data[key])
        return cls(**data)


@dataclass(frozen=True)
class TrialWorld:
    """One trial's draw of the perturbation (what `execute_task` applied)."""

    start: tuple[float, float]
    variation: ObjectVariation
    theta_offset: tuple[float, ...]  # [rad] added to θ_end
    wire: Wire  # the wire as this trial's hand bent it


def draw_trial(
    perturbation: Perturbation,
    rng: np.random.Generator,
    start: ArrayLike,
    wire: Wire,
    rig_config: RigConfig,
) -> TrialWorld:
    """Every term of `perturbation` for one trial, drawn in a fixed order from `rng`."""
    p = perturbation
    r = p.position * np.sqrt(rng.uniform())
    a = rng.uniform(0, 2 * np.pi)
    xy = np.asarray(start, dtype=float) + r * np.array([np.cos(a), np.sin(a)])
    table, contact = 1.0 + rng.uniform(-p.friction, p.friction, 2)
    mass = rng.uniform(*p.mass)
    diameter = 1.0 + rng.uniform(-p.diameter, p.diameter)
    offset = np.radians(p.tracking_deg) * rng.uniform(-1, 1, rig_config.arm.n_joints)
    variation = ObjectVariation(float(table), float(contact), float(mass), float(diameter))
    bent = hand_bent(wire, p, rng, rig_config) if p.bends_wire else wire
    return TrialWorld((float(xy[0]), float(xy[1])), variation, tuple(map(float, offset)), bent)


def hand_bent(
    wire: Wire, perturbation: Perturbation, rng: np.random.Generator, rig_config: RigConfig
) -> Wire:
    """The wire as a hand bends it: each bend off by ± `bend_deg` and opened by the springback,
    each straight ± `straight_mm` (corner to corner). A draw whose shape leaves the tool frame
    is drawn again (up to `HAND_BEND_DRAWS` times: near the frame's edge the error is not
    skipped, which would favour such wires); a wire with no bend plan (a foreign polyline) is
    used as designed."""
    from toolstudio.fabricate.rules import BendPlan, BendRules

    if wire.corners is None:
        return wire
    rules = BendRules.from_rig(rig_config)
    for _ in range(HAND_BEND_DRAWS):  # a hand keeps a wire in the mount's frame: draw again
        bent = BendPlan(_bent_corners(wire.corners, perturbation, rng), rules).wire(wire.family)
        try:
            bent.check_fits(rig_config)
        except WireError:
            continue
        return bent
    return wire  # a wire at the frame's edge whose every draw leaves it: bent as designed


HAND_BEND_DRAWS = 5


def _bent_corners(
    pts: NDArray[np.float64], perturbation: Perturbation, rng: np.random.Generator
) -> NDArray[np.float64]:
    seg = np.diff(pts, axis=0)
    lengths = np.linalg.norm(seg, axis=1)
    headings = np.arctan2(seg[:, 1], seg[:, 0])
    turns = np.angle(np.exp(1j * np.diff(headings)))
    p = perturbation
    spring = 1.0 - rng.uniform(0.0, p.springback)
    turns = turns * spring + np.radians(p.bend_deg) * rng.uniform(-1, 1, len(turns))
    lengths = np.maximum(lengths + p.straight_mm / 1000 * rng.uniform(-1, 1, len(lengths)), 1e-3)
    h = headings[0] + np.concatenate([[0.0], np.cumsum(turns)])
    return np.vstack([pts[:1], pts[0] + np.cumsum(lengths[:, None] * _unit(h), axis=0)])


def _unit(angles: NDArray[np.float64]) -> NDArray[np.float64]:
    return np.stack([np.cos(angles), np.sin(angles)], axis=1)


@dataclass
class Trial:
    final_xy: list[float]
    chamfer: float
    infeasible: bool
    events: list[str] = field(default_factory=list)
    # θ, s and the object's position at every frame of the move, when it was recorded (not saved)
    move: MoveRecord | None = field(default=None, repr=False, compare=False)
    # where the object was placed (the perturbed start): an exported trial's first state
    start_xy: list[float] | None = None

    def to_json(self) -> dict:
        return {
            "start_xy": self.start_xy,
            "final_xy": self.final_xy,
            "chamfer": self.chamfer,
            "infeasible": self.infeasible,
            "events": list(self.events),
        }


@dataclass
class TaskExecution:
    name: str
    trials: list[Trial]

    @property
    def chamfers(self) -> np.ndarray:
        return np.array([t.chamfer for t in self.trials])

    def summary(self, success_chamfer: float = SUCCESS_CHAMFER) -> dict:
        c = self.chamfers
        return {
            "mean": float(c.mean()),
            "var": float(c.var()),
            "sd": float(c.std()),
            "success": float(np.mean(c < success_chamfer)),
            "trials": [float(v) for v in c],
            "infeasible": int(sum(t.infeasible for t in self.trials)),
            "events": sorted({e for t in self.trials for e in t.events}),
        }

    def to_json(self) -> dict:
        return {
            "name": self.name,
            "final_chamfer": self.summary(),
            "details": [t.to_json() for t in self.trials],
        }


def execute_task(
    rig_config: RigConfig,
    wire: Wire,
    theta_start: ArrayLike,
    theta_end: ArrayLike,
    task: Task,
    trials: int = 5,
    seed: int = 0,
    perturbation: Perturbation | None = None,
    rig: Rig | None = None,
    on_move: Callable[[MoveRecord], None] | None = None,
    first_trial: int = 0,
    stream: Stream = Stream.EXECUTE,
    on_trial: Callable[[int], None] | None = None,
) -> TaskExecution:
    """Run one task `trials` times; trial k draws from (seed, stream, k), so results are
    reproducible and the streams never share a draw.

    `first_trial` numbers the trials on from an earlier call on the same seed: a check that
    wants three more trials of a candidate gets new perturbations, not the first ones again.

    `on_move` receives every feasible trial's move with θ and s at each frame: an execution is
    a data point like a collected move, which is how the closed loop (`optimize/closed_loop.py`)
    learns from what its candidates really did. `on_trial(n)` hears that n trials of this call
    are done (progress, with no move recorded for it).

    On a physical rig (`rig` not a SimRig) the arm moves to θ_start instead of jumping there, the
    object is placed at the perturbed start by whoever places objects, and friction cannot be
    scaled: its trials differ by what really varies.
    """
    perturbation = perturbation or Perturbation()
    rig = rig or SimRig(rig_config)
    simulated = rig.free_staging  # only a simulator can vary its object, friction and servos
    target = render_object_image(rig_config, task.target)  # where the task says: no camera error
    out = []
    attached: Wire | None = None
    with _errors_of(rig, perturbation if simulated else None):
        for k in range(first_trial, first_trial + trials):
            rng = np.random.default_rng([seed, int(stream), k])
            world = draw_trial(perturbation, rng, task.start, wire, rig_config)
            tool = world.wire if simulated else wire
            if tool is not attached:
                rig.attach_tool(tool)
                attached = tool
            trial = _run_world(
                rig, rig_config, world, theta_start, theta_end, target, simulated, on_move
            )
            if on_move is not None and trial.move is not None:
                on_move(trial.move)
            out.append(trial)
            if on_trial is not None:
                on_trial(len(out))
        if attached is not wire:
            rig.attach_tool(wire)
    return TaskExecution(task.name, out)


def _run_world(
    rig: Rig,
    rig_config: RigConfig,
    world: TrialWorld,
    theta_start: ArrayLike,
    theta_end: ArrayLike,
    target: Image,
    simulated: bool,
    on_move: Callable[[MoveRecord], None] | None,
) -> Trial:
    """One trial in its drawn world: on a simulator with the world's tracking error at θ_end
    and its object variation; on a physical rig as the rig itself varies."""
    end = np.asarray(theta_end, dtype=float)
    if simulated:
        end = _within_limits(rig_config, end + np.asarray(world.theta_offset))
    return run_trial(
        rig,
        theta_start,
        end,
        world.start,
        target,
        variation=world.variation if simulated else None,
        record=on_move is not None,
    )


@contextmanager
def _errors_of(rig: Rig, perturbation: Perturbation | None) -> Iterator[None]:
    """The world's camera and gear errors on a simulated `rig` while its trials run (None: a
    physical rig, whose own are real); the rig is its plain self again afterwards."""
    if perturbation is None:
        yield
        return
    rig.set_errors(perturbation.rig_errors())
    try:
        yield
    finally:
        rig.set_errors(RigErrors())


def _within_limits(rig_config: RigConfig, theta: NDArray[np.float64]) -> NDArray[np.float64]:
    """A tracking error never takes a joint past its limit (the driver would refuse it)."""
    arm = rig_config.arm
    return np.clip(theta, np.asarray(arm.theta_min), np.asarray(arm.theta_max))


def run_trial(
    rig: Rig,
    theta_start: ArrayLike,
    theta_end: ArrayLike,
    start: ArrayLike,
    target: Image,
    friction_scale: float = 1.0,
    record: bool = False,
    variation: ObjectVariation | None = None,
) -> Trial:
    """One execution: the arm to θ_start over an empty table, the object at `start`, the move to
    θ_end, scored by d_chamfer of the final task image to `target`.

    Every execution goes through here (the perturbed trials, the studio's execution on its own
    rig), so they all stage the scene the same way. A start the arm or wire already covers is
    infeasible: the object cannot be put there, and the trial scores the start image. With
    `record`, the move's frames (θ, s, object position) come back in `Trial.move`.
    """
    rig.remove_object()
    rig.go_to(theta_start)
    rig.take_events()
    start = np.asarray(start, dtype=float)
    events = rig.place_object(start, friction_scale, variation)
    if "overlap" in events:
        s = rig.task_image()
        rig.take_events()
        placed = list(map(float, start))
        return Trial(placed, chamfer(s, target), True, ["overlap"], start_xy=placed)
    move = rig.move(theta_end, record=record)
    final = rig.object_position()
    s = rig.task_image()
    final_xy = [float("nan")] * 2 if final is None else list(map(float, final))
    return Trial(
        final_xy,
        chamfer(s, target),
        False,
        move.events,
        move if record else None,
        list(map(float, start)),
    )
