"""`DynamixelArm`: the XM430 arm behind the `Arm` interface (connect, move, stop, close)."""

from __future__ import annotations

import logging
import math
import termios
import time
import weakref
from dataclasses import dataclass

import numpy as np
from dynamixel_sdk import COMM_RX_CORRUPT, COMM_SUCCESS
from numpy.typing import ArrayLike, NDArray

from toolstudio.config import ConfigError, RigConfig
from toolstudio.rig import xm430
from toolstudio.rig.base import Arm, FrameCallback, JointLimitError
from toolstudio.rig.dynamixel import signals
from toolstudio.rig.dynamixel.bus import COMM_HINTS, DynamixelBus, shutdown
from toolstudio.rig.dynamixel.config import DynamixelConfig
from toolstudio.rig.dynamixel.errors import (
    DynamixelError,
    MoveTimeoutError,
    ServoConnectionError,
    ServoHardwareError,
    ServoNotFoundError,
    StallError,
    StartPoseError,
    WatchdogError,
    WrongModelError,
)
from toolstudio.rig.dynamixel.profile import profile_for
from toolstudio.rig.dynamixel.signals import StopSignal, signals_deferred
from toolstudio.rig.xm430 import reg

log = logging.getLogger(__name__)

# How far outside the joint limits the arm may stand at connect (a hand-placed arm is not exact).
START_LIMIT_MARGIN = math.radians(2.0)
_BAUD_SCAN_ORDER = (57_600, 1_000_000, 115_200, 2_000_000, 3_000_000, 4_000_000)


