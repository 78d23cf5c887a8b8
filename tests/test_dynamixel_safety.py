"""The arm under signals and when nobody supervises it: every signal that ends the process, the Bus
Watchdog.

The real dynamixel_sdk against the emulator; driver processes are real subprocesses that get real
signals (SIGKILL included).
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import dxl_fixtures
import numpy as np
import pytest
from dxl_fixtures import DRIVER_SCRIPT, config_for
from dynamixel_sdk import COMM_SUCCESS, PacketHandler

from toolstudio.config import ConfigError, RigConfig
from toolstudio.rig import xm430
from toolstudio.rig.dynamixel import (
    DynamixelArm,
    DynamixelConfig,
    WaitingPortHandler,
    WatchdogError,
    signals,
)
from toolstudio.rig.dynamixel.signals import StopSignal

emulator = dxl_fixtures.emulator
RIG = RigConfig()
REPO = Path(__file__).resolve().parents[1]
ERR_DATA_RANGE = 4
S = signal.Signals
# Requests to stop, and every other signal whose default action ends the process and that a Python
# handler can catch (the real-time ones are represented by the first and the last).
REQUESTS = [S.SIGINT, S.SIGTERM, S.SIGHUP]
FATAL = [
    S.SIGQUIT, S.SIGUSR1, S.SIGUSR2, S.SIGPIPE, S.SIGALRM, S.SIGSTKFLT, S.SIGXCPU, S.SIGXFSZ,
    S.SIGVTALRM, S.SIGPROF, S.SIGIO, S.SIGPWR, S.SIGRTMIN, S.SIGRTMAX,
]  # fmt: skip
PYTHON_IGNORES = (S.SIGPIPE, S.SIGXFSZ)  # at startup; the driver sets them to their default


def tick(deg: float) -> int:
    return xm430.CENTRE_TICK + round(math.radians(deg) / xm430.RAD_PER_TICK)


def servos(emu) -> dict:
    return emu.status()["servos"]


def torques(emu) -> list[int]:
    return [s["torque"] for s in servos(emu).values()]


def settled(emu, timeout: float = 5.0) -> dict:
    deadline = time.monotonic() + timeout
    while True:
        status = servos(emu)
        if not any(s["moving"] for s in status.values()) or time.monotonic() > deadline:
            return status
        time.sleep(0.02)


def _default_signals() -> None:
    for sig in REQUESTS + FATAL:
        signal.signal(sig, signal.SIG_DFL)


def start_driver(
    emu, tmp_path: Path, mode: str, watchdog_ms: float = 500.0, *options: str
) -> subprocess.Popen:
    """A driver process holding the arm; returns once it moves (or, idle, is connected).

    `options`: see `DRIVER_SCRIPT` (default=..., again=...).
    """
    script = tmp_path / "driver.py"
    script.write_text(DRIVER_SCRIPT)
    proc = subprocess.Popen(
        [sys.executable, str(script), emu.port, mode, str(watchdog_ms), *options],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONPATH": str(REPO)},
        # a driver started from a terminal: under `nohup pytest` it would inherit SIGHUP
        # ignored, as a background job SIGINT and SIGQUIT, and an ignored signal stays ignored
        # by design (tested below): every signal the tests send starts at its default
        preexec_fn=_default_signals,
    )
    assert proc.stdout is not None
    line = proc.stdout.readline()
    if line.strip() != "moving":
        proc.kill()
        pytest.fail(f"the driver did not start: {proc.communicate(timeout=10)[1]}")
    return proc


# -- signals -------------------------------------------------------------------------------------


@pytest.mark.parametrize("mode", ["move", "idle"])
@pytest.mark.parametrize("sig", REQUESTS + FATAL, ids=lambda sig: sig.name)
def test_a_stop_signal_turns_the_torque_off_and_stops_the_move(emulator, tmp_path, sig, mode):
    """SIGQUIT (Ctrl-\\), SIGUSR1, SIGALRM, ... as much as SIGTERM: by default they would end the
    process with the torque on and the move running on to its goal."""
    emu = emulator(time_scale=1.0)
    options = [f"default={int(sig)}"] if sig in PYTHON_IGNORES else []
    proc = start_driver(emu, tmp_path, mode, 500.0, *options)
    try:
        assert torques(emu) == [1, 1]
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=20)
    finally:
        proc.kill()
    if sig == signal.SIGINT:
        assert proc.returncode != 0 and "KeyboardInterrupt" in err
    else:
        assert proc.returncode == 128 + sig, err  # the shell's code for the signal, after cleanup
    assert "move ended" not in out
    assert torques(emu) == [0, 0]
    if mode == "move":
        status = settled(emu)
        assert status["1"]["position"] < tick(40.0)  # stopped mid-way, not finished


@pytest.mark.parametrize(
    ("first", "second", "stage"),
    [
        (S.SIGTERM, S.SIGTERM, "cleanup"),
        (S.SIGTERM, S.SIGTERM, "closed"),
        (S.SIGTERM, S.SIGQUIT, "closed"),
        (S.SIGINT, S.SIGINT, "cleanup"),
    ],
    ids=lambda v: getattr(v, "name", v),
)
def test_a_second_signal_keeps_the_first_ones_exit_and_the_clean_up(
    emulator, tmp_path, first, second, stage
):
    """A second signal once the clean-up began (`kill` twice, a service manager's retry, Ctrl-C
    twice): the watchdog must still be disarmed and the exit be the first signal's; after the arm
    closed, the second must not end the process with its own disposition either (-15, a core)."""
    emu = emulator(time_scale=1.0)
    proc = start_driver(emu, tmp_path, "move", 500.0, f"again={int(second)}:{stage}")
    try:
        proc.send_signal(first)
        _out, err = proc.communicate(timeout=20)
    finally:
        proc.kill()
    if first == signal.SIGINT:  # Ctrl-C is a KeyboardInterrupt, the second one after the clean-up
        assert proc.returncode == -signal.SIGINT and "KeyboardInterrupt" in err, err
    else:
        assert proc.returncode == 128 + first, err
    status = settled(emu)
    assert [s["torque"] for s in status.values()] == [0, 0]
    assert [s["watchdog"] for s in status.values()] == [0, 0]  # disarmed, as after every move
    assert status["1"]["position"] < tick(40.0)


def test_sigkill_mid_move_is_stopped_by_the_servos_watchdog(emulator, tmp_path):
    emu = emulator(time_scale=1.0)
    proc = start_driver(emu, tmp_path, "move", watchdog_ms=100.0)
    proc.kill()  # no handler, no finalizer: only the servos themselves can stop the move
    proc.communicate(timeout=10)
    status = settled(emu)
    for servo in status.values():
        assert servo["watchdog"] == -1 and servo["torque"] == 1 and not servo["moving"]
    assert tick(0.0) < status["1"]["position"] < tick(40.0)  # held there, short of the goal
    log = emu.log()
    fired = {e["id"]: e for e in log if e.get("event") == "watchdog"}
    last_heard = max(e["ts"] for e in log if "inst" in e and "event" not in e)
    for servo_id, event in fired.items():
        # It fired exactly one watchdog period (100 ms, time scale 1) after the last packet...
        assert event["ts"] - last_heard == pytest.approx(0.1, abs=1e-6)
        assert status[str(servo_id)]["position"] == event["tick"]  # ...and moved no more
    assert sorted(fired) == [1, 2]


def test_without_the_watchdog_a_killed_move_runs_to_its_goal(emulator, tmp_path):
    emu = emulator(time_scale=4.0)
    proc = start_driver(emu, tmp_path, "move", watchdog_ms=0.0)
    proc.kill()
    proc.communicate(timeout=10)
    status = settled(emu)
    assert abs(status["1"]["position"] - tick(40.0)) <= 1  # what the watchdog exists to prevent
    assert status["1"]["watchdog"] == 0


@pytest.fixture
def signal_state():
    """This process's dispositions and the handler's state, back as they were after the test.

    A stop signal that ends the process leaves the stop signals ignored to the very end: the
    tests after this one must get the pytest process back.
    """
    state = signals._state
    saved = {sig: signal.getsignal(sig) for sig in signals.STOP_SIGNALS}
    previous, terminating = dict(state.previous), state.terminating
    yield
    for sig, handler in saved.items():
        if handler is not None:
            signal.signal(sig, handler)
    state.previous, state.terminating = previous, terminating


def test_the_stop_signals_are_those_whose_default_ends_the_process():
    """The rule, checked against the platform's list: a new signal is in the set or excluded."""
    cannot_be_caught = {S.SIGKILL, S.SIGSTOP}
    pause_the_process = {S.SIGTSTP, S.SIGTTIN, S.SIGTTOU}  # the watchdog stops the move
    ignored_by_default = {S.SIGCHLD, S.SIGURG, S.SIGWINCH, S.SIGCONT}
    faults = {S.SIGSEGV, S.SIGBUS, S.SIGILL, S.SIGFPE, S.SIGSYS, S.SIGTRAP, S.SIGABRT}
    excluded = cannot_be_caught | pause_the_process | ignored_by_default | faults
    assert set(signals.STOP_SIGNALS) == set(signal.valid_signals()) - excluded
    assert set(REQUESTS + FATAL) <= set(signals.STOP_SIGNALS)
    assert len(signals.STOP_SIGNALS) == len(set(signals.STOP_SIGNALS))


