"""The real arm: two Dynamixel XM430-W350-R servos on a protocol 2.0 bus (U2D2 or similar).

`DynamixelArm` implements `toolstudio.rig.base.Arm`, so collection, execution and the studio drive
it like the simulated arm. What it adds is what hardware needs:

- Connect: open the port (a missing adapter is a ConnectionError that names the port and the fix),
  ping every ID and check its model number (1020), put the servo in position mode (torque off
  first: Operating Mode is EEPROM), read its own Min/Max Position Limit, refuse to start when the
  arm stands outside the joint limits (a wrong `zero_ticks` or `directions` would otherwise swing
  it), then torque on. A servo that does not answer is diagnosed: which IDs answer, or at which
  baud rate it does.
- Move (the paper's trajectory): both joints start together (one sync write of the goals) and
  arrive together at constant joint velocity: the joint with the larger change runs at
  `rig.arm.joint_speed`, the other at the proportionally smaller Profile Velocity (integer units of
  0.229 rpm, chosen so both arrival times agree best). Profile Acceleration defaults to 0 (the
  factory value: a rectangular velocity profile, i.e. exactly constant velocity); when non-zero it
  is scaled per joint like the velocity so both ramps last equally long and the joints still
  arrive together. The move ends when every joint is within `position_tolerance` of its goal and
  no servo reports Moving; it fails after the expected duration + `move_timeout`.
- Frames: during a move the driver sync-reads the positions at regular instants (`frame_rate`)
  and calls `on_frame(θ)` right after each read, then once more on arrival, so a rig that grabs a
  camera image in the callback records joint angles and images at the same instants.
- Safety: goals outside the rig's joint limits are refused by `Arm.move` and goals outside a
  servo's own position limits here, before anything is written (never clamped). Torque goes off
  on `close()` (also via the context manager, at garbage collection and at interpreter exit), and
  on Ctrl-C during a move; any other exception during a move stops the arm where it is
  (goal := present position). A stall (no progress for `stall_time` while the current is high or
  the servo has stopped) stops the arm the same way and raises `StallError`. Communication
  failures and servo error bits raise exceptions naming the joint, the ID, the port and the SDK's
  own message (`getTxRxResult` / `getRxPacketError`, Hardware Error Status decoded).

The SDK's port is not thread-safe; every transaction here takes a lock, so another thread may call
`angles()` during a move. `GroupSyncRead` drops each status packet's error byte, so positions are
sync-read with `GroupSyncRead.txPacket` + `readRx` per ID, which keeps it (hardware alerts are seen
at the next frame).
"""

from __future__ import annotations

import contextlib
import logging
import math
import select
import signal
import termios
import threading
import time
import tomllib
import weakref
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
from dynamixel_sdk import (
    COMM_RX_CORRUPT,
    COMM_RX_TIMEOUT,
    COMM_SUCCESS,
    COMM_TX_FAIL,
    GroupSyncRead,
    GroupSyncWrite,
    PacketHandler,
    PortHandler,
)
from numpy.typing import ArrayLike, NDArray

from toolstudio.config import ConfigError, RigConfig
from toolstudio.rig import xm430
from toolstudio.rig.base import Arm, FrameCallback, JointLimitError
from toolstudio.rig.xm430 import reg

log = logging.getLogger(__name__)

# How far outside the joint limits the arm may stand at connect (a hand-placed arm is not exact).
START_LIMIT_MARGIN = math.radians(2.0)
_BAUD_SCAN_ORDER = (57_600, 1_000_000, 115_200, 2_000_000, 3_000_000, 4_000_000)


# -- errors --------------------------------------------------------------------------------------


class DynamixelError(RuntimeError):
    """The bus or a servo did something the arm cannot go on with; the message says what to do."""


class ServoConnectionError(DynamixelError, ConnectionError):
    """The port cannot be opened or used, or a servo does not answer (properly)."""


class ServoNotFoundError(ServoConnectionError):
    """A configured ID did not answer a ping."""


class WrongModelError(DynamixelError):
    """A servo answered with another model number than the configured one."""


class ServoPacketError(DynamixelError):
    """A servo refused an instruction (status packet error byte)."""


class ServoHardwareError(DynamixelError):
    """A servo latched a hardware error (overload, overheating, ...) and turned its torque off."""


class StallError(DynamixelError):
    """A joint stopped making progress during a move; the arm was stopped where it is."""


class MoveTimeoutError(DynamixelError, TimeoutError):
    """A move did not end in its expected time + `move_timeout`; the arm was stopped."""


class StartPoseError(DynamixelError):
    """At connect, the arm stands outside the joint limits: zero offsets or directions are wrong."""


# -- configuration -------------------------------------------------------------------------------


