"""The XM430 arm driver, with the real dynamixel_sdk talking to the emulator on a pty."""

from __future__ import annotations

import gc
import math
import time
from pathlib import Path

import dxl_fixtures
import numpy as np
import pytest
from dxl_fixtures import config_for
from dynamixel_sdk import COMM_SUCCESS, GroupSyncRead, PacketHandler

from toolstudio.config import ConfigError, RigConfig
from toolstudio.rig import xm430
from toolstudio.rig.base import JointLimitError
from toolstudio.rig.dynamixel import (
    DynamixelArm,
    DynamixelConfig,
    MoveTimeoutError,
    ServoConnectionError,
    ServoHardwareError,
    ServoNotFoundError,
    ServoPacketError,
    StallError,
    StartPoseError,
    WaitingPortHandler,
    WrongModelError,
    path_deviation,
    profile_for,
)
from toolstudio.rig.twin.dxl_protocol import PacketParser, crc16, encode_instruction, encode_status

emulator = dxl_fixtures.emulator  # the fixture: `emulator(**options)` starts an emulator
RIG = RigConfig()
REPO = Path(__file__).resolve().parents[1]


def tick(deg: float) -> int:
    return xm430.CENTRE_TICK + round(math.radians(deg) / xm430.RAD_PER_TICK)


def torques(emu) -> list[int]:
    return [s["torque"] for s in emu.status()["servos"].values()]


def settled(emu, arm, timeout: float = 5.0) -> dict:
    """The emulator's servos once none moves any more (a halted servo backs up a few ticks).

    A sync write has no reply: one read through the arm first makes sure the emulator has taken
    every earlier packet (it updates its status file before it reads the next one).
    """
    arm.angles()
    deadline = time.monotonic() + timeout
    while True:
        servos = emu.status()["servos"]
        if not any(s["moving"] for s in servos.values()) or time.monotonic() > deadline:
            return servos
        time.sleep(0.01)


# -- the emulator's codec against the SDK's own ---------------------------------------------------


def test_codec_matches_the_sdk_crc_and_byte_stuffing():
    ph = PacketHandler(2.0)
    rng = np.random.default_rng(0)
    for _ in range(50):
        data = rng.integers(0, 256, rng.integers(1, 40)).tolist()
        assert crc16(data) == ph.updateCRC(0, data, len(data))
    # A status packet whose data contain FF FF FD must arrive unstuffed and CRC-valid in the SDK.
    params = bytes([0xFF, 0xFF, 0xFD, 0x00, 0x12])
    raw = list(encode_status(7, 0, params))
    assert bytes(raw).count(b"\xff\xff\xfd\xfd") == 1
    assert crc16(raw[:-2]) == raw[-2] | raw[-1] << 8
    unstuffed = ph.removeStuffing(raw)
    assert bytes(unstuffed[9 : 9 + len(params)]) == params
    # Instruction packets: split anywhere, garbage in between, still parsed.
    packets = encode_instruction(1, 0x03, bytes([116, 0, 0xFF, 0xFF, 0xFD, 0x00]))
    stream = b"\x00\x13" + packets + b"\xff" + encode_instruction(2, 0x01)
    parser, got = PacketParser(), []
    for k in range(0, len(stream), 3):
        got += list(parser.feed(stream[k : k + 3]))
    assert [(p.servo_id, p.instruction, p.crc_ok) for p in got] == [(1, 3, True), (2, 1, True)]
    assert got[0].params == bytes([116, 0, 0xFF, 0xFF, 0xFD, 0x00])


