"""The real arm: two Dynamixel XM430-W350-R servos on a protocol 2.0 bus (U2D2 or similar).

`DynamixelArm` implements `toolstudio.rig.base.Arm`, so collection, execution and the studio drive
it like the simulated arm; what it adds is what hardware needs: a connect that checks every servo
and refuses an arm standing outside its limits (a wrong `zero_ticks` would swing it), moves whose
joints start and arrive together at constant velocity (the paper's trajectory), frames read at
the instants a camera image is grabbed, and safety (goals refused, never clamped; torque off on
close, on stop signals and on stalls; the Bus Watchdog armed during a move). Each of these, with
its checks: docs/hardware.md.

The modules: `errors` (the exceptions), `config` (`DynamixelConfig`), `bus` (`DynamixelBus`, one
SDK transaction at a time, with named errors), `profile` (per-joint profile velocities), `arm`
(`DynamixelArm`), `signals` (stopping on signals). The names below are the public face.
"""

from toolstudio.rig.dynamixel.arm import DynamixelArm, ServoState
from toolstudio.rig.dynamixel.bus import DynamixelBus, WaitingPortHandler
from toolstudio.rig.dynamixel.config import DynamixelConfig
from toolstudio.rig.dynamixel.errors import (
    DynamixelError,
    MoveTimeoutError,
    ServoConnectionError,
    ServoHardwareError,
    ServoNotFoundError,
    ServoPacketError,
    StallError,
    StartPoseError,
    WatchdogError,
    WrongModelError,
)
from toolstudio.rig.dynamixel.profile import path_deviation, profile_for

__all__ = [
    "DynamixelArm",
    "DynamixelBus",
    "DynamixelConfig",
    "DynamixelError",
    "MoveTimeoutError",
    "ServoConnectionError",
    "ServoHardwareError",
    "ServoNotFoundError",
    "ServoPacketError",
    "ServoState",
    "StallError",
    "StartPoseError",
    "WaitingPortHandler",
    "WatchdogError",
    "WrongModelError",
    "path_deviation",
    "profile_for",
]