@dataclass(frozen=True)
class DynamixelConfig:
    """The bus and the servos of the real arm; `configs/arm.example.toml` documents each field.

    Joint i is servo `ids[i]`; its angle is θ_i = directions[i] · (tick − zero_ticks[i]) · 2π/4096.
    """

    port: str = "/dev/ttyUSB0"
    baud_rate: int = 57_600  # the XM430 factory default
    ids: tuple[int, ...] = (1, 2)
    zero_ticks: tuple[int, ...] = (xm430.CENTRE_TICK, xm430.CENTRE_TICK)
    directions: tuple[int, ...] = (1, 1)
    model_number: int = xm430.MODEL_NUMBER
    profile_acceleration: int = 0  # units of 214.577 rev/min²; 0 = constant velocity (factory)
    move_timeout: float = 2.0  # s a move may take beyond its expected duration
    position_tolerance: int = 6  # ticks (0.088° each) from the goal that count as arrived
    frame_rate: float = 30.0  # Hz: positions read and on_frame called (the D435 colour rate)
    stall_time: float = 0.3  # s without progress that make a stall
    stall_progress: int = 3  # ticks a joint must advance within stall_time
    stall_current_ma: float = 1000.0  # |current| above this while not progressing = stall
    comm_retries: int = 1  # extra tries of a read/write that failed on the bus
    reply_timeout_ms: float = 0.0  # extra wait for a reply beyond the SDK's ≈34 ms
    reboot_on_error: bool = False  # at connect, reboot a servo with a latched hardware error

    def __post_init__(self) -> None:
        n = len(self.ids)
        problems = []
        if n == 0:
            problems.append("ids is empty")
        if len(set(self.ids)) != n or not all(0 <= i <= 252 for i in self.ids):
            problems.append(f"ids {list(self.ids)} must be distinct, each 0..252")
        for name in ("zero_ticks", "directions"):
            if len(getattr(self, name)) != n:
                problems.append(f"{name} needs {n} values (one per id), got {getattr(self, name)}")
        if any(d not in (1, -1) for d in self.directions):
            problems.append(f"directions {list(self.directions)} must each be 1 or -1")
        if any(not 0 <= z < xm430.TICKS_PER_REV for z in self.zero_ticks):
            problems.append(f"zero_ticks {list(self.zero_ticks)} must each be 0..4095")
        if self.baud_rate not in xm430.SDK_BAUD_RATES:
            problems.append(
                f"baud_rate {self.baud_rate} is not one the SDK supports "
                f"({', '.join(map(str, xm430.SDK_BAUD_RATES))})"
            )
        positive = ("move_timeout", "frame_rate", "stall_time", "stall_current_ma")
        problems += [f"{name} must be > 0" for name in positive if not getattr(self, name) > 0]
        if self.profile_acceleration < 0 or self.position_tolerance < 1 or self.stall_progress < 1:
            problems.append(
                "profile_acceleration must be >= 0, position_tolerance and stall_progress >= 1"
            )
        if self.comm_retries < 0 or self.reply_timeout_ms < 0:
            problems.append("comm_retries and reply_timeout_ms must be >= 0")
        if problems:
            raise ConfigError("arm config: " + "; ".join(problems))

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], where: str = "arm config") -> DynamixelConfig:
        """From a TOML table; `zero_rad` (θ = 0 as radians from the horn's centre mark) may
        replace `zero_ticks`."""
        data = dict(data)
        known = {f.name: f for f in fields(cls)}
        if "zero_rad" in data:
            if "zero_ticks" in data:
                raise ConfigError(f"{where}: give zero_ticks or zero_rad, not both")
            zero_rad = data.pop("zero_rad")
            if not isinstance(zero_rad, list):
                raise ConfigError(f"{where}: zero_rad must be a list of radians")
            data["zero_ticks"] = [
                xm430.CENTRE_TICK + round(float(z) / xm430.RAD_PER_TICK) for z in zero_rad
            ]
        unknown = sorted(set(data) - set(known))
        if unknown:
            raise ConfigError(
                f"{where}: unknown key(s) {', '.join(unknown)}; known: "
                f"{', '.join([*known, 'zero_rad'])}"
            )
        kwargs: dict[str, Any] = {}
        for name, value in data.items():
            default = known[name].default
            try:
                if isinstance(default, tuple):
                    if not isinstance(value, list | tuple):
                        raise TypeError("expected a list")
                    kwargs[name] = tuple(_as_int(v) for v in value)
                elif isinstance(default, bool):
                    if not isinstance(value, bool):
                        raise TypeError("expected true or false")
                    kwargs[name] = value
                elif isinstance(default, int):
                    kwargs[name] = _as_int(value)
                elif isinstance(default, float):
                    kwargs[name] = float(value)
                else:
                    if not isinstance(value, str):
                        raise TypeError("expected a string")
                    kwargs[name] = value
            except (TypeError, ValueError) as exc:
                raise ConfigError(f"{where}: {name} = {value!r}: {exc}") from None
        try:
            return cls(**kwargs)
        except ConfigError as exc:
            raise ConfigError(f"{where}: {exc}".replace("arm config: ", "")) from None

    @classmethod
    def load(cls, path: str | Path) -> DynamixelConfig:
        """Read `[dynamixel]` (or the whole file) of a TOML file."""
        path = Path(path)
        try:
            data = tomllib.loads(path.read_text())
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise ConfigError(f"cannot read arm config {path}: {exc}") from exc
        return cls.from_dict(data.get("dynamixel", data), str(path))

    # -- units -----------------------------------------------------------------------------------
    def angles_from_ticks(self, ticks: ArrayLike) -> NDArray[np.float64]:
        ticks = np.asarray(ticks, dtype=float)
        return (
            np.asarray(self.directions) * (ticks - np.asarray(self.zero_ticks)) * xm430.RAD_PER_TICK
        )

    def ticks_from_angles(self, theta: ArrayLike) -> NDArray[np.int64]:
        theta = np.asarray(theta, dtype=float)
        ticks = (
            np.asarray(self.zero_ticks) + np.asarray(self.directions) * theta / xm430.RAD_PER_TICK
        )
        return np.round(ticks).astype(np.int64)