def test_emulator_enforces_the_control_table_rules(emulator):
    emu = emulator(time_scale=5.0, set_registers=["1:max_position_limit=3000"])
    port, ph = WaitingPortHandler(emu.port), PacketHandler(2.0)
    port.extra_timeout_ms = 300.0  # a loaded machine may keep the emulator from answering in 34 ms
    assert port.openPort() and port.setBaudRate(1_000_000)
    try:
        assert ph.ping(port, 1)[:2] == (1020, COMM_SUCCESS)
        assert ph.write1ByteTxRx(port, 1, 64, 1) == (COMM_SUCCESS, 0)
        # EEPROM with torque on: access error, unchanged.
        assert ph.write1ByteTxRx(port, 1, 11, 1) == (COMM_SUCCESS, 7)
        assert ph.read1ByteTxRx(port, 1, 11)[0] == 3
        # Read-only register: access error.
        assert ph.write2ByteTxRx(port, 1, 0, 5)[1] == 7
        # Goal beyond the Max Position Limit: data limit error, not applied.
        assert ph.write4ByteTxRx(port, 1, 116, 3500) == (COMM_SUCCESS, 6)
        assert ph.read4ByteTxRx(port, 1, 116)[0] == 2048
        # A goal inside moves the present position at the profile velocity, with Moving = 1.
        assert ph.write4ByteTxRx(port, 1, 112, 2) == (COMM_SUCCESS, 0)  # slow: 3 s for 552 ticks
        assert ph.write4ByteTxRx(port, 1, 116, 2600) == (COMM_SUCCESS, 0)
        time.sleep(0.05)
        assert ph.read1ByteTxRx(port, 1, 122)[0] == 1
        mid = ph.read4ByteTxRx(port, 1, 132)[0]
        assert 2048 < mid < 2600
        assert ph.write4ByteTxRx(port, 1, 112, 0) == (COMM_SUCCESS, 0)  # 0 = Velocity Limit
        # SYNC_READ answers one status packet per ID, in order.
        group = GroupSyncRead(port, ph, 132, 4)
        group.addParam(2)
        group.addParam(1)
        deadline = time.monotonic() + 5
        while ph.read1ByteTxRx(port, 1, 122)[0] and time.monotonic() < deadline:
            time.sleep(0.01)
        assert group.txRxPacket() == COMM_SUCCESS
        assert (group.getData(1, 132, 4), group.getData(2, 132, 4)) == (2600, 2048)
        assert emu.instructions("SYNC_READ")[-1]["ids"] == [2, 1]
        # Negative positions come back in two's complement (homing offset with torque off).
        assert ph.write1ByteTxRx(port, 2, 64, 0)[1] == 0
        assert ph.write4ByteTxRx(port, 2, 20, -5 & 0xFFFFFFFF)[1] == 0
        assert xm430.to_signed(ph.read4ByteTxRx(port, 2, 20)[0], 4) == -5
        # A new ID (EEPROM, torque off) answers from then on, the old one no more.
        assert ph.write1ByteTxRx(port, 2, 7, 5) == (COMM_SUCCESS, 0)
        assert ph.ping(port, 5)[:2] == (1020, COMM_SUCCESS)
        assert ph.ping(port, 2)[1] != COMM_SUCCESS
        # REBOOT answers and resets the RAM (torque off).
        assert ph.reboot(port, 1) == (COMM_SUCCESS, 0)
        assert ph.read1ByteTxRx(port, 1, 64)[0] == 0
    finally:
        port.closePort()
    arrived = [e for e in emu.log() if e.get("event") == "arrived"]
    assert [(e["id"], e["tick"]) for e in arrived] == [(1, 2600)]


# -- connect -------------------------------------------------------------------------------------


def test_connect_sets_position_mode_with_torque_off_then_torque_on(emulator):
    emu = emulator(set_registers=["2:operating_mode=1"])
    with DynamixelArm(RIG, config_for(emu)) as arm:
        np.testing.assert_allclose(arm.angles(), 0.0, atol=1e-9)
        assert torques(emu) == [1, 1]
        assert emu.status()["servos"]["2"]["operating_mode"] == xm430.POSITION_MODE
    pings = [e["id"] for e in emu.instructions("PING")]
    assert pings == [1, 2]
    writes = [(e["id"], e["writes"][str(e["id"])], e["errors"]) for e in emu.instructions("WRITE")]
    mode_write = next(k for k, (i, w, _) in enumerate(writes) if i == 2 and "operating_mode" in w)
    torque_off = next(
        k for k, (i, w, _) in enumerate(writes) if i == 2 and w == {"torque_enable": 0}
    )
    assert torque_off < mode_write
    assert all(err == {str(i): 0} for i, _, err in writes[: mode_write + 1])
    assert torques(emu) == [0, 0]