@dataclass(frozen=True)
class ServoState:
    """One sync read of all joints: ticks, angles, Moving flags and currents."""

    ticks: NDArray[np.int64]
    angles: NDArray[np.float64]
    moving: NDArray[np.bool_]
    current_ma: NDArray[np.float64]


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
        self._watchdog_units = config.watchdog_units  # 0: off, or a servo's firmware lacks it
        self._watchdog_armed = False
        self._moving = False
        self._stop_signal: int | None = None  # a stop signal arrived during the move in progress
        self.bus = DynamixelBus(config)
        self._finalizer = weakref.finalize(self, shutdown, self.bus, self.ids)
        try:
            self._connect()
        except BaseException:
            self.close()
            raise
        signals.hold(self)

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
            self._clear_watchdog_at_connect(servo_id)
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

    def _clear_watchdog_at_connect(self, servo_id: int) -> None:
        """Disarm a watchdog a killed session left armed or tripped; note what the firmware has."""
        bus, units = self.bus, self.config.watchdog_units
        firmware = bus.read(servo_id, "firmware_version")
        if firmware < xm430.WATCHDOG_MIN_FIRMWARE:
            if units:
                log.warning(
                    "%s has firmware v%d, without the Bus Watchdog (v%d+): a move of a process that "
                    "is killed or freezes runs on to its goal. Update the firmware (Dynamixel "
                    "Wizard 2) to have the servos stop it themselves",
                    bus.label(servo_id),
                    firmware,
                    xm430.WATCHDOG_MIN_FIRMWARE,
                )
            self._watchdog_units = 0
            return
        value = bus.read(servo_id, "bus_watchdog")
        if value == xm430.WATCHDOG_ERROR:
            log.warning(
                "%s: its Bus Watchdog had stopped a move nobody supervised any more (a killed or "
                "frozen process); cleared",
                bus.label(servo_id),
            )
        if value:
            bus.write(servo_id, "bus_watchdog", 0)

    def _diagnose_missing(self, servo_id: int, comm: int) -> None:
        bus, cfg = self.bus, self.config
        baud = cfg.baud_rate
        if comm == COMM_RX_CORRUPT:
            raise ServoConnectionError(
                f"{bus.label(servo_id)} on {bus.port_name} at {baud} baud: "
                f"{bus.ph.getTxRxResult(comm)} ({COMM_HINTS[comm]})"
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
            self._disarm_watchdog(force=True)  # a tripped watchdog would refuse the goal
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
        ending = signals.terminating()
        if ending is not None:
            raise StopSignal(ending)  # the process is on its way out: nothing was sent
        if not self._torque:
            raise DynamixelError("the torque is off (set_torque(True) first); nothing was sent")
        self._moving = True
        try:
            self._run_move(goal, on_frame)
        except (KeyboardInterrupt, StopSignal) as exc:
            with signals_deferred():  # a second Ctrl-C waits until the watchdog is disarmed too
                log.warning("%s during a move: torque off", exc or "Ctrl-C")
                self._emergency_stop(torque_off=True)
                self._disarm_watchdog()
            raise
        except BaseException as exc:
            lost = isinstance(exc, ServoConnectionError)
            if not lost:
                self._disarm_watchdog()  # first: a tripped watchdog would refuse the halt
            if not isinstance(exc, StallError | MoveTimeoutError | WatchdogError):
                self._emergency_stop(torque_off=lost, exc=exc)  # those stopped it already
            raise
        else:
            self._disarm_watchdog()
        finally:
            self._moving = False
            self._stop_signal = None

    def request_stop(self, signum: int) -> None:
        """From the signal handler: the move in progress (any thread) stops at its next frame."""
        if self._moving:
            self._stop_signal = signum

    # -- the servos' Bus Watchdog ----------------------------------------------------------------
    def _arm_watchdog(self) -> None:
        """From here until disarmed, servos that hear nothing for watchdog_ms stop by themselves.

        Every frame's sync read feeds it, so it fires only when the driver stops supervising the
        move: the process was killed (SIGKILL), froze, or a frame callback took that long.
        """
        if not self._watchdog_units:
            return
        if self._watchdog_armed:  # an interrupted disarm: a tripped watchdog refuses re-arming
            self._disarm_watchdog()
        self._watchdog_armed = True
        for servo_id in self.ids:
            self.bus.write(servo_id, "bus_watchdog", self._watchdog_units)

    def _disarm_watchdog(self, force: bool = False) -> None:
        """Best effort (warns): an armed watchdog would stop the idle arm and refuse its goals."""
        if not (self._watchdog_armed or (force and self._watchdog_units)):
            return
        for servo_id in self.ids:
            try:
                self.bus.write(servo_id, "bus_watchdog", 0)
            except DynamixelError as exc:
                log.warning("could not disarm the Bus Watchdog: %s", exc)
        self._watchdog_armed = False  # not before: a Ctrl-C in between leaves it to re-arming

    def _check_watchdog(self, state: ServoState) -> None:
        """A joint that stopped because its watchdog fired: clear it, hold there, say why."""
        if not self._watchdog_armed:
            return
        tripped = [i for i in self.ids if self.bus.read(i, "bus_watchdog") == xm430.WATCHDOG_ERROR]
        if not tripped:
            return
        self._disarm_watchdog()
        self._halt()
        raise WatchdogError(
            f"{', '.join(self.bus.label(i) for i in tripped)} stopped by their Bus Watchdog at "
            f"{np.degrees(state.angles).round(1).tolist()}°: the driver did not talk to the servos "
            f"for watchdog_ms = {self.config.watchdog_ms:.0f} ms (a frame callback that slow, or "
            f"an overloaded machine). The arm holds there; make on_frame faster or raise "
            f"watchdog_ms in the arm config"
        )

    def _run_move(self, goal: NDArray[np.int64], on_frame: FrameCallback | None) -> None:
        cfg, bus = self.config, self.bus
        start = self.read_state()
        delta = goal - start.ticks
        if not np.any(delta):
            return
        velocities, accels = profile_for(delta, self.v_nominal, cfg.profile_acceleration)
        self._arm_watchdog()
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
            if self._stop_signal is not None:
                raise StopSignal(self._stop_signal)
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
            self._check_watchdog(state)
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
        with signals_deferred():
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
        signals.release(self)

    def __enter__(self) -> DynamixelArm:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
