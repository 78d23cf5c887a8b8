"""The real rig: a Dynamixel arm, a calibrated camera, and the person who attaches and places.

`RealRig` is a `Rig` like the simulator, so collection, execution and the studio run on it
unchanged. Where the paper had a person in the loop, the rig asks one through an `Operator` and
then checks with the camera what the person did: the tool attached against the wire's raster
(the paper's "same tool" criterion), the table cleared, the object standing where it was asked
for. A spot the arm or tool covers is refused as "overlap" without asking anyone, and a stall
or a lost object is the simulator's "pinched" or "ejected", so callers treat both rigs alike.
The tool image a dataset stores is always the camera's, so an accepted imperfect wire is
recorded as it really is. What each step asks and checks: docs/real-rig.md.

The camera is read afresh by each call, since a live camera returns its latest frame anyway; a
person who answers "q" stops the run with `OperatorAbort` (commands treat it like Ctrl-C). Paths
in a real-rig config file are relative to the current directory, like every command-line path.
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from toolstudio.collision import clearance
from toolstudio.config import RigConfig
from toolstudio.geometry import apply_homography
from toolstudio.imaging import ColorThresholds, chamfer
from toolstudio.rig.base import Arm, Camera, FrameCallback, ObjectVariation, Rig
from toolstudio.rig.real.config import RealRigConfig, RealRigError
from toolstudio.rig.real.operator import ConsoleOperator, Operator, Request
from toolstudio.wire import Wire, rasterize

log = logging.getLogger(__name__)

# Writes the 1:1 bending template of a wire (rig config, svg path, title) and returns its path;
# raises ValueError (or OSError) when the wire cannot be bent as it is. Given by whoever can
# fabricate (`toolstudio.fabricate.write_wire_template`), so the rig needs no fabrication.
ToolTemplate = Callable[[Wire, RigConfig, Path, str], Path]


# -- seeing the object -----------------------------------------------------------------------------
def object_in_frame(
    frame_rgb: NDArray[np.uint8],
    camera_from_world: ArrayLike,
    thresholds: ColorThresholds,
    rig: RigConfig,
    min_fraction: float = 0.25,
) -> NDArray[np.float64] | None:
    """Table position of the object anywhere in the frame (not only in the task image).

    The calibrated object colour, opened with a small kernel, largest blob; blobs smaller than
    `min_fraction` of the object's expected area (red specks, a marker's edge) are ignored.
    """
    H = np.asarray(camera_from_world, dtype=float)
    hsv = cv2.cvtColor(np.ascontiguousarray(frame_rgb), cv2.COLOR_RGB2HSV)
    mask = thresholds.object_mask(hsv)
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3))
    mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, k)
    n, _labels, stats, centroids = cv2.connectedComponentsWithStats(mask, connectivity=8)
    if n <= 1:
        return None
    best = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    centre = np.array([np.mean(rig.workspace.x_range), np.mean(rig.workspace.y_range)])
    r = rig.object.radius
    uv = apply_homography(H, centre + np.array([[0.0, 0.0], [r, 0.0], [0.0, r]]))
    expected = math.pi * np.linalg.norm(uv[1] - uv[0]) * np.linalg.norm(uv[2] - uv[0])
    if stats[best, cv2.CC_STAT_AREA] < min_fraction * expected:
        return None
    return apply_homography(np.linalg.inv(H), centroids[best])


# -- the arm, with stalls as events ----------------------------------------------------------------
class EventArm(Arm):
    """The driver's arm; a stall during a move becomes the rig's "pinched" event.

    The driver has already stopped the arm where it stalled (goal := present position); the
    move returns there, and the caller discards it by its event. Everything else of the driver
    (`read_state`, `set_torque`, `last_state`, ...) is reachable through this object.
    """

    def __init__(self, inner: Arm, on_event: Callable[[str], None]) -> None:
        self.inner = inner
        self.rig = inner.rig
        self._on_event = on_event

    def angles(self) -> NDArray[np.float64]:
        return self.inner.angles()

    def _move(self, theta_end: NDArray[np.float64], on_frame: FrameCallback | None) -> None:
        from toolstudio.rig.dynamixel import StallError

        try:
            self.inner.move(theta_end, on_frame)
        except StallError as exc:
            log.warning("the arm stalled, reported as 'pinched': %s", exc)
            self._on_event("pinched")

    def close(self) -> None:
        self.inner.close()

    def __getattr__(self, name: str) -> Any:
        inner = self.__dict__.get("inner")
        if inner is None:
            raise AttributeError(name)
        return getattr(inner, name)


# -- the rig ---------------------------------------------------------------------------------------
@dataclass
class _Placed:
    asked: NDArray[np.float64]
    seen: NDArray[np.float64]


class RealRig(Rig):
    """An arm + a calibrated camera + an operator; `open_real_rig` builds one from a config."""

    def __init__(
        self,
        config: RigConfig,
        arm: Arm,
        camera: Camera,
        operator: Operator | None = None,
        options: RealRigConfig | None = None,
        tool_template: ToolTemplate | None = None,
    ) -> None:
        self.config = config
        self.tool_template = tool_template  # None: the wire's points only, no template
        self.options = options or RealRigConfig()
        self.operator: Operator = operator or ConsoleOperator()
        self._events: list[str] = []
        self.arm: EventArm = EventArm(arm, self._event)
        self.camera = camera
        self.wire: Wire | None = None
        self.tools_attached = 0
        self.placed: _Placed | None = None
        self._closers: list[Callable[[], None]] = []
        self._closed = False
        driver = getattr(arm, "config", None)
        ticks = getattr(driver, "position_tolerance", None)
        if ticks is not None:  # the driver stops within this many ticks of θ = 0
            self.tool_pose_tolerance = max(
                self.tool_pose_tolerance, (ticks + 1) * 2 * math.pi / 4096
            )

    # -- events ----------------------------------------------------------------------------------
    def _event(self, name: str) -> None:
        if name not in self._events:
            self._events.append(name)

    def take_events(self) -> list[str]:
        if self.placed is not None and self.object_position() is None:
            self._event("ejected")  # it was on the table and is gone from the whole view
            self.placed = None
        events, self._events = self._events, []
        return events

    # -- the object ------------------------------------------------------------------------------
    def object_position(self) -> NDArray[np.float64] | None:
        cam = self.camera
        return object_in_frame(cam.read(), cam.camera_from_world, cam.thresholds, self.config)

    def remove_object(self) -> None:
        """Ask for the table to be cleared, only if the camera still sees the object."""
        self.placed = None
        for _ in range(self.options.place_tries):
            if self.object_position() is None:
                return
            self.operator.ask(
                Request("remove_object", "Take the object off the table, then press Enter.")
            )
        if self.object_position() is not None:
            raise RealRigError(
                "the camera still sees a red object on the table after "
                f"{self.options.place_tries} requests to remove it; remove every red thing from "
                "the sheet (or check the calibration's object colour with `toolstudio calibrate`)"
            )

    def place_object(
        self, xy: ArrayLike, friction_scale: float = 1.0, variation: ObjectVariation | None = None
    ) -> list[str]:
        xy = np.asarray(xy, dtype=float)  # friction is what it is on a real table
        theta = self.arm.angles()
        if clearance(self.config, self.wire, theta, xy) < 0:
            return ["overlap"]  # the arm or the tool covers that spot: nobody can put it there
        where = f"x = {xy[0] * 1000:+.0f} mm, y = {xy[1] * 1000:.0f} mm"
        request = Request(
            "place_object",
            f"Place the object at {where} (table coordinates: origin at the arm base, x to the "
            "right, y forward)"
            + (
                ", then press Enter."
                if self.options.placement == "confirm"
                else "; the camera watches for it."
            ),
            xy=(float(xy[0]), float(xy[1])),
        )
        if self.options.placement == "detect":
            self.operator.notify(request)
            seen = self._watch_for(xy)
        else:
            self.operator.ask(request)
            seen = self.object_position()
        opts = self.options
        for _ in range(opts.place_tries):
            if seen is not None and np.linalg.norm(seen - xy) <= opts.place_tolerance:
                break
            if seen is None:
                text = f"The camera does not see the object. Place it at {where}, then press Enter."
                choices: tuple[str, ...] = ("",)
            else:
                off = np.linalg.norm(seen - xy) * 1000
                text = (
                    f"The object stands at x = {seen[0] * 1000:+.0f} mm, y = {seen[1] * 1000:.0f} "
                    f"mm, {off:.0f} mm from {where}: move it there and press Enter, or type a to "
                    "accept it where it is."
                )
                choices = ("", "a")
            answer = self.operator.ask(
                Request("check_object", text, xy=request.xy, choices=choices)
            )
            seen = self.object_position()
            if answer == "a" and seen is not None:
                break
        if seen is not None and np.linalg.norm(seen - xy) > opts.place_tolerance:
            log.warning(
                "object used %.0f mm from where it was asked", 1000 * np.linalg.norm(seen - xy)
            )
        if seen is None:
            raise RealRigError(
                f"the camera does not see the object after {opts.place_tries} requests to place "
                "it; check the lighting and the calibration's object colour (the preview of "
                "`toolstudio calibrate`)"
            )
        self.placed = _Placed(xy, seen)
        if clearance(self.config, self.wire, theta, seen) < 0:
            return ["overlap"]
        return []

    def _watch_for(self, xy: NDArray[np.float64], stable_frames: int = 3) -> NDArray | None:
        """placement = "detect": the object seen near xy in a few consecutive frames."""
        deadline = time.monotonic() + self.options.detect_timeout_s
        run, seen = 0, None
        while time.monotonic() < deadline:
            seen = self.object_position()
            near = seen is not None and np.linalg.norm(seen - xy) <= self.options.place_tolerance
            run = run + 1 if near else 0
            if run >= stable_frames:
                return seen
            time.sleep(0.5 / self.options.fps)
        return seen

    # -- the tool --------------------------------------------------------------------------------
    def attach_tool(self, wire: Wire | None) -> None:
        if wire is None:
            if self.wire is not None:
                self.operator.ask(
                    Request("remove_tool", "Take the tool off the mount, then press Enter.")
                )
            self.wire = None
            return
        wire.check_fits(self.config)
        if self.wire is not None and np.array_equal(self.wire.points, wire.points):
            return  # already on the mount (e.g. the next task of an execution)
        zero = np.zeros(self.config.arm.n_joints)
        if not np.allclose(self.arm.angles(), zero, atol=self.tool_pose_tolerance):
            self.remove_object()  # the paper attaches at θ = 0, where t is taken: go there
            self.move(zero)
        self.tools_attached += 1
        number = self._next_tool_number()
        files = self._write_tool_files(wire, number)
        verb = "Replace the tool on the mount with" if self.wire is not None else "Attach"
        text = (
            f"{verb} tool {number}: a {wire.family} wire, {wire.length * 1000:.0f} mm "
            f"of Ø {self.config.tool.wire_diameter * 1000:.0f} mm wire ({files}); mount it "
            "seen from above as drawn, then press Enter."
        )
        self.operator.ask(Request("attach_tool", text, wire=wire))
        self.wire = wire
        if self.options.check_tool:
            self._check_tool(wire)

    def _check_tool(self, wire: Wire) -> None:
        """The paper's criterion: the made tool counts as the wire when d_chamfer < 150 px."""
        if not np.allclose(self.arm.angles(), 0.0, atol=self.tool_pose_tolerance):
            log.info("tool not checked: the arm is not at θ = 0")
            return
        expected = rasterize(wire, self.config)
        limit = self.options.tool_chamfer
        for _ in range(self.options.tool_tries):
            d = chamfer(self.tool_image(), expected)
            if d < limit:
                return
            text = (
                f"The camera sees a tool {d:.0f} px (d_chamfer) from the one asked for (the "
                f"paper counts < {limit:.0f} px as the same tool): reshape or re-mount it and "
                "press Enter, or type a to use it as it is (its image is what gets recorded)."
            )
            if self.operator.ask(Request("check_tool", text, wire=wire, choices=("", "a"))) == "a":
                return
        log.warning("tool %d used although it differs from the wire asked for", self.tools_attached)

    def _next_tool_number(self) -> int:
        """Tools are numbered on in tool_dir, so a resumed run never overwrites a tool's files."""
        used = [
            int(p.stem.split("-")[1])
            for p in Path(self.options.tool_dir).glob("tool-*.json")
            if p.stem.split("-")[1].isdigit()
        ]
        return max(used, default=0) + 1

    def _write_tool_files(self, wire: Wire, number: int) -> str:
        """The wire (json) and, when it can be bent as it is, a 1:1 template (svg)."""
        folder = Path(self.options.tool_dir)
        try:
            folder.mkdir(parents=True, exist_ok=True)
            path = folder / f"tool-{number:03d}.json"
            path.write_text(json.dumps(wire.to_json(), indent=2))
        except OSError as exc:
            return f"could not write it to {folder}: {exc.strerror or exc}"
        out = f"points in {path}"
        if self.tool_template is None:
            return out
        try:
            svg = self.tool_template(wire, self.config, path.with_suffix(".svg"), f"tool {number}")
            out += f", 1:1 template {svg}"
        except (OSError, ValueError) as exc:  # a fabrication error is a ValueError
            log.info("no template for tool %d: %s", number, exc)
        return out

    # -- lifetime --------------------------------------------------------------------------------
    def add_closer(self, closer: Callable[[], None]) -> None:
        """Something to release after the arm and the camera (an emulator, a twin's files)."""
        self._closers.append(closer)

    def close(self) -> None:
        """Torque off first, then the camera, then whatever else the rig was given; never raises."""
        if self._closed:
            return
        self._closed = True
        for release in (self.arm.close, self.camera.close, *reversed(self._closers)):
            try:
                release()
            except Exception as exc:  # a failing release must not keep the torque on
                log.warning("closing the real rig: %s", exc)