def test_wrong_model_is_refused_and_nothing_moves(emulator):
    emu = emulator(set_registers=["2:model_number=1060"])
    with pytest.raises(WrongModelError, match=r"ID 2.*1060.*XL430-W250.*1020"):
        DynamixelArm(RIG, config_for(emu))
    assert emu.goal_writes() == []
    assert torques(emu) == [0, 0]


def test_missing_id_lists_the_ids_on_the_bus(emulator):
    emu = emulator(servos=(1, 3))
    with pytest.raises(ServoNotFoundError, match=r"joint 2 \(ID 2\).*ID 1 .*ID 3 "):
        DynamixelArm(RIG, config_for(emu))


def test_wrong_baud_rate_is_diagnosed_without_hanging(emulator):
    emu = emulator(baud=57_600)
    t0 = time.monotonic()
    with pytest.raises(ServoNotFoundError, match=r"at 57600 baud, not at the configured 1000000"):
        DynamixelArm(RIG, config_for(emu, baud_rate=1_000_000))
    assert time.monotonic() - t0 < 30  # bounded: no endless retrying
    log = emu.log()
    assert any(e.get("event") == "baud_mismatch" for e in log)
    received = emu.instructions()
    assert received and all(e["inst"] == "PING" for e in received)  # only the 57600 probe got in


def test_silent_bus_is_reported_after_trying_every_baud_rate(emulator):
    emu = emulator(servos=())
    t0 = time.monotonic()
    with pytest.raises(ServoNotFoundError, match=r"no servo answered.*at any baud rate.*12 V"):
        DynamixelArm(RIG, config_for(emu, reply_timeout_ms=0.0, comm_retries=0))
    assert time.monotonic() - t0 < 30
    pings = emu.instructions("PING")
    assert [e["id"] for e in pings] == [1, 254]  # the only packets sent at the servos' rate
    tried = {e["inst"] for e in emu.log() if e.get("event") == "baud_mismatch"}
    assert tried == {"PING"}


def test_missing_port_is_a_connection_error_naming_the_port():
    cfg = DynamixelConfig(port="/dev/ttyDOESNOTEXIST0")
    with pytest.raises(ConnectionError, match=r"/dev/ttyDOESNOTEXIST0.*Plug in"):
        DynamixelArm(RIG, cfg)


def test_latched_hardware_error_refuses_or_reboots(emulator):
    emu = emulator(set_registers=["1:hardware_error_status=32"])
    with pytest.raises(ServoHardwareError, match=r"joint 1 \(ID 1\).*overload"):
        DynamixelArm(RIG, config_for(emu))
    assert torques(emu) == [0, 0]
    with DynamixelArm(RIG, config_for(emu, reboot_on_error=True)) as arm:
        assert torques(emu) == [1, 1]
        arm.move(np.radians([5.0, 0.0]))
    assert [e["id"] for e in emu.instructions("REBOOT")] == [1]


def test_arm_outside_the_limits_at_start_is_refused(emulator):
    emu = emulator(set_registers=[f"1:present_position={tick(80)}"])
    with pytest.raises(StartPoseError, match=r"joint 1 .*80\.0°.*zero_ticks"):
        DynamixelArm(RIG, config_for(emu))
    assert emu.goal_writes() == [] and torques(emu) == [0, 0]
    # The same servo with the zero where it stands is fine.
    with DynamixelArm(RIG, config_for(emu, zero_ticks=(tick(80), 2048))) as arm:
        np.testing.assert_allclose(arm.angles(), 0.0, atol=1e-9)


