"""The Intel RealSense D435 colour stream as a `Camera`, live or played back from a recording.

A background thread pulls framesets from `rs.pipeline` so `read()` never waits for the USB
stream (the arm driver calls it at every frame of a move). Two ways of handing frames over:

* a live camera (and a recording played in real time) keeps only the *latest* frame: a slow
  consumer sees the present, never a backlog;
* a recording played back *not* in real time (the default for playback) hands over *every*
  recorded frame in order: the playback waits for the reader, so a replay is deterministic —
  each `read()` is the next recorded frame, and after the last one the last frame again.

Facts the code relies on (pyrealsense2 2.59, `shared/notes/hardware.md`): recordings are ROS2
`.db3` files; playback goes through the real pipeline with `enable_device_from_file` and the exact
recorded stream (format, size, fps), then `set_real_time(False)`. The wheel links the system's
libusb; where there is none we preload the copy shipped by the `libusb-package` wheel.

Decisions: `serial` is ignored for playback (a recording is one camera); auto-exposure settling
(dropping the first frames while exposure converges) applies to live cameras only, since a
recording already holds settled frames.
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from toolstudio.imaging import DEFAULT_THRESHOLDS, ColorThresholds
from toolstudio.rig.base import Camera

if TYPE_CHECKING:
    from toolstudio.calibration import Calibration


class CameraError(ConnectionError):
    """The camera or recording cannot deliver frames; the message says what to check."""


@functools.cache
def load_pyrealsense2() -> ModuleType:
    """Import pyrealsense2, preloading the wheel-shipped libusb when the system has none."""
    try:
        import pyrealsense2 as rs
    except ImportError as exc:
        if "libusb" not in str(exc) or not sys.platform.startswith("linux"):
            raise CameraError(f"cannot import pyrealsense2: {exc}") from exc
        try:
            import libusb_package
        except ImportError:
            raise CameraError(
                f"pyrealsense2 needs libusb ({exc}); install it with `apt-get install "
                "libusb-1.0-0` or `pip install libusb-package`"
            ) from exc
        lib = Path(libusb_package.__file__).with_name("libusb-1.0.so")
        ctypes.CDLL(str(lib), mode=ctypes.RTLD_GLOBAL)  # the loader reuses it by its soname
        import pyrealsense2 as rs
    return rs


@dataclass(frozen=True)
class RealSenseConfig:
    """Which camera (or recording) and which colour stream; the defaults are the paper's D435."""

    serial: str | None = None  # None: the only connected camera (several → refused, listed)
    width: int = 640
    height: int = 480
    fps: int = 30
    settle_frames: int = 30  # live only: frames dropped while auto-exposure converges (≈1 s)
    auto_exposure: bool = True
    playback_file: str | Path | None = None  # a `.db3` recording instead of a camera
    real_time: bool = False  # playback at the recorded pace (latest frame) instead of in order
    frame_timeout_s: float = 5.0  # no frame for this long: the camera counts as lost

    def __post_init__(self) -> None:
        for name in ("width", "height", "fps"):
            value = getattr(self, name)
            if not isinstance(value, int) or value <= 0:
                raise ValueError(
                    f"RealSenseConfig.{name} must be a positive integer, not {value!r}"
                )
        if self.settle_frames < 0:
            raise ValueError("RealSenseConfig.settle_frames must be ≥ 0")
        if self.frame_timeout_s <= 0:
            raise ValueError("RealSenseConfig.frame_timeout_s must be > 0")

    @property
    def stream(self) -> str:
        return f"{self.width}×{self.height} rgb8 @ {self.fps} fps"


@dataclass(frozen=True)
class CameraFrame:
    """One colour frame as it left the SDK, with its place in the stream."""

    rgb: NDArray[np.uint8]  # H×W×3, RGB
    number: int  # the SDK's frame counter
    timestamp_ms: float
    index: int  # frames handed over since start, from 0


def select_serial(available: list[str], wanted: str | None) -> str:
    """The serial number to open among the connected cameras, or a refusal that lists them."""
    if not available:
        which = f"with serial {wanted} " if wanted else ""
        raise CameraError(
            f"no RealSense camera {which}is connected; plug the D435 into a USB 3 port "
            "(check `rs-enumerate-devices`), or run from a recording with playback_file / --playback"
        )
    if wanted is None:
        if len(available) > 1:
            raise CameraError(
                f"{len(available)} RealSense cameras are connected ({', '.join(available)}); "
                "choose one with serial / --serial"
            )
        return available[0]
    if wanted not in available:
        raise CameraError(
            f"no RealSense camera with serial {wanted}; connected: {', '.join(available)}"
        )
    return wanted