def test_a_stop_signal_stops_a_move_on_another_thread(emulator, signal_state):
    """As in the studio: the main thread holds the rig, a worker moves it, SIGTERM arrives."""
    emu = emulator(time_scale=1.0)
    arm = DynamixelArm(RIG, config_for(emu, frame_rate=50.0))
    moving, outcome = threading.Event(), []

    def work() -> None:
        try:
            arm.move(np.radians([40.0, -40.0]), lambda theta: moving.set())
        except BaseException as exc:
            outcome.append(exc)

    worker = threading.Thread(target=work)
    worker.start()
    try:
        assert moving.wait(10)
        with pytest.raises(StopSignal) as stopped:
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5)  # the handler raises in this (the main) thread
        assert stopped.value.code == 128 + signal.SIGTERM
        # on the way out with 143: a second one is ignored, to the end of the process
        assert signal.getsignal(signal.SIGTERM) is signal.SIG_IGN
        worker.join(10)
        assert len(outcome) == 1 and isinstance(outcome[0], StopSignal)
        assert torques(emu) == [0, 0]
        assert settled(emu)["1"]["position"] < tick(40.0)
        with pytest.raises(StopSignal):  # the process is on its way out: no new moves
            arm.move(np.radians([0.0, 0.0]))
    finally:
        arm.close()
        worker.join(10)