@pytest.mark.parametrize(("deg", "refused"), [(46.5, False), (48.0, True), (-48.0, True)])
def test_the_start_margin_is_two_degrees_past_the_limits(emulator, deg: float, refused: bool):
    """A hand-placed arm may stand 2° past its ±45° limits at connect, and no further."""
    emu = emulator(set_registers=[f"1:present_position={tick(deg)}"])
    if refused:
        with pytest.raises(StartPoseError, match=r"joint 1 "):
            DynamixelArm(RIG, config_for(emu))
        assert emu.goal_writes() == [] and torques(emu) == [0, 0]
    else:
        with DynamixelArm(RIG, config_for(emu)) as arm:
            assert arm.angles()[0] == pytest.approx(math.radians(deg), abs=math.radians(0.1))


# -- moving --------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("goal_deg", "directions"),
    [
        ((40.0, -15.0), (1, 1)),
        ((-45.0, 45.0), (-1, 1)),
        ((0.0, 30.0), (1, -1)),
        ((3.0, -44.0), (1, 1)),
    ],
)
def test_move_arrives_together_on_the_straight_joint_path(emulator, goal_deg, directions):
    emu = emulator()
    cfg = config_for(emu, directions=directions)
    frames: list[np.ndarray] = []
    with DynamixelArm(RIG, cfg) as arm:
        start = arm.angles()
        goal = np.radians(goal_deg)
        arm.move(goal, frames.append)
        final = arm.angles()
    tol = cfg.position_tolerance * xm430.RAD_PER_TICK
    np.testing.assert_allclose(final, goal, atol=tol)
    assert len(frames) >= 3
    np.testing.assert_allclose(frames[-1], final)
    # Every frame lies on the straight line start → goal in joint space (constant velocity ratio).
    direction = (goal - start) / np.linalg.norm(goal - start)
    for theta in frames:
        off_line = (theta - start) - direction * np.dot(theta - start, direction)
        assert np.linalg.norm(off_line) < math.radians(1.0)
    # Both servos got their goal in one packet (same instant) and arrived at nearly the same time.
    log = emu.log()
    goals = [e for e in log if e.get("event") == "goal" and e["from"] != e["to"]]
    assert len({e["ts"] for e in goals}) == 1
    arrivals = {e["id"]: e["ts"] for e in log if e.get("event") == "arrived"}
    moving = [i for i, d in zip((1, 2), np.subtract(goal, start), strict=True) if abs(d) > 1e-6]
    assert sorted(arrivals) == moving
    duration = max(arrivals.values()) - goals[0]["ts"]
    if np.all(np.abs(np.subtract(goal, start)) >= math.radians(10.0)):
        assert max(arrivals.values()) - min(arrivals.values()) <= 0.03 * duration
    # The velocity of the larger joint is the rig's joint speed.
    profile = next(e for e in emu.instructions("SYNC_WRITE") if e["addr"] == 108)
    velocities = [profile["writes"][str(i)]["profile_velocity"] for i in (1, 2)]
    nominal = xm430.rad_s_to_velocity_units(RIG.arm.joint_speed)
    assert 0.8 * nominal - 1 <= max(velocities) <= nominal + 1


def test_profile_velocities_keep_the_joints_on_the_straight_path():
    rng = np.random.default_rng(1)
    nominal = xm430.rad_s_to_velocity_units(RIG.arm.joint_speed)
    deviations = []
    for _ in range(300):
        delta = rng.integers(-1024, 1024, 2)
        if not delta.any():
            continue
        vs, accels = profile_for(delta, nominal, 0)
        assert min(vs) >= 1 and accels == [0, 0]
        assert max(vs) >= 0.8 * nominal - 1
        deviation = path_deviation(delta, vs)
        # never worse than rounding the larger joint's nominal velocity's ratio allows
        assert deviation <= 0.5 * np.abs(delta).max() / round(nominal) + 1e-9
        deviations.append(deviation)
    assert np.mean(deviations) < 4.0  # ticks (0.35°): the search finds good integer pairs
    vs, accels = profile_for([600, 300], nominal, 10)
    assert vs == [20, 10] and accels == [10, 5]  # the same ramp time for both joints


