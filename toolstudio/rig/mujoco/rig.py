"""The rig in MuJoCo behind the same `Rig` interface as the pymunk simulator.

Staging is free as in the simulator (`go_to` sets the joints, placing the object sets its free
joint), a move follows the constant-joint-velocity reference through position actuators, and
the object comes to rest before the task image is taken. The task image is the object alone
(the arm and wire are background in s), drawn by the simulator's camera and segmentation at the
object's MuJoCo position: the images are the pipeline's, the physics is MuJoCo's.

The model is rebuilt when the tool or the object's variation changes (MuJoCo models are
compiled), which keeps every trial a function of its own inputs.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from toolstudio.collision import clearance
from toolstudio.config import RigConfig
from toolstudio.imaging import Image
from toolstudio.rig.base import (
    Arm,
    FrameCallback,
    ObjectVariation,
    Rig,
    RigErrors,
    check_limits,
    through_play,
)
from toolstudio.rig.mujoco.mjcf import OBJECT_HALF_HEIGHT, PARK, rig_mjcf
from toolstudio.rig.sim import SimRig
from toolstudio.wire import Wire

REST_SPEED = 1e-4  # [m/s] the object is at rest below this (as in pymunk's settle)


class MujocoError(RuntimeError):
    """MuJoCo is not installed, or refused the model; the message says what to do."""


def _mujoco():
    try:
        import mujoco
    except ImportError as exc:  # pragma: no cover - installed with .[mujoco]
        raise MujocoError(
            "the MuJoCo world needs the mujoco package: pip install 'toolstudio[mujoco]'"
        ) from exc
    return mujoco


class MujocoArm(Arm):
    def __init__(self, rig: MujocoRig) -> None:
        self._rig = rig
        self.rig = rig.config

    def angles(self) -> NDArray[np.float64]:
        return self._rig.theta.copy()

    def _move(self, theta_end: NDArray[np.float64], on_frame: FrameCallback | None) -> None:
        self._rig.sweep(theta_end, on_frame)


class MujocoRig(Rig):
    """MuJoCo's physics of the rig; the simulator's camera draws what it sees."""

    free_staging = True
    live_camera = False
    renders_states = False

    def __init__(self, config: RigConfig) -> None:
        self.mujoco = _mujoco()
        self.config = config
        self.wire: Wire | None = None
        self.theta = np.zeros(config.arm.n_joints)
        self._variation = ObjectVariation()
        self._view = SimRig(config)  # the camera and segmentation of the pipeline
        self.camera = self._view.camera
        self.arm = MujocoArm(self)
        self._placed = False
        self._events: list[str] = []
        self.errors = RigErrors()
        self._build()

    def set_errors(self, errors: RigErrors) -> None:
        """The world's camera errors (the simulator's camera draws) and its gears' backlash."""
        self.errors = errors
        self._view.set_errors(errors)

    # -- the model -------------------------------------------------------------------------------
    def _build(self) -> None:
        mj = self.mujoco
        self.model = mj.MjModel.from_xml_string(rig_mjcf(self.config, self.wire, self._variation))
        self.data = mj.MjData(self.model)
        self._set_joints(self.theta)
        self._park()

    def mjcf(self) -> str:
        """The MJCF of the rig as it stands (tool and object variation included)."""
        return rig_mjcf(self.config, self.wire, self._variation)

    def _set_joints(self, theta: NDArray[np.float64]) -> None:
        self.data.qpos[7:9] = theta  # the object's free joint comes first (7 numbers)
        self.data.qvel[6:8] = 0.0
        self.data.ctrl[:] = theta
        self.mujoco.mj_forward(self.model, self.data)

    def _park(self) -> None:
        self.data.qpos[0:7] = [*PARK, OBJECT_HALF_HEIGHT + 1e-4, 1, 0, 0, 0]
        self.data.qvel[0:6] = 0.0
        self.mujoco.mj_forward(self.model, self.data)

    # -- the Rig interface -----------------------------------------------------------------------
    def attach_tool(self, wire: Wire | None) -> None:
        if wire is not None:
            wire.check_fits(self.config)
        self.wire = wire
        self._view.attach_tool(wire)
        self._build()

    def place_object(
        self, xy: ArrayLike, friction_scale: float = 1.0, variation: ObjectVariation | None = None
    ) -> list[str]:
        variation = variation or ObjectVariation.uniform(friction_scale)
        if variation != self._variation:
            self._variation = variation
            self._build()
        x, y = np.asarray(xy, dtype=float)
        events = []
        seen = dataclasses.replace(
            self.config, object=self.config.object.scaled(variation.diameter)
        )
        if clearance(seen, self.wire, self.theta, (x, y)) < 0:
            events.append("overlap")
        self.data.qpos[0:7] = [x, y, OBJECT_HALF_HEIGHT + 1e-4, 1, 0, 0, 0]
        self.data.qvel[0:6] = 0.0
        self.mujoco.mj_forward(self.model, self.data)
        self._placed = True
        self._events += events
        return events

    def remove_object(self) -> None:
        self._park()
        self._placed = False

    def object_position(self) -> NDArray[np.float64] | None:
        return np.array(self.data.qpos[0:2], dtype=float) if self._placed else None

    def go_to(self, theta: ArrayLike) -> None:
        theta = np.asarray(theta, dtype=float)
        check_limits(self.config, theta)
        self.theta = through_play(np.zeros_like(theta), theta, self.errors.backlash)  # from home
        self._set_joints(self.theta)

    def take_events(self) -> list[str]:
        events, self._events = self._events, []
        return events

    def task_image(self) -> Image:
        xy = self.object_position()
        if xy is None:
            self._view.remove_object()
        else:
            self._view.place_object(xy, variation=self._variation, angle=self._yaw())
        return self._view.task_image()

    def _yaw(self) -> float:
        """The object's turn about z [rad], from its free joint's quaternion (w, x, y, z)."""
        w, qx, qy, qz = (float(q) for q in self.data.qpos[3:7])
        return math.atan2(2 * (w * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz))

    # -- moving ----------------------------------------------------------------------------------
    def sweep(self, theta_end: NDArray[np.float64], on_frame: FrameCallback | None) -> None:
        """θ → θ_end at constant joint velocity through the position actuators, then rest."""
        mj, cfg = self.mujoco, self.config
        start = self.theta.copy()
        theta_end = through_play(start, np.asarray(theta_end, dtype=float), self.errors.backlash)
        delta = theta_end - start
        duration = float(np.max(np.abs(delta))) / cfg.arm.joint_speed
        if duration > 0:
            dt = self.model.opt.timestep
            steps = max(1, math.ceil(duration / dt))
            frames = cfg.sim.frames_per_move
            every = max(1, steps // frames)
            for k in range(1, steps + 1):
                self.data.ctrl[:] = start + delta * (k / steps)
                mj.mj_step(self.model, self.data)
                if on_frame is not None and k % every == 0:
                    on_frame(np.array(self.data.qpos[7:9], dtype=float))
        self.data.ctrl[:] = theta_end
        for _ in range(math.ceil(cfg.sim.settle_time / self.model.opt.timestep)):
            mj.mj_step(self.model, self.data)
            if (
                float(np.linalg.norm(self.data.qvel[0:2])) < REST_SPEED
                and float(np.max(np.abs(self.data.qpos[7:9] - theta_end))) < 1e-3
            ):
                break
        self.theta = np.array(theta_end, dtype=float)
        self._set_joints(self.theta)  # the servos hold θ_end: the next move starts exactly there
        if (self._placed and float(self.data.qpos[2]) < 0) or abs(self.data.qpos[2]) > 0.1:
            self._events.append("ejected")
