"""The real rig: a Dynamixel arm, a calibrated camera, and the person who attaches and places.

`RealRig` is a `Rig` like the simulator, so collection, execution and the studio run on it
unchanged. Where the paper had a person in the loop, the rig asks one through an `Operator`:

- `attach_tool(wire)`: moves the arm to θ = 0 (the paper's step (a); the table is cleared
  first), writes the wire (and, when it can be bent, a 1:1 template) to `tool_dir` as the next
  free `tool-NNN`, asks for it to be attached, then checks what the camera sees at θ = 0 against the wire's
  raster with the paper's "same tool" criterion (d_chamfer < 150 px); a mismatch is reported
  and the person may reshape the wire or accept it as it is. The tool image t that a dataset
  stores is always the camera's, so an accepted imperfect wire is recorded as it really is.
- `remove_object()`: only asks when the camera still sees the object, then checks it is gone.
- `place_object(xy)`: a spot the arm or the tool covers is refused at once ("overlap", as the
  simulator reports it) without asking anyone; otherwise the person is asked to put the object
  there and press Enter (`placement = "confirm"`), or the rig waits until the camera sees it
  there (`"detect"`). Either way the object must then be seen within `place_tolerance`, or the
  person is asked to move it (or to accept where it stands); the overlap check is repeated at
  the position actually seen.
- `object_position()`: estimated from the camera (the largest red blob of the whole frame,
  mapped to the table through the calibration), so positions outside the task image are known
  too and collection can discard moves whose object left the view.

Events, as the simulator reports them: a stall of the arm during a move (the driver stops it and
raises `StallError`) is the rig's "pinched" (the object jammed against the arm or tool), and an
object that was on the table but is no longer seen after a move is "ejected". The move itself
ends where the driver stopped the arm; callers discard such moves by their events.

Decisions: the camera is read afresh by each call (`task_image`, `object_position`), since a live
camera returns its latest frame anyway; a person who answers "q" stops the run with
`OperatorAbort` (commands treat it like Ctrl-C: everything written so far is kept). Paths in a
real-rig config file are relative to the current directory, like every command-line path.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import sys
import time
import tomllib
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from toolstudio import paper
from toolstudio.collision import clearance
from toolstudio.config import ConfigError, RigConfig
from toolstudio.geometry import apply_homography
from toolstudio.imaging import ColorThresholds, chamfer
from toolstudio.rig.base import Arm, Camera, FrameCallback, Rig
from toolstudio.wire import Wire, rasterize

log = logging.getLogger(__name__)


class RealRigError(RuntimeError):
    """The real rig cannot be used as configured or asked; the message says what to change."""


class OperatorAbort(RuntimeError):
    """The person stopped the run (answered "q" or closed the input)."""


# -- the person in the loop ------------------------------------------------------------------------
@dataclass(frozen=True)
class Request:
    """One thing the rig needs from the person; `choices` are the answers it accepts.

    kinds: attach_tool, remove_tool, check_tool, remove_object, place_object, check_object.
    "" is Enter (done); "a" accepts a mismatch as it is; "q" (always accepted) stops the run.
    """

    kind: str
    text: str
    wire: Wire | None = None
    xy: tuple[float, float] | None = None
    choices: tuple[str, ...] = ("",)


class Operator(ABC):
    """Who attaches tools and places objects: a person at a console, a script, the twin."""

    @abstractmethod
    def ask(self, request: Request) -> str:
        """Tell the person what to do and wait until they answer with one of request.choices."""

    def notify(self, request: Request) -> None:  # noqa: B027 - telling is optional
        """Tell the person what to do without waiting (the rig watches the camera instead)."""


class ConsoleOperator(Operator):
    """Prompts on a terminal; Enter confirms, "q" or end of input stops the run."""

    def __init__(
        self,
        read: Callable[[str], str] = input,
        out: IO[str] | None = None,
    ) -> None:
        self._read = read
        self._out = out

    def _print(self, text: str) -> None:
        print(text, file=self._out or sys.stdout, flush=True)

    def notify(self, request: Request) -> None:
        self._print(f"[rig] {request.text}")

    def ask(self, request: Request) -> str:
        hint = " / ".join("Enter" if c == "" else c for c in (*request.choices, "q"))
        while True:
            try:
                answer = self._read(f"[rig] {request.text} [{hint}] ").strip().lower()
            except EOFError:
                raise OperatorAbort(f"no answer (end of input) to: {request.text}") from None
            if answer == "q":
                raise OperatorAbort(f"stopped by the operator at: {request.text}")
            if answer in request.choices:
                return answer
            self._print(f"[rig] please answer {hint}")


class ScriptedOperator(Operator):
    """Answers from a list (tests, unattended runs); `act` plays the person's hands first.

    Every request is kept in `requests`. When the answers run out, `default` is given; with
    `default=None` running out is an error that names the unanswered request.
    """

    def __init__(
        self,
        answers: Iterable[str] = (),
        act: Callable[[Request], None] | None = None,
        default: str | None = "",
    ) -> None:
        self.answers = list(answers)
        self.act = act
        self.default = default
        self.requests: list[Request] = []

    def notify(self, request: Request) -> None:
        self.requests.append(request)
        if self.act is not None:
            self.act(request)

    def ask(self, request: Request) -> str:
        self.notify(request)
        if self.answers:
            answer = self.answers.pop(0)
        elif self.default is not None:
            answer = self.default if self.default in request.choices else request.choices[0]
        else:
            raise RealRigError(f"the scripted operator has no answer left for: {request.text}")
        if answer == "q":
            raise OperatorAbort(f"stopped by the script at: {request.text}")
        if answer not in request.choices:
            raise RealRigError(
                f"scripted answer {answer!r} is not one of {request.choices} for: {request.text}"
            )
        return answer


# -- configuration ---------------------------------------------------------------------------------
PLACEMENTS = ("confirm", "detect")


@dataclass(frozen=True)
class RealRigConfig:
    """Which hardware the real rig uses and how it talks to the person; see real-rig.example.toml.

    `arm` (an inline `[dynamixel]` table) replaces `arm_config` (the path of one).
    """

    arm_config: str | None = None  # TOML with a [dynamixel] table (configs/arm.example.toml)
    calibration: str | None = None  # the file `toolstudio calibrate` wrote
    camera_serial: str | None = None  # None: the only connected RealSense
    playback_file: str | None = None  # a .db3 recording instead of the camera (no live world)
    fps: int = 30
    placement: str = "confirm"  # confirm: Enter after placing; detect: watch the camera
    place_tolerance: float = 0.015  # [m] how far from the asked spot the object may stand
    place_tries: int = 3  # prompts before a placement that cannot be seen is an error
    detect_timeout_s: float = 60.0  # placement = "detect": how long to watch before asking
    check_tool: bool = True  # compare the attached tool's image with the wire asked for
    tool_chamfer: float = paper.d_chamfer_same_tool  # [px] the paper's "same tool" threshold
    tool_tries: int = 3  # reshaping prompts before a mismatching tool must be accepted
    tool_dir: str = "recordings/tools"  # wire .json and bending templates of requested tools
    arm: Any = None  # a DynamixelConfig (inline [dynamixel] table, or given in code)

    def __post_init__(self) -> None:
        problems = []
        if self.placement not in PLACEMENTS:
            problems.append(f"placement {self.placement!r} must be one of {', '.join(PLACEMENTS)}")
        if not self.place_tolerance > 0 or not self.detect_timeout_s > 0:
            problems.append("place_tolerance and detect_timeout_s must be > 0")
        if self.place_tries < 1 or self.tool_tries < 1 or self.fps < 1:
            problems.append("place_tries, tool_tries and fps must be >= 1")
        if not self.tool_chamfer > 0:
            problems.append("tool_chamfer must be > 0")
        if problems:
            raise ConfigError("real rig config: " + "; ".join(problems))

    @classmethod
    def from_dict(cls, data: dict[str, Any], where: str = "real rig config") -> RealRigConfig:
        from toolstudio.rig.dynamixel import DynamixelConfig

        data = dict(data)
        known = {f.name: f for f in dataclasses.fields(cls) if f.name != "arm"}
        unknown = sorted(set(data) - set(known) - {"dynamixel"})
        if unknown:
            raise ConfigError(
                f"{where}: unknown key(s) {', '.join(unknown)}; known: "
                f"{', '.join([*known, 'dynamixel'])}"
            )
        kwargs: dict[str, Any] = {}
        if "dynamixel" in data:
            if "arm_config" in data:
                raise ConfigError(f"{where}: give arm_config or a [dynamixel] table, not both")
            kwargs["arm"] = DynamixelConfig.from_dict(data.pop("dynamixel"), f"{where} [dynamixel]")
        for name, value in data.items():
            default = known[name].default
            want: type = type(default) if default is not None else str
            if want is float and isinstance(value, int) and not isinstance(value, bool):
                value = float(value)
            if not isinstance(value, want) or (want is int and isinstance(value, bool)):
                raise ConfigError(f"{where}: {name} = {value!r} must be a {want.__name__}")
            kwargs[name] = value
        try:
            return cls(**kwargs)
        except ConfigError as exc:
            raise ConfigError(f"{where}: {exc}".replace("real rig config: ", "")) from None

    @classmethod
    def load(cls, path: str | Path) -> RealRigConfig:
        """Read `[real_rig]` (and an optional `[dynamixel]`) of a TOML file, or the whole file."""
        path = Path(path)
        try:
            data = tomllib.loads(path.read_text())
        except FileNotFoundError:
            raise ConfigError(
                f"real rig config {path} does not exist; copy configs/real-rig.example.toml "
                "and fill in your arm config, camera and calibration"
            ) from None
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise ConfigError(f"cannot read real rig config {path}: {exc}") from exc
        table = dict(data.get("real_rig", data))
        if "dynamixel" in data and "real_rig" in data:
            table["dynamixel"] = data["dynamixel"]
        return cls.from_dict(table, f"real rig config {path}")

    def load_arm(self) -> Any:
        """The DynamixelConfig: inline, or read from `arm_config`."""
        from toolstudio.rig.dynamixel import DynamixelConfig

        if self.arm is not None:
            return self.arm
        if self.arm_config is None:
            raise RealRigError(
                'the real rig config names no arm: set arm_config = "configs/arm.toml" (a copy '
                "of configs/arm.example.toml) or give a [dynamixel] table"
            )
        if not Path(self.arm_config).is_file():
            raise RealRigError(
                f"arm config {self.arm_config} does not exist (arm_config in the real rig "
                "config); copy configs/arm.example.toml there and set port, ids and zero_ticks"
            )
        return DynamixelConfig.load(self.arm_config)

    def load_calibration(self) -> Any:
        from toolstudio.calibration import Calibration

        if self.calibration is None:
            raise RealRigError(
                "the real rig config names no calibration: run `toolstudio calibrate` and set "
                'calibration = "recordings/calibration.json"'
            )
        if not Path(self.calibration).is_file():
            raise RealRigError(
                f"calibration {self.calibration} does not exist: run `toolstudio calibrate` "
                "first (it writes recordings/calibration.json), or fix calibration in the real "
                "rig config"
            )
        return Calibration.load(self.calibration)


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
    ) -> None:
        self.config = config
        self.options = options or RealRigConfig()
        self.operator: Operator = operator or ConsoleOperator()
        self._events: list[str] = []
        self.arm = EventArm(arm, self._event)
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

    def place_object(self, xy: ArrayLike) -> list[str]:
        xy = np.asarray(xy, dtype=float)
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
        import json

        folder = Path(self.options.tool_dir)
        try:
            folder.mkdir(parents=True, exist_ok=True)
            path = folder / f"tool-{number:03d}.json"
            path.write_text(json.dumps(wire.to_json(), indent=2))
        except OSError as exc:
            return f"could not write it to {folder}: {exc.strerror or exc}"
        out = f"points in {path}"
        try:
            from toolstudio.fabricate import FabricationError, plan_from_wire
            from toolstudio.fabricate.template_svg import write_template

            plan, _notes = plan_from_wire(wire, self.config)
            svg = write_template(path.with_suffix(".svg"), plan, title=f"tool {number}")
            out += f", 1:1 template {svg}"
        except (FabricationError, ImportError, OSError, ValueError) as exc:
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
        return RealRig(config, arm, camera, operator, options)
    except BaseException:
        opened.close()
        raise