def test_a_goal_at_a_servos_own_limit_is_allowed_one_tick_past_it_refused(emulator):
    min1, max2 = tick(-30.0), tick(30.0)
    limits = [f"1:min_position_limit={min1}", f"2:max_position_limit={max2}"]
    emu = emulator(set_registers=limits)
    mid = tick(0.0)
    with DynamixelArm(RIG, config_for(emu)) as arm:
        for at, past in (([min1, mid], [min1 - 1, mid]), ([mid, max2], [mid, max2 + 1])):
            assert list(arm.check_servo_limits(arm.config.angles_from_ticks(np.array(at)))) == at
            with pytest.raises(JointLimitError, match="outside its Min/Max Position Limit"):
                arm.check_servo_limits(arm.config.angles_from_ticks(np.array(past)))


def test_out_of_limit_goals_never_reach_the_bus(emulator):
    """Fuzz: random commands, some outside the rig's ±45° or servo 2's own tighter limit."""
    max2 = tick(30.0)
    emu = emulator(time_scale=400.0, set_registers=[f"2:max_position_limit={max2}"])
    rng = np.random.default_rng(7)
    lo, hi = np.asarray(RIG.arm.theta_min), np.asarray(RIG.arm.theta_max)
    accepted = refused = 0
    with DynamixelArm(RIG, config_for(emu, frame_rate=500.0)) as arm:
        for k in range(300):
            theta = rng.uniform(-1.6, 1.6, 2)
            if k % 50 == 0:
                theta = np.array([np.nan, 0.0]) if k % 100 else np.array([0.1, np.inf])
            if k % 77 == 0:
                theta = np.zeros(3)  # a wrong shape is refused too, with its own message
            ok = (
                theta.shape == (2,)
                and np.all(np.isfinite(theta))
                and np.all((theta >= lo) & (theta <= hi))
                and arm.config.ticks_from_angles(theta)[1] <= max2
            )
            if ok:
                arm.move(theta)
                accepted += 1
            else:
                with pytest.raises(JointLimitError, match=r"refused and not sent|expected 2"):
                    arm.move(theta)
                refused += 1
    assert accepted > 50 and refused > 50
    goals = emu.goal_writes()
    # connect writes one goal per servo (hold where it stands), then one sync write per move
    assert len(goals) == 2 + accepted
    lo_t, hi_t = tick(-45.0), tick(45.0)
    for goal in goals:
        assert all(lo_t <= t <= hi_t for t in goal.values())
        assert goal.get(2, 0) <= max2
    assert not any(err for e in emu.instructions() for err in e.get("errors", {}).values())


def test_stall_stops_the_arm_and_reports(emulator):
    emu = emulator(obstacles={1: tick(20.0)})
    with DynamixelArm(RIG, config_for(emu, stall_time=0.15)) as arm:
        with pytest.raises(StallError, match=r"joint 1 \(ID 1\) stalled at 20\.0°.*1800 mA"):
            arm.move(np.radians([40.0, 10.0]))
        status = settled(emu, arm)
        # Stopped where it is: goal := present position, nothing pushes, torque still holds.
        assert status["1"]["goal"] == status["1"]["position"] == tick(20.0)
        assert status["2"]["goal"] == status["2"]["position"]
        assert status["1"]["current_ma"] == 0 and status["1"]["torque"] == 1
        arm.move(np.radians([0.0, 0.0]))  # away from the obstacle works again
        np.testing.assert_allclose(arm.angles(), 0.0, atol=0.002)


def test_servo_overload_becomes_a_hardware_error_naming_the_servo(emulator):
    emu = emulator(obstacles={2: tick(-10.0)}, overload_after=0.05)
    with (
        DynamixelArm(RIG, config_for(emu, stall_time=30.0)) as arm,
        pytest.raises(ServoHardwareError, match=r"joint 2 \(ID 2\).*overload.*Hardware Error"),
    ):
        arm.move(np.radians([10.0, -30.0]))
    assert torques(emu) == [0, 0]