def _as_int(value: Any) -> int:
    if isinstance(value, bool) or not float(value).is_integer():
        raise ValueError("expected an integer")
    return int(value)


# -- the bus -------------------------------------------------------------------------------------

_COMM_HINTS = {
    COMM_RX_TIMEOUT: "no reply: check the 12 V supply, the cable, the ID and the baud rate",
    COMM_RX_CORRUPT: "garbled reply: two servos with the same ID, a wrong baud rate or a bad cable",
    COMM_TX_FAIL: "could not write to the port: is the USB adapter unplugged?",
    -1000: "the port is busy: another thread or program uses it",
}


@contextlib.contextmanager
def _sigint_deferred() -> Iterator[None]:
    """Let a second Ctrl-C wait until the torque is off instead of interrupting the torque-off."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    received: list[int] = []
    try:
        previous = signal.signal(signal.SIGINT, lambda sig, frame: received.append(sig))
    except ValueError:  # not the main interpreter
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
        if received and callable(previous):
            previous(signal.SIGINT, None)


@dataclass(frozen=True)
class ServoState:
    """One sync read of all joints: ticks, angles, Moving flags and currents."""

    ticks: NDArray[np.int64]
    angles: NDArray[np.float64]
    moving: NDArray[np.bool_]
    current_ma: NDArray[np.float64]


class WaitingPortHandler(PortHandler):
    """The SDK's port, waiting in select() for reply bytes instead of spinning on read().

    The SDK polls `readPort` in a tight loop until a status packet is complete: a whole core per
    transaction, taken from the camera and segmentation threads (and, in tests, from the emulator
    that should answer). Here an empty read waits up to 2 ms for the port to become readable, which
    answers as soon as a byte arrives. `extra_timeout_ms` lengthens the SDK's reply timeout for USB
    adapters with a long latency timer or a heavily loaded PC.
    """

    extra_timeout_ms = 0.0

    def readPort(self, length: int) -> bytes:  # the SDK's names
        data = self.ser.read(length)
        if not data:
            select.select([self.ser.fileno()], [], [], 0.002)
            data = self.ser.read(length)
        return data

    def setPacketTimeout(self, packet_length: int) -> None:
        super().setPacketTimeout(packet_length)
        self.packet_timeout += self.extra_timeout_ms

    def setPacketTimeoutMillis(self, msec: float) -> None:
        super().setPacketTimeoutMillis(msec + self.extra_timeout_ms)


class DynamixelBus:
    """The SDK's port + packet handler with the error handling every call needs."""

    def __init__(self, config: DynamixelConfig) -> None:
        self.config = config
        self.port_name = config.port
        self.lock = threading.RLock()
        self.port = WaitingPortHandler(config.port)
        self.port.extra_timeout_ms = config.reply_timeout_ms
        self.ph = PacketHandler(xm430.PROTOCOL)
        self.is_open = False
        try:
            self.port.openPort()
        except (OSError, termios.error) as exc:
            raise ServoConnectionError(
                f"cannot open the Dynamixel port {config.port}: {exc}. Plug in the U2D2/USB "
                f"adapter, check `port` in the arm config (ls /dev/serial/by-id/ lists adapters), "
                f"and that you may use it (sudo usermod -aG dialout $USER, then log in again)"
            ) from exc
        self.is_open = True
        self.set_baud(config.baud_rate)

    def set_baud(self, baud: int) -> None:
        with self.lock:
            try:
                ok = self.port.setBaudRate(baud)
            except (OSError, termios.error) as exc:
                raise self.lost(exc, f"setting {baud} baud") from exc
        if not ok:
            raise ServoConnectionError(f"the SDK refused the baud rate {baud} on {self.port_name}")

    def label(self, servo_id: int) -> str:
        ids = self.config.ids
        return (
            f"joint {ids.index(servo_id) + 1} (ID {servo_id})"
            if servo_id in ids
            else f"ID {servo_id}"
        )

    def lost(self, exc: BaseException, what: str) -> ServoConnectionError:
        return ServoConnectionError(
            f"lost the Dynamixel port {self.port_name} while {what}: {exc}. Is the USB adapter "
            f"unplugged or the supply off? Reconnect and start again"
        )

    def _call(self, what: str, servo_id: int, fn: Any, *args: Any) -> tuple[Any, int]:
        """Run one SDK transaction; returns (value, error byte) or raises a named error."""
        last = COMM_SUCCESS
        for _attempt in range(self.config.comm_retries + 1):
            with self.lock:
                try:
                    out = fn(self.port, *args)
                except (OSError, termios.error) as exc:
                    self.port.is_using = False
                    raise self.lost(exc, what) from exc
            value, comm, error = out if len(out) == 3 else (None, *out)
            if comm == COMM_SUCCESS:
                return value, error
            last = comm
        hint = _COMM_HINTS.get(last, "")
        raise ServoConnectionError(
            f"{self.label(servo_id)} on {self.port_name} at {self.port.getBaudRate()} baud, "
            f"{what}: {self.ph.getTxRxResult(last)} ({hint})"
        )

    def check_error(self, servo_id: int, error: int, what: str) -> None:
        if not error:
            return
        if error & 0x80:
            status = self.read(servo_id, "hardware_error_status", check_alert=False)
            raise ServoHardwareError(
                f"{self.label(servo_id)} reports a hardware error while {what}: "
                f"{xm430.describe_hardware_error(status)} (Hardware Error Status 0x{status:02x}; "
                f"{self.ph.getRxPacketError(error)}). The servo turned its torque off: remove the "
                f"cause (obstacle, load, supply), then power-cycle it or set reboot_on_error = true"
            )
        raise ServoPacketError(
            f"{self.label(servo_id)} refused {what}: {self.ph.getRxPacketError(error)} "
            f"(status error 0x{error:02x})"
        )

    # -- single-servo transactions ----------------------------------------------------------------
    def ping(self, servo_id: int) -> tuple[int, int, int]:
        """(model number, comm result, error) without raising: the caller diagnoses."""
        with self.lock:
            try:
                return self.ph.ping(self.port, servo_id)
            except (OSError, termios.error) as exc:
                self.port.is_using = False
                raise self.lost(exc, f"pinging ID {servo_id}") from exc

    def read(self, servo_id: int, name: str, check_alert: bool = True) -> int:
        r = reg(name)
        fn = {1: self.ph.read1ByteTxRx, 2: self.ph.read2ByteTxRx, 4: self.ph.read4ByteTxRx}[r.size]
        what = f"reading {name} (address {r.address})"
        value, error = self._call(what, servo_id, fn, servo_id, r.address)
        self.check_error(servo_id, error if check_alert else error & 0x7F, what)
        return xm430.to_signed(value, r.size) if r.signed else value

    def write(self, servo_id: int, name: str, value: int) -> None:
        r = reg(name)
        fn = {1: self.ph.write1ByteTxRx, 2: self.ph.write2ByteTxRx, 4: self.ph.write4ByteTxRx}[
            r.size
        ]
        what = f"writing {name} = {value} (address {r.address})"
        unsigned = value & ((1 << (8 * r.size)) - 1)
        _, error = self._call(what, servo_id, fn, servo_id, r.address, unsigned)
        self.check_error(servo_id, error, what)

    def reboot(self, servo_id: int) -> None:
        _, error = self._call("rebooting", servo_id, self.ph.reboot, servo_id)
        self.check_error(servo_id, error & 0x7F, "rebooting")

    # -- group transactions -----------------------------------------------------------------------
    def sync_write(self, start: int, size: int, data: Mapping[int, list[int]], what: str) -> None:
        group = GroupSyncWrite(self.port, self.ph, start, size)
        for servo_id, payload in data.items():
            group.addParam(servo_id, payload)
        with self.lock:
            try:
                comm = group.txPacket()
            except (OSError, termios.error) as exc:
                self.port.is_using = False
                raise self.lost(exc, what) from exc
        if comm != COMM_SUCCESS:
            raise ServoConnectionError(
                f"sync write on {self.port_name}, {what}: {self.ph.getTxRxResult(comm)}"
            )

    def sync_read(self, ids: tuple[int, ...], start: int, size: int) -> dict[int, bytes]:
        """One SYNC_READ; raises on a missing reply or a servo error bit (naming the servo)."""
        group = GroupSyncRead(self.port, self.ph, start, size)
        for servo_id in ids:
            group.addParam(servo_id)
        what = f"sync-reading {size} bytes at address {start}"
        comm, failed = COMM_SUCCESS, ids[0]
        for _attempt in range(self.config.comm_retries + 1):
            replies: list[tuple[int, bytes, int]] = []
            with self.lock:
                try:
                    comm = group.txPacket()
                    for servo_id in ids if comm == COMM_SUCCESS else ():
                        data, comm, error = self.ph.readRx(self.port, servo_id, size)
                        if comm != COMM_SUCCESS:
                            failed = servo_id
                            break
                        replies.append((servo_id, bytes(data), error))
                except (OSError, termios.error) as exc:
                    self.port.is_using = False
                    raise self.lost(exc, what) from exc
            if comm == COMM_SUCCESS:
                for servo_id, _data, error in replies:
                    self.check_error(servo_id, error, what)
                return {servo_id: data for servo_id, data, _error in replies}
        raise ServoConnectionError(
            f"{self.label(failed)} on {self.port_name}, {what}: "
            f"{self.ph.getTxRxResult(comm)} ({_COMM_HINTS.get(comm, '')})"
        )

    # -- shutdown -------------------------------------------------------------------------------
    def torque_off(self, ids: tuple[int, ...]) -> list[str]:
        """Best effort, never raises: one broadcast sync write, then a confirmed write per servo.

        Returns what failed (empty when every servo confirmed torque off).
        """
        if not self.is_open:
            return ["the port is closed"]
        self.port.is_using = False  # a Ctrl-C inside an SDK call leaves the port marked busy
        failures = []
        with contextlib.suppress(DynamixelError):
            self.sync_write(reg("torque_enable").address, 1, {i: [0] for i in ids}, "torque off")
        for servo_id in ids:
            try:
                self.write(servo_id, "torque_enable", 0)
            except ServoHardwareError:
                pass  # a latched hardware error means the servo already turned torque off
            except DynamixelError as exc:
                failures.append(str(exc))
        return failures

    def close(self) -> None:
        if self.is_open:
            with contextlib.suppress(Exception):
                self.port.closePort()
            self.is_open = False