@dataclass
class _Opened:
    things: list[Any] = field(default_factory=list)

    def close(self) -> None:
        for thing in reversed(self.things):
            try:
                thing.close()
            except Exception as exc:
                log.warning("releasing after a failed start: %s", exc)


def open_real_rig(
    config: RigConfig,
    options: RealRigConfig,
    operator: Operator | None = None,
    camera: Camera | None = None,
    tool_template: ToolTemplate | None = None,
) -> RealRig:
    """Calibration, camera, then arm (torque on last), as a `RealRig`; a failure releases all.

    `camera` replaces the RealSense (the digital twin's software camera). Errors name the file,
    port or camera and the fix: `RealRigError`, `ConfigError`, `CalibrationError`, `CameraError`
    (a ConnectionError) and the driver's `DynamixelError`s (`ServoConnectionError` is one too).
    """
    from toolstudio.rig.dynamixel import DynamixelArm

    calibration = options.load_calibration()
    calibration.check_image_size(config.camera.width, config.camera.height)
    arm_config = options.load_arm()
    opened = _Opened()
    try:
        if camera is None:
            from toolstudio.rig.realsense import RealSenseCamera, RealSenseConfig

            camera = RealSenseCamera(
                RealSenseConfig(
                    serial=options.camera_serial,
                    width=config.camera.width,
                    height=config.camera.height,
                    fps=options.fps,
                    playback_file=options.playback_file,
                ),
                calibration,
            )
        opened.things.append(camera)
        arm = DynamixelArm(config, arm_config)
        opened.things.append(arm)
        return RealRig(config, arm, camera, operator, options, tool_template)
    except BaseException:
        opened.close()
        raise