def test_slow_move_times_out_and_stops(emulator):
    emu = emulator(time_scale=0.5)
    with DynamixelArm(RIG, config_for(emu, move_timeout=0.2)) as arm:
        with pytest.raises(MoveTimeoutError, match="did not end within"):
            arm.move(np.radians([20.0, 0.0]))
        status = settled(emu, arm)
        assert status["1"]["goal"] == status["1"]["position"] < tick(20.0)


def test_packet_errors_name_the_servo_and_the_sdk_message(emulator):
    emu = emulator()
    with (
        DynamixelArm(RIG, config_for(emu)) as arm,
        pytest.raises(ServoPacketError, match=r"joint 1 \(ID 1\).*Writing or Reading is not"),
    ):
        arm.bus.write(1, "operating_mode", 3)  # EEPROM while the torque is on


# -- torque off ----------------------------------------------------------------------------------


def test_torque_off_after_normal_exit_an_exception_and_garbage_collection(emulator):
    emu = emulator()
    with DynamixelArm(RIG, config_for(emu)) as arm:
        arm.move(np.radians([10.0, 10.0]))
        assert torques(emu) == [1, 1]
    assert torques(emu) == [0, 0]

    with pytest.raises(RuntimeError, match="boom"), DynamixelArm(RIG, config_for(emu)) as arm:
        arm.move(np.radians([-10.0, 5.0]))
        raise RuntimeError("boom")
    assert torques(emu) == [0, 0]

    def callback_fails(theta):
        raise ValueError("camera failed")

    with DynamixelArm(RIG, config_for(emu)) as arm:
        with pytest.raises(ValueError, match="camera failed"):
            arm.move(np.radians([30.0, 5.0]), callback_fails)
        status = settled(emu, arm)  # stopped mid-way, holding
        assert status["1"]["goal"] == status["1"]["position"] < tick(30.0)

    arm = DynamixelArm(RIG, config_for(emu))
    assert torques(emu) == [1, 1]
    del arm
    gc.collect()
    assert torques(emu) == [0, 0]


def test_unplugged_port_gives_a_clear_error_and_no_hang(emulator):
    emu = emulator()
    arm = DynamixelArm(RIG, config_for(emu))
    arm.move(np.radians([5.0, 5.0]))
    emu.kill()
    t0 = time.monotonic()
    with pytest.raises(ConnectionError, match=rf"{emu.port}.*unplugged"):
        arm.angles()
    with pytest.raises(ServoConnectionError):
        arm.move(np.radians([10.0, 5.0]))
    arm.close()  # warns, never raises
    assert time.monotonic() - t0 < 10


# -- configuration -------------------------------------------------------------------------------


def test_example_config_loads_and_bad_values_are_named(tmp_path):
    cfg = DynamixelConfig.load(REPO / "configs" / "arm.example.toml")
    assert cfg.ids == (1, 2) and cfg.baud_rate in xm430.SDK_BAUD_RATES
    np.testing.assert_allclose(
        cfg.angles_from_ticks(cfg.ticks_from_angles([0.3, -0.2])), [0.3, -0.2], atol=1e-3
    )

    def load(text: str) -> DynamixelConfig:
        path = tmp_path / "arm.toml"
        path.write_text(text)
        return DynamixelConfig.load(path)

    assert load("[dynamixel]\nzero_rad = [0.0, -1.5707963]\n").zero_ticks == (2048, 1024)
    cases = {
        "baud_rate = 1234": "baud_rate 1234 is not one the SDK supports",
        "directions = [1, 2]": "directions",
        "ids = [1]": "zero_ticks needs 1 values",
        "speed = 3": "unknown key",
        "ids = [1, 1]": "distinct",
        "zero_ticks = [1, 2]\nzero_rad = [0, 0]": "not both",
        "move_timeout = 'x'": "move_timeout",
    }
    for text, message in cases.items():
        with pytest.raises(ConfigError, match=message):
            load(text)
    with pytest.raises(ConfigError, match="one id per joint"):
        DynamixelArm(RIG, DynamixelConfig(ids=(1,), zero_ticks=(2048,), directions=(1,)))
