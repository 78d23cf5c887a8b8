"""The digital twin: the simulator as the world that the real rig's code sees through the real SDKs.

`open_twin_rig` builds a `RealRig` exactly as `--backend real` does — `DynamixelArm` over
`dynamixel_sdk`, a camera whose frames pass through `pyrealsense2`, a calibration file, an
operator — but the servos are the protocol 2.0 emulator (`toolstudio.rig.twin.dxl_emulator`) and the
camera's frames are rendered by a `SimRig` whose arm follows the emulator's servo angles:

    driver ──SDK──▶ emulator (pty) ──servo ticks──▶ twin world (pymunk) ──frames──▶
        rs.software_device ──SDK──▶ RealRig.task_image / object_position

so a move the driver commands sweeps the twin's arm through the object and the camera code sees
the object pushed. The twin is also the person in the loop (`TwinOperator`). Where its arm pose
comes from (`pose`), its speed and its files: docs/real-rig.md. What it does not model: the
object resisting the servos (no stalls), camera exposure, lens distortion and a calibration
error (its calibration is the simulator's exact homography).
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import os
import shutil
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from toolstudio.config import RigConfig
from toolstudio.geometry import camera_homography
from toolstudio.imaging import DEFAULT_THRESHOLDS
from toolstudio.rig.calibration import Calibration
from toolstudio.rig.dynamixel import DynamixelConfig
from toolstudio.rig.real import (
    Operator,
    RealRig,
    RealRigConfig,
    Request,
    ScriptedOperator,
    open_real_rig,
)
from toolstudio.rig.sim import SimRig
from toolstudio.rig.twin.dxl_process import EmulatorProcess, read_status
from toolstudio.rig.twin.software_camera import SoftwareCamera

POSES = ("driver", "status")
_SESSIONS = itertools.count(1)


class DigitalTwin:
    """A simulated world whose arm follows the emulated servos; renders what the camera sees."""

    def __init__(
        self,
        rig: RigConfig,
        arm_config: DynamixelConfig,
        status_path: str | Path | None = None,
        seed: int | None = None,
    ) -> None:
        self.rig = rig
        # One physics sweep per observed pose: the sweep is sub-stepped for tunnelling anyway.
        world_rig = dataclasses.replace(rig, sim=dataclasses.replace(rig.sim, frames_per_move=1))
        self.sim = SimRig(world_rig, seed=seed)
        self.arm_config = arm_config
        self.status_path = Path(status_path) if status_path is not None else None
        self.driver: Any = None
        self.events: list[str] = []  # what the simulator saw (pinched, ejected): ground truth
        self._lock = threading.RLock()

    def follow(self, driver: Any) -> None:
        """Take the arm pose from this driver's sync reads (pose = "driver")."""
        self.driver = driver

    def servo_ticks(self) -> NDArray[np.int64]:
        if self.driver is not None:
            state = self.driver.last_state or self.driver.read_state()
            return np.asarray(state.ticks, dtype=np.int64)
        if self.status_path is None:
            raise RuntimeError("the twin has neither a driver to follow nor a status file")
        deadline = time.monotonic() + 2.0
        while True:
            try:
                servos = read_status(self.status_path)["servos"]
                return np.array(
                    [servos[str(i)]["position"] for i in self.arm_config.ids], dtype=np.int64
                )
            except (OSError, json.JSONDecodeError, KeyError):
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.01)

    def sync(self) -> NDArray[np.float64]:
        """Bring the world's arm to the servos' present angles, sweeping through the object."""
        theta = self.arm_config.angles_from_ticks(self.servo_ticks())
        with self._lock:
            if not np.array_equal(theta, self.sim.world.theta):
                self.sim.world.move(theta)
                for event in self.sim.take_events():
                    if event not in self.events:
                        self.events.append(event)
        return theta

    def render(self) -> NDArray[np.uint8]:
        """The camera frame of the world as it is now (the software camera's source)."""
        with self._lock:
            self.sync()
            return self.sim.camera.read()

    def object_position(self) -> NDArray[np.float64] | None:
        """Ground truth, for tests and comparisons; the rig itself only sees the camera."""
        return self.sim.object_position()

    def calibration(self) -> Calibration:
        """What `toolstudio calibrate` would find for this camera: the exact homography."""
        cam = self.rig.camera
        return Calibration(
            camera_homography(self.rig),
            DEFAULT_THRESHOLDS,
            (cam.width, cam.height),
            serial="toolstudio-twin",
        )

    def perform(self, request: Request) -> None:
        """The operator's hands: do in the simulated world what the rig asked a person to do."""
        with self._lock:
            self.sync()
            if request.kind in ("attach_tool", "check_tool"):
                self.sim.attach_tool(request.wire)
            elif request.kind == "remove_tool":
                self.sim.attach_tool(None)
            elif request.kind == "remove_object":
                self.sim.remove_object()
            elif request.kind in ("place_object", "check_object") and request.xy is not None:
                self.sim.place_object(np.asarray(request.xy, dtype=float))
                self.sim.take_events()  # an overlap placement is the rig's to judge