def _describe_profiles(sensors: Any, rs: ModuleType) -> str:
    """The colour streams a device or recording offers, for refusal messages."""
    found = set()
    for sensor in sensors:
        for p in sensor.get_stream_profiles():
            if p.stream_type() == rs.stream.color and p.is_video_stream_profile():
                v = p.as_video_stream_profile()
                found.add(f"{v.width()}×{v.height()} {str(p.format()).split('.')[-1]} @ {p.fps()}")
    return ", ".join(sorted(found)) or "none"


class _FrameBuffer:
    """Hand-over between the reader thread and `read()`: latest-wins, or in order with back-pressure."""

    def __init__(self, ordered: bool, capacity: int = 2) -> None:
        self.ordered = ordered
        self._queue: deque[CameraFrame] = deque(maxlen=None if ordered else 1)
        self._capacity = capacity
        self._cond = threading.Condition()
        self.latest: CameraFrame | None = None
        self.error: Exception | None = None
        self.ended = False

    def put(self, frame: CameraFrame, stop: threading.Event) -> None:
        with self._cond:
            while self.ordered and len(self._queue) >= self._capacity and not stop.is_set():
                self._cond.wait(0.1)
            self._queue.append(frame)
            if not self.ordered:
                self.latest = frame
            self._cond.notify_all()

    @property
    def exhausted(self) -> bool:
        """The reader has stopped cleanly and every frame was taken."""
        with self._cond:
            return self.ended and self.error is None and not (self.ordered and self._queue)

    def finish(self, error: Exception | None = None) -> None:
        with self._cond:
            self.ended, self.error = True, error
            self._cond.notify_all()

    def next(self, timeout: float) -> CameraFrame | None:
        """The next frame not yet taken; None at the end of a recording."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while not self._queue:
                if self.error is not None:
                    raise self.error
                if self.ended:
                    return None
                left = deadline - time.monotonic()
                if left <= 0:
                    raise CameraError(f"no camera frame within {timeout:.1f} s")
                self._cond.wait(left)
            frame = self._queue.popleft()
            self.latest = frame
            self._cond.notify_all()
            return frame

    def newest(self, timeout: float) -> CameraFrame:
        """The latest frame, waiting only for the first one."""
        with self._cond:
            if self.latest is None:
                self._cond.wait_for(lambda: self.latest or self.ended, timeout)
            if self.error is not None:
                raise self.error
            if self.latest is None:
                raise CameraError(f"no camera frame within {timeout:.1f} s")
            return self.latest


class RealSenseCamera(Camera):
    """The D435 colour stream (or a `.db3` recording of it) with a calibration of the table.

    Without a calibration the camera still streams (that is how `toolstudio calibrate` sees the
    table), but `camera_from_world` refuses until one is given.
    """

    def __init__(
        self, config: RealSenseConfig = RealSenseConfig(), calibration: Calibration | None = None
    ) -> None:
        self.config = config
        self.calibration: Calibration | None = None
        self.thresholds: ColorThresholds = DEFAULT_THRESHOLDS
        if calibration is not None:
            self.set_calibration(calibration)
        self.serial = ""
        self._rs = load_pyrealsense2()
        self._pipe: Any = None
        self._playback: Any = None
        self._stop = threading.Event()
        self._buffer = _FrameBuffer(ordered=self.is_playback and not config.real_time)
        self._start()
        self._thread = threading.Thread(target=self._reader, name="realsense-reader", daemon=True)
        self._thread.start()

    # -- calibration -----------------------------------------------------------------------------
    def set_calibration(self, calibration: Calibration) -> None:
        calibration.check_image_size(self.config.width, self.config.height)
        self.calibration = calibration
        self.thresholds = calibration.thresholds

    @property
    def camera_from_world(self) -> NDArray[np.float64]:  # type: ignore[override]
        if self.calibration is None:
            raise RuntimeError(
                "the RealSense camera is not calibrated: run `toolstudio calibrate` and give its "
                "calibration file to the camera"
            )
        return self.calibration.camera_from_world

    # -- streaming -------------------------------------------------------------------------------
    @property
    def is_playback(self) -> bool:
        return self.config.playback_file is not None

    @property
    def ended(self) -> bool:
        """A recording played to its end (the last frame stays readable)."""
        return self._buffer.exhausted

    def _start(self) -> None:
        rs, cfg = self._rs, self._rs.config()
        c = self.config
        if self.is_playback:
            path = self._check_recording(Path(c.playback_file))  # type: ignore[arg-type]
            cfg.enable_device_from_file(str(path), repeat_playback=False)
        else:
            serials = [d.get_info(rs.camera_info.serial_number) for d in rs.context().devices]
            cfg.enable_device(select_serial(serials, c.serial))
        cfg.enable_stream(rs.stream.color, c.width, c.height, rs.format.rgb8, c.fps)
        self._pipe = rs.pipeline()
        try:
            profile = self._pipe.start(cfg)
        except RuntimeError as exc:
            raise CameraError(self._explain_start_failure(exc)) from exc
        device = profile.get_device()
        self.serial = device.get_info(rs.camera_info.serial_number)
        if self.is_playback:
            self._playback = device.as_playback()
            self._playback.set_real_time(c.real_time)
        else:
            sensor = device.first_color_sensor()
            if sensor.supports(rs.option.enable_auto_exposure):
                sensor.set_option(rs.option.enable_auto_exposure, 1.0 if c.auto_exposure else 0.0)

    def _check_recording(self, path: Path) -> Path:
        if not path.is_file():
            raise CameraError(
                f"recording {path} does not exist; give the path of a .db3 recording "
                "(scripts/make_realsense_fixture.py makes one from the simulator)"
            )
        if path.suffix == ".bag":
            raise CameraError(
                f"{path} is a ROS1 .bag; pyrealsense2 2.59 plays .db3: convert it once with "
                "`pyrealsense2.context().convert_bag_to_db3(...)` or re-record it"
            )
        if path.suffix != ".db3":
            raise CameraError(f"{path} is not a RealSense recording (expected a .db3 file)")
        return path

    def _explain_start_failure(self, exc: RuntimeError) -> str:
        rs, c = self._rs, self.config
        if self.is_playback:
            where = f"recording {c.playback_file}"
            try:
                device = rs.context().load_device(str(c.playback_file))
                offered = _describe_profiles(device.query_sensors(), rs)
            except RuntimeError:
                return f"cannot play {where}: it is unreadable or not a RealSense recording ({exc})"
        else:
            where = f"camera {c.serial or '(the connected one)'}"
            devices = [
                d
                for d in rs.context().devices
                if c.serial in (None, d.get_info(rs.camera_info.serial_number))
            ]
            offered = _describe_profiles(devices[0].query_sensors(), rs) if devices else "?"
        return (
            f"{where} cannot give the colour stream {c.stream} ({exc}); it offers: {offered}. "
            "Set width/height/fps to one of these."
        )

    def _reader(self) -> None:
        c, rs = self.config, self._rs
        poll_ms = 100
        received, last = 0, time.monotonic()
        settle = 0 if self.is_playback else c.settle_frames
        while not self._stop.is_set():
            try:
                ok, frames = self._pipe.try_wait_for_frames(poll_ms)
            except RuntimeError as exc:
                self._buffer.finish(CameraError(f"camera {self.serial} stopped streaming: {exc}"))
                return
            if not ok:
                if self._playback is not None:
                    if self._playback.current_status() == rs.playback_status.stopped:
                        self._buffer.finish()
                        return
                elif time.monotonic() - last > c.frame_timeout_s:
                    self._buffer.finish(
                        CameraError(
                            f"no frame from camera {self.serial} for {c.frame_timeout_s:.0f} s: "
                            "unplugged, or the USB port too slow (use USB 3)?"
                        )
                    )
                    return
                continue
            last = time.monotonic()
            color = frames.get_color_frame()
            if not color:
                continue
            received += 1
            if received <= settle:
                continue
            rgb = np.asanyarray(color.get_data()).reshape(c.height, c.width, 3).copy()
            frame = CameraFrame(
                rgb, color.get_frame_number(), color.get_timestamp(), received - 1 - settle
            )
            self._buffer.put(frame, self._stop)

    def next_frame(self, timeout: float | None = None) -> CameraFrame | None:
        """The next frame not yet handed out (in order for a playback); None after the last."""
        return self._buffer.next(self._timeout(timeout))

    def latest(self, timeout: float | None = None) -> CameraFrame:
        """What `read()` returns, with its frame number and timestamp."""
        if self._buffer.ordered:
            frame = self._buffer.next(self._timeout(timeout))
            if frame is not None:
                return frame
        return self._buffer.newest(self._timeout(timeout))

    def read(self) -> NDArray[np.uint8]:
        return self.latest().rgb.copy()

    def _timeout(self, timeout: float | None) -> float:
        if timeout is not None:
            return timeout
        c = self.config
        return c.frame_timeout_s + (0 if self.is_playback else c.settle_frames / c.fps)

    def close(self) -> None:
        if self._pipe is None:
            return
        self._stop.set()
        self._thread.join(timeout=2.0)
        self._buffer.finish(CameraError("the RealSense camera is closed"))
        with contextlib.suppress(RuntimeError):  # already stopped by the SDK (device gone)
            self._pipe.stop()
        self._pipe = None

    def __enter__(self) -> RealSenseCamera:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