def test_handlers_chain_to_the_previous_ones_and_come_back_on_close(emulator, signal_state):
    emu = emulator()
    calls: list[int] = []
    signal.signal(signal.SIGTERM, lambda s, f: calls.append(s))
    signal.signal(signal.SIGHUP, signal.SIG_IGN)  # as under nohup
    signal.signal(signal.SIGUSR1, lambda s, f: None)  # an application's own (not a request)
    signal.signal(signal.SIGUSR2, signal.SIG_DFL)
    app_handler, app_usr1 = signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGUSR1)
    assert signal.getsignal(signal.SIGPIPE) is signal.SIG_IGN  # Python's
    with DynamixelArm(RIG, config_for(emu)) as arm:
        assert signal.getsignal(signal.SIGTERM) is not app_handler  # ours, in front
        assert signal.getsignal(signal.SIGHUP) is signal.SIG_IGN  # ignored stays ignored
        assert signal.getsignal(signal.SIGPIPE) is signal.SIG_IGN
        assert signal.getsignal(signal.SIGUSR1) is app_usr1  # it means what the app says
        assert signal.getsignal(signal.SIGUSR2) is signal.getsignal(signal.SIGTERM)  # ours
        assert signals.install()  # idempotent: ours is not wrapped around ours
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.05)
        assert calls == [signal.SIGTERM]  # the application's handler ran, and decided
        assert torques(emu) == [1, 1]  # idle arm: torque stays (the app did not exit)
        arm.move(np.radians([5.0, 0.0]))  # and the arm is still usable
    assert signal.getsignal(signal.SIGTERM) is app_handler  # restored on close
    assert signal.getsignal(signal.SIGUSR2) is signal.SIG_DFL
    assert torques(emu) == [0, 0]


# -- the Bus Watchdog --------------------------------------------------------------------------


def test_emulator_bus_watchdog_follows_the_e_manual(emulator):
    emu = emulator(time_scale=1.0)
    port, ph = WaitingPortHandler(emu.port), PacketHandler(2.0)
    port.extra_timeout_ms = 300.0  # a loaded machine may keep the emulator from answering in 34 ms
    assert port.openPort() and port.setBaudRate(1_000_000)
    try:
        # Armed with the torque off it never fires: it supervises only a servo that can move.
        assert ph.write1ByteTxRx(port, 1, 98, 5) == (COMM_SUCCESS, 0)  # 100 ms
        time.sleep(0.3)
        assert ph.read1ByteTxRx(port, 1, 98)[0] == 5
        assert ph.write1ByteTxRx(port, 1, 64, 1) == (COMM_SUCCESS, 0)
        assert ph.write4ByteTxRx(port, 1, 112, 2)[1] == 0  # slow: 552 ticks take 3 s
        assert ph.write4ByteTxRx(port, 1, 116, 2600) == (COMM_SUCCESS, 0)
        time.sleep(0.5)  # silence: it fires 100 ms after the last packet
        assert xm430.to_signed(ph.read1ByteTxRx(port, 1, 98)[0], 1) == -1
        stopped = ph.read4ByteTxRx(port, 1, 132)[0]
        assert 2048 < stopped < 2600
        assert ph.read1ByteTxRx(port, 1, 122)[0] == 0  # not moving, holding
        assert ph.read1ByteTxRx(port, 1, 64)[0] == 1
        # Goals are read-only now (range error), re-arming without clearing too.
        assert ph.write4ByteTxRx(port, 1, 116, 2700) == (COMM_SUCCESS, ERR_DATA_RANGE)
        assert ph.write1ByteTxRx(port, 1, 98, 5) == (COMM_SUCCESS, ERR_DATA_RANGE)
        assert ph.read4ByteTxRx(port, 1, 132)[0] == stopped
        # Writing 0 clears the error; goals work again. Values above 127 are out of range.
        assert ph.write1ByteTxRx(port, 1, 98, 0) == (COMM_SUCCESS, 0)
        assert ph.write1ByteTxRx(port, 1, 98, 128) == (COMM_SUCCESS, ERR_DATA_RANGE)
        assert ph.write4ByteTxRx(port, 1, 116, 2100) == (COMM_SUCCESS, 0)
        # Servo 2, never armed, is untouched.
        assert ph.read1ByteTxRx(port, 2, 98)[0] == 0
    finally:
        port.closePort()
    fired = [e for e in emu.log() if e.get("event") == "watchdog"]
    assert [(e["id"], e["tick"]) for e in fired] == [(1, stopped)]