class TwinOperator(ScriptedOperator):
    """The twin as the person in the loop: acts in the world, then answers Enter."""

    def __init__(self, twin: DigitalTwin, answers: list[str] | None = None) -> None:
        super().__init__(answers or [], act=twin.perform, default="")
        self.twin = twin


def open_twin_rig(
    config: RigConfig,
    *,
    workdir: str | Path | None = None,
    time_scale: float = 10.0,
    frame_rate: float = 60.0,
    pose: str = "driver",
    seed: int | None = None,
    operator: Operator | None = None,
    options: RealRigConfig | None = None,
) -> RealRig:
    """A `RealRig` on the emulator + simulator; `rig.twin` and `rig.emulator` are its world.

    time_scale: servo time runs this much faster than the wall clock (the emulator's
        --time-scale); with frame_rate (the driver's frames per wall second) it sets the frames
        per move: a 90° move at 0.5 rad/s gets ≈ 3.1 · frame_rate / time_scale frames.
    workdir: where the emulator's log and status, the calibration and the tools' files go
        (default: a temporary folder removed on close). Each rig opened there gets its own
        emulator files, `twin-<time>-<pid>-<n>.log.jsonl` / `.status.json`, kept after close.
    options: real-rig options (placement, checks); its arm and calibration are the twin's.
    """
    if pose not in POSES:
        raise ValueError(f"pose {pose!r} must be one of {', '.join(POSES)}")
    own = workdir is None
    folder = Path(tempfile.mkdtemp(prefix="toolstudio-twin-") if own else workdir)  # type: ignore[arg-type]
    folder.mkdir(parents=True, exist_ok=True)
    name = f"twin-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}-{next(_SESSIONS)}"
    emulator = EmulatorProcess(folder, servos=(1, 2), time_scale=time_scale, name=name)
    try:
        emulator.start()
        twin, rig = _rig_on(emulator, config, folder, frame_rate, seed, operator, options)
    except BaseException:
        emulator.stop()
        if own:
            shutil.rmtree(folder, ignore_errors=True)
        raise
    if pose == "driver":
        twin.follow(rig.arm.inner)
    rig.twin = twin  # type: ignore[attr-defined]
    rig.emulator = emulator  # type: ignore[attr-defined]
    if own:
        rig.add_closer(lambda: shutil.rmtree(folder, ignore_errors=True))
    rig.add_closer(emulator.stop)  # closers run last-added first: the emulator, then the folder
    return rig


def _rig_on(
    emulator: EmulatorProcess,
    config: RigConfig,
    folder: Path,
    frame_rate: float,
    seed: int | None,
    operator: Operator | None,
    options: RealRigConfig | None,
) -> tuple[DigitalTwin, RealRig]:
    """The twin and the real backend on a started emulator, calibrated and seen by a software
    camera, as the real backend reads a real rig's files."""
    arm = DynamixelConfig(
        port=emulator.port,
        baud_rate=emulator.baud,
        frame_rate=frame_rate,
        reply_timeout_ms=300.0,  # two shared cores: the emulator may wait for the CPU
        comm_retries=2,
        watchdog_ms=1000.0,  # frames render the world in the callback: slower than a camera
    )
    twin = DigitalTwin(config, arm, emulator.status_path, seed)
    calibration_path = twin.calibration().save(folder / "calibration.json")
    opts = dataclasses.replace(
        options or RealRigConfig(),
        arm=arm,
        arm_config=None,
        calibration=str(calibration_path),
        camera_serial=None,
        playback_file=None,
        tool_dir=str(folder / "tools") if options is None else options.tool_dir,
    )
    calibration = Calibration.load(calibration_path)  # as the real backend reads it
    camera = SoftwareCamera(
        calibration.camera_from_world,
        calibration.thresholds,
        width=config.camera.width,
        height=config.camera.height,
        source=twin.render,
        serial="toolstudio-twin",
    )
    return twin, open_real_rig(config, opts, operator or TwinOperator(twin), camera)
