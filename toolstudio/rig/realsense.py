"""The Intel RealSense D435 colour stream as a `Camera`, live or played back from a recording.

Frames arrive on a background thread so `read()` never waits for the USB stream (the arm driver
calls it at every frame of a move). A live camera keeps only the latest frame (a slow consumer
sees the present, never a backlog); a recording played back not in real time hands over every
frame in order, so a replay is deterministic (docs/camera.md).

Why a recording is played on the sensor API (`context.load_device`, `set_real_time` *before*
`sensor.start(callback)`) and not through `rs.pipeline` as a live camera is (pyrealsense2 2.59):
the pipeline starts every playback in real time and only takes `set_real_time(False)` once
`start()` has returned, so a process starved of CPU in that window lost the first frames. On the
sensor API the playback calls the frame callback synchronously, so back-pressure in the callback
holds the playback, and its status turns `stopped` only after the last frame's callback returned.
The wheel links the system's libusb; where there is none we preload the `libusb-package` copy.
"""

from __future__ import annotations

import atexit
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
    from toolstudio.rig.calibration import Calibration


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

    def wake(self) -> None:
        """Wake a `put` waiting for room, so it sees the stop at once."""
        with self._cond:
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
        self._pipe: Any = None  # live: the pipeline
        self._playback: Any = None  # playback: the device's playback interface,
        self._sensor: Any = None  # its colour sensor,
        self._context: Any = None  # the context that loaded it,
        self._played = 0  # and the frames handed over so far
        self._stop = threading.Event()
        self._buffer = _FrameBuffer(ordered=self.is_playback and not config.real_time)
        if self.is_playback:
            self._start_playback()
            target = self._watch_playback
        else:
            self._start_live()
            target = self._reader
        self._thread = threading.Thread(target=target, name="realsense-reader", daemon=True)
        self._thread.start()
        atexit.register(self.close)  # one left open is closed before the SDK tears itself down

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

    def _start_live(self) -> None:
        rs, cfg, c = self._rs, self._rs.config(), self.config
        serials = [d.get_info(rs.camera_info.serial_number) for d in rs.context().devices]
        cfg.enable_device(select_serial(serials, c.serial))
        cfg.enable_stream(rs.stream.color, c.width, c.height, rs.format.rgb8, c.fps)
        self._pipe = rs.pipeline()
        try:
            profile = self._pipe.start(cfg)
        except RuntimeError as exc:
            raise CameraError(self._explain_start_failure(str(exc))) from exc
        device = profile.get_device()
        self.serial = device.get_info(rs.camera_info.serial_number)
        sensor = device.first_color_sensor()
        if sensor.supports(rs.option.enable_auto_exposure):
            sensor.set_option(rs.option.enable_auto_exposure, 1.0 if c.auto_exposure else 0.0)

    def _start_playback(self) -> None:
        rs, c = self._rs, self.config
        path = self._check_recording(Path(c.playback_file))  # type: ignore[arg-type]
        self._context = rs.context()  # kept: the device it loads lives as long as we play
        try:
            device = self._context.load_device(str(path))
        except RuntimeError as exc:
            raise CameraError(
                f"cannot play recording {path}: it is unreadable or not a RealSense recording "
                f"({exc})"
            ) from exc
        self._playback = device.as_playback()
        self._playback.set_real_time(c.real_time)
        self.serial = device.get_info(rs.camera_info.serial_number)
        for sensor in device.query_sensors():
            for profile in sensor.get_stream_profiles():
                if self._is_wanted(profile):
                    self._sensor = sensor
                    sensor.open(profile)
                    sensor.start(self._on_played_frame)
                    return
        raise CameraError(self._explain_start_failure("not in the recording", device))

    def _is_wanted(self, profile: Any) -> bool:
        rs, c = self._rs, self.config
        if profile.stream_type() != rs.stream.color or profile.format() != rs.format.rgb8:
            return False
        v = profile.as_video_stream_profile()
        return (v.width(), v.height(), profile.fps()) == (c.width, c.height, c.fps)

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

    def _explain_start_failure(self, reason: str, recording: Any = None) -> str:
        rs, c = self._rs, self.config
        if recording is not None:
            where = f"recording {c.playback_file}"
            offered = _describe_profiles(recording.query_sensors(), rs)
        else:
            where = f"camera {c.serial or '(the connected one)'}"
            devices = [
                d
                for d in rs.context().devices
                if c.serial in (None, d.get_info(rs.camera_info.serial_number))
            ]
            offered = _describe_profiles(devices[0].query_sensors(), rs) if devices else "?"
        return (
            f"{where} cannot give the colour stream {c.stream} ({reason}); it offers: {offered}. "
            "Set width/height/fps to one of these."
        )

    def _reader(self) -> None:
        """Live: pull framesets from the pipeline; no frame for `frame_timeout_s` is an error."""
        c = self.config
        received, last = 0, time.monotonic()
        while not self._stop.is_set():
            try:
                ok, frames = self._pipe.try_wait_for_frames(100)
            except RuntimeError as exc:
                self._buffer.finish(CameraError(f"camera {self.serial} stopped streaming: {exc}"))
                return
            if not ok:
                if time.monotonic() - last > c.frame_timeout_s:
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
            if received > c.settle_frames:
                self._buffer.put(self._frame(color, received - 1 - c.settle_frames), self._stop)

    def _on_played_frame(self, frame: Any) -> None:
        """The playback's frame callback: blocking here (ordered buffer full) holds the playback."""
        if self._stop.is_set():
            return
        self._buffer.put(self._frame(frame, self._played), self._stop)
        self._played += 1

    def _watch_playback(self) -> None:
        """The end of a recording: the playback stopped after at least one frame was handed over."""
        stopped = self._rs.playback_status.stopped
        while not self._stop.wait(0.02):
            if self._played and self._playback.current_status() == stopped:
                self._buffer.finish()
                return

    def _hold_playback(self, timeout: float = 2.0) -> None:
        """Pause the playback's read thread before stopping the sensor. Stopping a sensor while
        that thread still reads frames races with the device's teardown and corrupts the heap
        ("pure virtual method called"): 3 of 3 runs of 200 open/close cycles on a loaded machine
        crashed, 0 of 3,000 cycles once paused first."""
        rs = self._rs
        self._playback.pause()  # harmless on a playback that already stopped
        idle, deadline = (rs.playback_status.paused, rs.playback_status.stopped), time.monotonic()
        while self._playback.current_status() not in idle and time.monotonic() < deadline + timeout:
            time.sleep(0.002)

    def _frame(self, color: Any, index: int) -> CameraFrame:
        c = self.config
        rgb = np.asanyarray(color.get_data()).reshape(c.height, c.width, 3).copy()
        return CameraFrame(rgb, color.get_frame_number(), color.get_timestamp(), index)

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
        if self._pipe is None and self._sensor is None:
            return
        atexit.unregister(self.close)
        self._stop.set()  # first, so a callback waiting on a full buffer returns
        self._buffer.wake()
        self._thread.join(timeout=2.0)
        self._buffer.finish(CameraError("the RealSense camera is closed"))
        with contextlib.suppress(RuntimeError):  # already stopped by the SDK (device gone)
            if self._pipe is not None:
                self._pipe.stop()
            if self._sensor is not None:
                self._hold_playback()
                self._sensor.stop()
                self._sensor.close()
        # Drop the SDK objects now: a playback destroyed at interpreter exit calls back into Python.
        self._pipe = self._sensor = self._playback = self._context = None

    def __enter__(self) -> RealSenseCamera:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