def test_moves_arm_the_watchdog_and_disarm_it_after(emulator):
    emu = emulator()
    with DynamixelArm(RIG, config_for(emu, watchdog_ms=200.0)) as arm:
        arm.move(np.radians([10.0, 5.0]))
        time.sleep(0.5)  # idle longer than the watchdog: disarmed, so nothing fires
        arm.move(np.radians([0.0, 0.0]))
        np.testing.assert_allclose(arm.angles(), 0.0, atol=0.002)
    writes = [
        (e["inst"], regs)
        for e in emu.instructions()
        for regs in e.get("writes", {}).values()
        if "bus_watchdog" in regs or "goal_position" in regs
    ]
    watchdog = [regs["bus_watchdog"] for _inst, regs in writes if "bus_watchdog" in regs]
    assert watchdog == [10, 10, 0, 0, 10, 10, 0, 0]  # 200 ms = 10 units, armed per move
    first_goal = next(i for i, (inst, _r) in enumerate(writes) if inst == "SYNC_WRITE")
    assert [r.get("bus_watchdog") for _i, r in writes[:first_goal]][-2:] == [10, 10]  # armed first
    assert not [e for e in emu.log() if e.get("event") == "watchdog"]


def test_a_move_left_unsupervised_by_a_slow_callback_is_stopped_and_named(emulator):
    emu = emulator(time_scale=1.0)
    with DynamixelArm(RIG, config_for(emu, watchdog_ms=100.0, stall_time=0.2)) as arm:
        frames: list[int] = []

        def slow_first_frame(theta) -> None:
            frames.append(1)
            if len(frames) == 1:
                time.sleep(0.4)

        with pytest.raises(WatchdogError, match=r"Bus Watchdog.*watchdog_ms = 100 ms"):
            arm.move(np.radians([30.0, 0.0]), slow_first_frame)
        status = settled(emu)
        assert status["1"]["position"] < tick(30.0) and status["1"]["watchdog"] == 0
        assert torques(emu) == [1, 1]  # it holds where the servos stopped
        arm.move(np.radians([0.0, 0.0]))  # cleared: the arm moves again
        np.testing.assert_allclose(arm.angles(), 0.0, atol=0.002)


def test_connect_clears_a_tripped_watchdog_and_skips_it_on_old_firmware(emulator, caplog):
    emu = emulator(set_registers=["1:bus_watchdog=-1"])
    with DynamixelArm(RIG, config_for(emu)) as arm:
        assert servos(emu)["1"]["watchdog"] == 0
        assert "stopped a move nobody supervised" in caplog.text
        arm.move(np.radians([5.0, 5.0]))
    old = emulator(set_registers=["2:firmware_version=37"])
    with DynamixelArm(RIG, config_for(old)) as arm:
        assert "firmware v37, without the Bus Watchdog" in caplog.text
        arm.move(np.radians([5.0, 5.0]))
    assert not any(
        "bus_watchdog" in r for e in old.instructions() for r in e.get("writes", {}).values()
    )


def test_watchdog_config_is_checked():
    with pytest.raises(ConfigError, match="watchdog_ms 5000"):
        DynamixelConfig(watchdog_ms=5000.0)
    with pytest.raises(ConfigError, match="two frame periods"):
        DynamixelConfig(watchdog_ms=40.0, frame_rate=30.0)
    assert DynamixelConfig(watchdog_ms=0.0).watchdog_units == 0
    assert DynamixelConfig().watchdog_units == 25