def _shutdown(bus: DynamixelBus, ids: tuple[int, ...]) -> None:
    """Torque off and close the port (also the finalizer: no reference to the arm itself)."""
    with _sigint_deferred():
        failures = bus.torque_off(ids)
        bus.close()
    if failures:
        log.warning(
            "could not confirm torque off on %s: %s. The servos may still hold their position: "
            "switch their supply off",
            bus.port_name,
            "; ".join(failures),
        )


# -- the arm -------------------------------------------------------------------------------------


def path_deviation(delta_ticks: ArrayLike, velocities: list[int]) -> float:
    """Largest distance [ticks] of a joint from the straight joint-space path start → goal.

    With constant velocities v_i a joint i that should take T (the larger joint's time) takes
    T_i = |Δ_i|/v_i instead; it is furthest off the line when the first of the two arrives.
    """
    delta = np.abs(np.asarray(delta_ticks, dtype=float))
    j = int(np.argmax(delta))
    if delta[j] == 0:
        return 0.0
    t_big = delta[j] / velocities[j]
    worst = 0.0
    for d, v in zip(delta, velocities, strict=True):
        if d:
            t = d / v
            worst = max(worst, d * (1 - min(t, t_big) / max(t, t_big)))
    return float(worst)


def profile_for(
    delta_ticks: ArrayLike, v_nominal: float, accel: int = 0
) -> tuple[list[int], list[int]]:
    """Integer Profile Velocity / Acceleration per joint so that all joints arrive together.

    The joint with the larger change gets ≈ `v_nominal` units; the others the proportional
    velocity, at least 1 (0 would mean "as fast as possible" to the servo). Velocities are whole
    units of 0.229 rpm, so the ratio is quantised: the larger joint's velocity is searched down to
    80 % of nominal for the integer pair that keeps the joints closest to the straight joint-space
    path (`path_deviation`; at the default 0.5 rad/s typically ≈ 0.2°, at worst ≈ 2° for a full
    90° move). Accelerations scale like the velocities, so all ramps last equally long.
    """
    delta = np.abs(np.asarray(delta_ticks, dtype=float))
    big = float(delta.max())
    top = max(1, round(v_nominal))
    best: tuple[float, list[int]] | None = None
    for v_big in range(top, max(1, math.floor(0.8 * v_nominal)) - 1, -1):
        vs = [max(1, round(v_big * d / big)) if big > 0 else v_big for d in delta]
        deviation = path_deviation(delta, vs)
        if best is None or deviation < best[0] - 0.5:  # half a tick better is worth a slower move
            best = (deviation, vs)
    assert best is not None
    velocities = best[1]
    v_big = max(velocities)
    accels = [max(1, round(accel * v / v_big)) if accel > 0 else 0 for v in velocities]
    return velocities, accels


