"""Fixtures for the Dynamixel tests: the emulator subprocess and configs that point at it.

Kept out of conftest.py (shared by every area); `tests/test_dynamixel.py` imports them.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from toolstudio.rig.dynamixel import DynamixelConfig
from toolstudio.rig.twin.dxl_process import EmulatorProcess

# A driver process for the signal tests: it prints "moving" once the arm moves (or, idle, once it
# is connected) and then waits to be interrupted. argv: port, mode, watchdog_ms, then options:
# default=13,25 sets those signals to their default first (Python ignores SIGPIPE and SIGXFSZ; a
# CLI that pipes its output resets SIGPIPE); again=15:cleanup or again=15:closed sends itself
# that signal once the arm's clean-up has begun (the warning that a signal stopped the move) or
# after the arm closed: a second signal that comes quickly, at a known point.
DRIVER_SCRIPT = """
import logging, os, signal, sys, time
import numpy as np
from toolstudio.config import RigConfig
from toolstudio.rig.dynamixel import DynamixelArm, DynamixelConfig

port, mode, watchdog_ms = sys.argv[1], sys.argv[2], float(sys.argv[3])
options = dict(arg.split("=", 1) for arg in sys.argv[4:])
for number in filter(None, options.get("default", "").split(",")):
    signal.signal(int(number), signal.SIG_DFL)
again, _, stage = options.get("again", "").partition(":")


class Again(logging.Handler):
    def emit(self, record):
        if "during a move" in record.getMessage():
            os.kill(os.getpid(), int(again))


if stage == "cleanup":
    logging.getLogger("toolstudio.rig.dynamixel.arm").addHandler(Again())
cfg = DynamixelConfig(
    port=port, baud_rate=1_000_000, reply_timeout_ms=300.0, comm_retries=2, watchdog_ms=watchdog_ms
)
try:
    if mode == "move":
        with DynamixelArm(RigConfig(), cfg) as arm:
            arm.move(np.radians([40.0, -40.0]), lambda theta: print("moving", flush=True))
        print("move ended", flush=True)
    else:  # idle, no context manager: the finalizer must turn the torque off at exit
        arm = DynamixelArm(RigConfig(), cfg)
        print("moving", flush=True)
        time.sleep(60)
finally:
    if stage == "closed":
        os.kill(os.getpid(), int(again))
        time.sleep(0.2)
"""


@pytest.fixture
def emulator(tmp_path: Path) -> Iterator[Callable[..., EmulatorProcess]]:
    """`emulator(**options)` starts an emulator subprocess; all are stopped after the test."""
    started: list[EmulatorProcess] = []

    def start(**options: object) -> EmulatorProcess:
        options.setdefault("time_scale", 20.0)
        emu = EmulatorProcess(tmp_path / f"emu{len(started)}", **options)  # type: ignore[arg-type]
        started.append(emu)
        return emu.start()

    yield start
    for emu in started:
        emu.stop()


def config_for(emu: EmulatorProcess, **overrides: object) -> DynamixelConfig:
    """A driver config on the emulator's port; fast frames so moves end promptly in tests.

    The suite shares two cores with everything else: the emulator may wait that long for the CPU,
    so the reply timeout is generous (it only costs time when a reply is really missing), and so
    is the servos' watchdog (a test process the machine pauses must not look like a dead one).
    """
    base = DynamixelConfig(
        port=emu.port,
        baud_rate=emu.baud,
        frame_rate=200.0,
        reply_timeout_ms=300.0,
        comm_retries=2,
        watchdog_ms=1000.0,
    )
    return dataclasses.replace(base, **overrides)  # type: ignore[arg-type]
