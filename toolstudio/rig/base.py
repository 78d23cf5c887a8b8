"""What every rig offers, simulated or real: an arm, a camera, and the paper's images.

Collection, optimisation, execution and the studio talk only to these interfaces, so the pymunk
simulator and the Dynamixel + RealSense rig are interchangeable. The images themselves are always
made by `toolstudio.imaging.segment` from a camera frame: only where the frame comes from differs.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from toolstudio.config import RigConfig
from toolstudio.geometry import task_frame, tool_frame_in_world_at_zero, within_limits
from toolstudio.imaging import DEFAULT_THRESHOLDS, ColorThresholds, Image, segment
from toolstudio.wire import Wire

FrameCallback = Callable[[NDArray[np.float64]], None]


class JointLimitError(ValueError):
    """A joint command outside the limits; it is refused before it reaches any motor."""


class RigCapabilityError(RuntimeError):
    """The rig cannot do what was asked (e.g. draw past states on a physical rig)."""


@dataclass(frozen=True)
class ObjectVariation:
    """How one trial's object and table differ from the rig's nominal ones, as factors.

    Only a simulator can apply them (a real table and object are what they are): the robust
    check and the confirmation trials draw one per trial, so an answer is chosen and judged over
    the rigs it may meet, not the one rig that trained the model.
    """

    table_mu: float = 1.0  # × Coulomb friction object ↔ table
    contact_mu: float = 1.0  # × friction object ↔ arm / wire
    mass: float = 1.0  # × the object's mass
    diameter: float = 1.0  # × the object's diameter

    @classmethod
    def uniform(cls, friction_scale: float) -> ObjectVariation:
        """Table and contact friction scaled alike (the older trials' one factor)."""
        return cls(table_mu=friction_scale, contact_mu=friction_scale)


@dataclass(frozen=True)
class RigErrors:
    """Errors of a simulated rig's own hardware, the same in every trial of a world: a camera
    that sees the table a little off (a mis-calibrated camera), and gears with play.

    The camera draws what is at p where R(rotation)·(p − c) + c + offset is, c the centre of the
    task image's workspace, while the pipeline still reads its images with the calibration it
    believes. Backlash: each joint's output lies within ± backlash / 2 of its motor and is
    dragged along only once the motor has taken up the play, so a move that reverses a joint
    ends short by the backlash (`through_play`).
    """

    camera_offset: tuple[float, float] = (0.0, 0.0)  # [m] on the table, x and y
    camera_rotation: float = 0.0  # [rad] counter-clockwise, about the workspace's centre
    backlash: float = 0.0  # [rad] on each joint: the width of the gears' play

    @property
    def camera_is_off(self) -> bool:
        return self.camera_offset != (0.0, 0.0) or self.camera_rotation != 0.0


def through_play(
    output: NDArray[np.float64], command: NDArray[np.float64], backlash: float
) -> NDArray[np.float64]:
    """Where joints at `output` end when their motors go to `command` through gears with
    `backlash` of play: they move only as far as the play drags them (a reversal loses it all)."""
    if backlash == 0:
        return np.asarray(command, dtype=float)
    half = backlash / 2
    return np.clip(np.asarray(output, dtype=float), command - half, command + half)


class Arm(ABC):
    """A planar arm that moves at constant joint velocity (the paper's trajectory model)."""

    rig: RigConfig

    @abstractmethod
    def angles(self) -> NDArray[np.float64]:
        """Present joint angles [rad]."""

    @abstractmethod
    def _move(self, theta_end: NDArray[np.float64], on_frame: FrameCallback | None) -> None:
        """Move from the present angles to θ_end; call on_frame(θ) at every camera frame."""

    def move(self, theta_end: ArrayLike, on_frame: FrameCallback | None = None) -> None:
        """Both joints start together and arrive together, at constant velocity.

        A goal outside the joint limits raises JointLimitError: never clamped, never sent.
        """
        theta_end = np.asarray(theta_end, dtype=float)
        check_limits(self.rig, theta_end)
        self._move(theta_end, on_frame)

    def close(self) -> None:  # noqa: B027 - optional hook for arms with resources
        """Release the hardware (torque off, port closed)."""


class Camera(ABC):
    """A top-down colour camera; `camera_from_world` maps table metres to its pixels."""

    camera_from_world: NDArray[np.float64]
    thresholds: ColorThresholds = DEFAULT_THRESHOLDS

    @abstractmethod
    def read(self) -> NDArray[np.uint8]:
        """The latest H×W×3 RGB frame."""

    def close(self) -> None:  # noqa: B027
        """Stop streaming."""


def check_limits(rig: RigConfig, theta: ArrayLike) -> None:
    theta = np.asarray(theta, dtype=float)
    if theta.shape != (rig.arm.n_joints,):
        raise JointLimitError(f"expected {rig.arm.n_joints} joint angles, got shape {theta.shape}")
    if not np.all(np.isfinite(theta)) or not within_limits(rig, theta):
        lo, hi = np.degrees(rig.arm.theta_min), np.degrees(rig.arm.theta_max)
        raise JointLimitError(
            f"joint command {np.degrees(theta).round(2).tolist()}° is outside the limits "
            f"{lo.round(1).tolist()}°..{hi.round(1).tolist()}°; it was refused and not sent"
        )


@dataclass
class MoveRecord:
    """Joint angles and task images at every frame of one move (the paper keeps all frames)."""

    thetas: list[NDArray[np.float64]] = field(default_factory=list)
    images: list[Image] = field(default_factory=list)
    events: list[str] = field(default_factory=list)
    positions: list[NDArray[np.float64] | None] = field(default_factory=list)  # the object's


class Rig(ABC):
    """An arm + camera + the person (or simulator) who attaches tools and places objects.

    Code that needs more than the interface asks the rig's capabilities below, never its type:
    a new backend then states what it can do in one place, and whatever it cannot do raises
    `RigCapabilityError` with the reason instead of failing somewhere downstream.
    """

    config: RigConfig
    arm: Arm
    camera: Camera
    wire: Wire | None  # the tool on the mount (None: the bare arm)
    # How close to θ = 0 the arm must stand for the tool image; a servo arm stops within its
    # position tolerance of the goal, so the real rig widens this to match its driver.
    tool_pose_tolerance: float = float(np.radians(0.5))
    # Capabilities. free_staging: `go_to` jumps and placing or removing the object asks nobody,
    # so a scene can be set up at no cost (the simulator; a physical rig needs moves and a
    # person). live_camera: the world can change without the code knowing (a hand places the
    # object), so viewers show the camera live. renders_states: `render_task_images` draws s of
    # states the rig was in, without physics (the collector's fast path).
    free_staging: ClassVar[bool] = False
    live_camera: ClassVar[bool] = True
    renders_states: ClassVar[bool] = False

    @abstractmethod
    def attach_tool(self, wire: Wire | None) -> None:
        """(a) Attach a tool (the simulator builds it; on a real rig a person is asked to)."""

    @abstractmethod
    def place_object(
        self, xy: ArrayLike, friction_scale: float = 1.0, variation: ObjectVariation | None = None
    ) -> list[str]:
        """(d) Put the object at xy; returns events (e.g. 'overlap') instead of hiding them.

        `friction_scale` scales table and contact friction, and `variation` (which wins where
        given) the object's frictions, mass and size, where the rig can (the simulator's
        perturbed trials); a physical rig places the object as it is, its trials differ by what
        really varies.
        """

    @abstractmethod
    def remove_object(self) -> None:
        """Take the object off the table (a real rig asks a person if its camera sees one)."""

    @abstractmethod
    def object_position(self) -> NDArray[np.float64] | None:
        """Where the object is, if this rig knows (the simulator does; a real one estimates)."""

    def go_to(self, theta: ArrayLike) -> None:
        """Arm to θ over an empty table: a physical arm moves; the simulator jumps there, since
        with no object on the table there is nothing to sweep."""
        self.move(theta)

    def reset(self, seed: int | None = None) -> None:
        """Start an episode afresh: the table cleared (a simulator also rebuilds its world and
        reseeds its camera noise with `seed`, so the episode depends on its own seed only)."""
        self.remove_object()

    def set_errors(self, errors: RigErrors) -> None:
        """Give a simulated rig the camera and gear errors of a world (`RigErrors`); a physical
        rig's camera and gears are what they are, so it takes only none."""
        if errors != RigErrors():
            raise RigCapabilityError(
                f"{type(self).__name__} cannot simulate camera or gear errors; its own are real"
            )

    def render_task_images(
        self, thetas: ArrayLike, positions: ArrayLike, angles: ArrayLike | None = None
    ) -> list[Image]:
        """s with the arm at θ_j and the object at p_j (turned by angles_j, default 0), drawn
        without moving anything."""
        raise RigCapabilityError(
            f"{type(self).__name__} cannot draw states it is not in (renders_states is False); "
            "take its images from the camera during the move"
        )

    def move(self, theta_end: ArrayLike, record: bool = False) -> MoveRecord:
        """Move at constant joint velocity; with `record`, keep θ, s and the object's position
        at every frame."""
        rec = MoveRecord()
        if record:
            rec.thetas.append(self.arm.angles())
            rec.images.append(self.task_image())
            rec.positions.append(self.object_position())

            def on_frame(theta: NDArray[np.float64]) -> None:
                rec.thetas.append(np.array(theta, dtype=float))
                rec.images.append(self.task_image())
                rec.positions.append(self.object_position())

            self.arm.move(theta_end, on_frame)
        else:
            self.arm.move(theta_end)
        rec.events.extend(self.take_events())
        return rec

    def take_events(self) -> list[str]:
        """Pathological events since the last call (pinched or ejected objects, ...)."""
        return []

    def task_image(self) -> Image:
        """s: the object's binary image (the arm and the wire are background)."""
        return segment(
            self.camera.read(),
            self.camera.camera_from_world,
            task_frame(self.config),
            "object",
            self.config.camera,
            self.camera.thresholds,
        )

    def tool_image(self) -> Image:
        """(b) t: the wire's binary image, taken at θ = 0 where the tool frame is axis-aligned."""
        if not np.allclose(self.arm.angles(), 0.0, atol=self.tool_pose_tolerance):
            raise RuntimeError("tool_image needs the arm at θ = 0; call rig.move(0) first")
        return segment(
            self.camera.read(),
            self.camera.camera_from_world,
            tool_frame_in_world_at_zero(self.config),
            "wire",
            self.config.camera,
            self.camera.thresholds,
        )

    def close(self) -> None:
        self.arm.close()
        self.camera.close()

    def __enter__(self) -> Rig:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