class DynamixelArm(Arm):
    """The XM430 arm; use as a context manager (torque off when the block ends, however)."""

    def __init__(self, rig: RigConfig, config: DynamixelConfig) -> None:
        if len(config.ids) != rig.arm.n_joints:
            raise ConfigError(
                f"the arm config lists {len(config.ids)} servo ids {list(config.ids)} but the rig "
                f"has {rig.arm.n_joints} joints: give one id per joint"
            )
        self.rig = rig
        self.config = config
        self.ids = tuple(config.ids)
        self.v_nominal = xm430.rad_s_to_velocity_units(rig.arm.joint_speed)
        if self.v_nominal < 1:
            raise ConfigError(
                f"rig.arm.joint_speed {rig.arm.joint_speed} rad/s is below the servos' smallest "
                f"profile velocity (0.229 rpm = 0.024 rad/s): make it faster"
            )
        self.servo_limits: list[tuple[int, int]] = []
        self.last_state: ServoState | None = None
        self._torque = False
        self.bus = DynamixelBus(config)
        self._finalizer = weakref.finalize(self, _shutdown, self.bus, self.ids)
        try:
            self._connect()
        except BaseException:
            self.close()
            raise

    # -- connect ---------------------------------------------------------------------------------
    def _connect(self) -> None:
        bus = self.bus
        for servo_id in self.ids:
            model, comm, _error = bus.ping(servo_id)
            if comm != COMM_SUCCESS:
                self._diagnose_missing(servo_id, comm)
            if model != self.config.model_number:
                raise WrongModelError(
                    f"{bus.label(servo_id)} on {bus.port_name} is model {model} "
                    f"({xm430.model_name(model)}), not {self.config.model_number} "
                    f"({xm430.model_name(self.config.model_number)}): plug in the right servo, or "
                    f"check that `ids` names the arm's servos"
                )
        for servo_id in self.ids:
            status = bus.read(servo_id, "hardware_error_status", check_alert=False)
            if status and self.config.reboot_on_error:
                log.warning(
                    "rebooting %s: %s", bus.label(servo_id), xm430.describe_hardware_error(status)
                )
                bus.reboot(servo_id)
                time.sleep(0.1)
                status = bus.read(servo_id, "hardware_error_status", check_alert=False)
            if status:
                raise ServoHardwareError(
                    f"{bus.label(servo_id)} has a latched hardware error: "
                    f"{xm430.describe_hardware_error(status)} (Hardware Error Status 0x{status:02x}): "
                    f"remove the cause, then power-cycle the servos or set reboot_on_error = true"
                )
            bus.write(servo_id, "torque_enable", 0)  # EEPROM (operating mode) needs torque off
            if bus.read(servo_id, "operating_mode") != xm430.POSITION_MODE:
                bus.write(servo_id, "operating_mode", xm430.POSITION_MODE)
            lo = bus.read(servo_id, "min_position_limit")
            hi = bus.read(servo_id, "max_position_limit")
            self.servo_limits.append((lo, hi))
            limit = bus.read(servo_id, "velocity_limit")
            if self.v_nominal > limit:
                raise ConfigError(
                    f"rig.arm.joint_speed {self.rig.arm.joint_speed} rad/s needs a profile velocity "
                    f"of {self.v_nominal:.0f} units but {bus.label(servo_id)} has Velocity Limit "
                    f"{limit}: lower joint_speed"
                )
        state = self.read_state()
        self._check_start_pose(state)
        for servo_id, tick in zip(self.ids, state.ticks, strict=True):
            bus.write(servo_id, "goal_position", int(tick))  # enabling torque must not jump
        for servo_id in self.ids:
            bus.write(servo_id, "torque_enable", 1)
        self._torque = True

    def _diagnose_missing(self, servo_id: int, comm: int) -> None:
        bus, cfg = self.bus, self.config
        baud = cfg.baud_rate
        if comm == COMM_RX_CORRUPT:
            raise ServoConnectionError(
                f"{bus.label(servo_id)} on {bus.port_name} at {baud} baud: "
                f"{bus.ph.getTxRxResult(comm)} ({_COMM_HINTS[comm]})"
            )
        with bus.lock:
            try:
                found, result = bus.ph.broadcastPing(bus.port)
            except (OSError, termios.error) as exc:
                bus.port.is_using = False
                raise bus.lost(exc, "looking for servos (broadcast ping)") from exc
        if result == COMM_SUCCESS and found:
            listed = ", ".join(
                f"ID {i} ({xm430.model_name(m)})" for i, (m, _fw) in sorted(found.items())
            )
            raise ServoNotFoundError(
                f"{bus.label(servo_id)} did not answer on {bus.port_name} at {baud} baud; the bus "
                f"has {listed}. Set `ids` in the arm config, or give the servo ID {servo_id} "
                f"(Dynamixel Wizard, with only that servo connected)"
            )
        for other in dict.fromkeys((*_BAUD_SCAN_ORDER, *xm430.SDK_BAUD_RATES)):
            if other == baud:
                continue
            bus.set_baud(other)
            _model, result, _ = bus.ping(servo_id)
            if result == COMM_SUCCESS:
                bus.set_baud(baud)
                raise ServoNotFoundError(
                    f"{bus.label(servo_id)} answers on {bus.port_name} at {other} baud, not at the "
                    f"configured {baud}: set baud_rate = {other} in the arm config (or change the "
                    f"servo's Baud Rate register with Dynamixel Wizard)"
                )
        bus.set_baud(baud)
        raise ServoNotFoundError(
            f"no servo answered on {bus.port_name} ({bus.label(servo_id)}, at any baud rate the "
            f"SDK supports): check the 12 V supply, the cable to the adapter and `port`"
        )

    def _check_start_pose(self, state: ServoState) -> None:
        lo = np.asarray(self.rig.arm.theta_min) - START_LIMIT_MARGIN
        hi = np.asarray(self.rig.arm.theta_max) + START_LIMIT_MARGIN
        for j, (theta, tick) in enumerate(zip(state.angles, state.ticks, strict=True)):
            if not lo[j] <= theta <= hi[j]:
                raise StartPoseError(
                    f"{self.bus.label(self.ids[j])} stands at {math.degrees(theta):.1f}° (tick "
                    f"{tick}), outside the joint limits {math.degrees(lo[j] + START_LIMIT_MARGIN):.0f}"
                    f"..{math.degrees(hi[j] - START_LIMIT_MARGIN):.0f}°. Check zero_ticks and "
                    f"directions in the arm config, or turn the joint into range by hand (torque "
                    f"is off)"
                )

    # -- state -----------------------------------------------------------------------------------
    def read_state(self) -> ServoState:
        data = self.bus.sync_read(self.ids, xm430.STATUS_BLOCK_START, xm430.STATUS_BLOCK_SIZE)
        offset = xm430.STATUS_BLOCK_START

        def field_of(name: str) -> list[int]:
            r = reg(name)
            return [xm430.from_bytes(data[i][r.address - offset :], r) for i in self.ids]

        ticks = np.array(field_of("present_position"), dtype=np.int64)
        state = ServoState(
            ticks=ticks,
            angles=self.config.angles_from_ticks(ticks),
            moving=np.array(field_of("moving"), dtype=bool),
            current_ma=np.array(field_of("present_current"), dtype=float) * xm430.CURRENT_UNIT_MA,
        )
        self.last_state = state
        return state

    def angles(self) -> NDArray[np.float64]:
        return self.read_state().angles

    def set_torque(self, enabled: bool) -> None:
        """Torque off lets a person move the arm by hand; on holds the present position."""
        if enabled:
            state = self.read_state()
            for servo_id, tick in zip(self.ids, state.ticks, strict=True):
                self.bus.write(servo_id, "goal_position", int(tick))
        for servo_id in self.ids:
            self.bus.write(servo_id, "torque_enable", int(enabled))
        self._torque = enabled

    # -- move ------------------------------------------------------------------------------------
    def check_servo_limits(self, theta: ArrayLike) -> NDArray[np.int64]:
        """Goal ticks of θ, or JointLimitError when a servo's own position limits forbid them."""
        ticks = self.config.ticks_from_angles(theta)
        for j, (tick, (lo, hi)) in enumerate(zip(ticks, self.servo_limits, strict=True)):
            if not lo <= tick <= hi:
                raise JointLimitError(
                    f"joint command {np.degrees(np.asarray(theta, dtype=float)).round(2).tolist()}° "
                    f"puts {self.bus.label(self.ids[j])} at tick {tick}, outside its Min/Max "
                    f"Position Limit {lo}..{hi}; it was refused and not sent"
                )
        return ticks

    def _move(self, theta_end: NDArray[np.float64], on_frame: FrameCallback | None) -> None:
        goal = self.check_servo_limits(theta_end)
        if not self._torque:
            raise DynamixelError("the torque is off (set_torque(True) first); nothing was sent")
        try:
            self._run_move(goal, on_frame)
        except KeyboardInterrupt:
            self._emergency_stop(torque_off=True)
            raise
        except BaseException as exc:
            if not isinstance(exc, StallError | MoveTimeoutError):  # those stopped it already
                self._emergency_stop(torque_off=isinstance(exc, ServoConnectionError), exc=exc)
            raise

    def _run_move(self, goal: NDArray[np.int64], on_frame: FrameCallback | None) -> None:
        cfg, bus = self.config, self.bus
        start = self.read_state()
        delta = goal - start.ticks
        if not np.any(delta):
            return
        velocities, accels = profile_for(delta, self.v_nominal, cfg.profile_acceleration)
        bus.sync_write(
            xm430.PROFILE_BLOCK_START,
            xm430.PROFILE_BLOCK_SIZE,
            {
                i: xm430.to_bytes(a, 4) + xm430.to_bytes(v, 4)
                for i, v, a in zip(self.ids, velocities, accels, strict=True)
            },
            "setting the profile",
        )
        bus.sync_write(
            reg("goal_position").address,
            4,
            {i: xm430.to_bytes(int(g), 4) for i, g in zip(self.ids, goal, strict=True)},
            f"writing the goal {goal.tolist()}",
        )
        t0 = time.monotonic()
        j_big = int(np.argmax(np.abs(delta)))
        speed = xm430.velocity_units_to_rad_s(velocities[j_big]) / xm430.RAD_PER_TICK
        expected = abs(delta[j_big]) / speed
        if accels[j_big]:
            expected += (
                velocities[j_big] / max(accels[j_big], 1) * 60 / xm430.ACCELERATION_UNIT_RPM2
            )
        deadline = t0 + expected + cfg.move_timeout
        period = 1.0 / cfg.frame_rate
        history: list[tuple[float, NDArray[np.int64]]] = [(t0, start.ticks)]
        k = 1
        while True:
            now = time.monotonic()
            k = max(k, math.floor((now - t0) / period) + 1)  # skip instants a slow callback missed
            time.sleep(max(0.0, t0 + k * period - now))
            k += 1
            state = self.read_state()
            now = time.monotonic()
            arrived = np.abs(state.ticks - goal) <= cfg.position_tolerance
            if arrived.all() and not state.moving.any():
                break
            if on_frame is not None:
                on_frame(state.angles.copy())
            history.append((now, state.ticks))
            self._check_stall(history, state, arrived, goal)
            if now > deadline:
                self._halt()
                raise MoveTimeoutError(
                    f"the move to {np.degrees(self.config.angles_from_ticks(goal)).round(1).tolist()}° "
                    f"did not end within {expected:.2f} s + move_timeout {cfg.move_timeout} s (at "
                    f"{np.degrees(state.angles).round(1).tolist()}°); the arm was stopped there"
                )
        if on_frame is not None:
            on_frame(state.angles.copy())

    def _check_stall(
        self,
        history: list[tuple[float, NDArray[np.int64]]],
        state: ServoState,
        arrived: NDArray[np.bool_],
        goal: NDArray[np.int64],
    ) -> None:
        cfg = self.config
        now = history[-1][0]
        past = [ticks for t, ticks in history if now - t >= cfg.stall_time]
        if not past:
            return
        progress = np.abs(state.ticks - past[-1])
        for j in range(len(self.ids)):
            if arrived[j] or progress[j] >= cfg.stall_progress:
                continue
            high_current = abs(state.current_ma[j]) >= cfg.stall_current_ma
            if not (high_current or not state.moving[j]):
                continue
            self._halt()
            theta = np.degrees(state.angles[j])
            target = np.degrees(self.config.angles_from_ticks(goal)[j])
            why = (
                f"current {abs(state.current_ma[j]):.0f} mA ≥ stall_current_ma "
                f"{cfg.stall_current_ma:.0f}"
                if high_current
                else f"the servo stopped (current {abs(state.current_ma[j]):.0f} mA)"
            )
            raise StallError(
                f"{self.bus.label(self.ids[j])} stalled at {theta:.1f}° (tick {state.ticks[j]}) on "
                f"its way to {target:.1f}°: {progress[j]} ticks in {cfg.stall_time} s, {why}. The "
                f"arm was stopped where it is (goal := present position); clear the obstacle and "
                f"move again"
            )

    def _halt(self) -> None:
        """Stop where the arm is: goal := present position for every joint."""
        state = self.read_state()
        self.bus.sync_write(
            reg("goal_position").address,
            4,
            {i: xm430.to_bytes(int(t), 4) for i, t in zip(self.ids, state.ticks, strict=True)},
            "stopping the arm",
        )

    def _emergency_stop(self, torque_off: bool, exc: BaseException | None = None) -> None:
        with _sigint_deferred():
            if not torque_off:
                try:
                    self._halt()
                    return
                except DynamixelError as halt_exc:
                    if exc is not None:
                        exc.add_note(f"stopping the arm failed too: {halt_exc}; torque off instead")
            self.bus.port.is_using = False
            failures = self.bus.torque_off(self.ids)
            self._torque = False
            if failures and exc is not None:
                exc.add_note("torque off could not be confirmed: " + "; ".join(failures))

    # -- lifetime --------------------------------------------------------------------------------
    def close(self) -> None:
        """Torque off and close the port; safe to call twice, never raises (warns instead)."""
        self._torque = False
        self._finalizer()

    def __enter__(self) -> DynamixelArm:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
