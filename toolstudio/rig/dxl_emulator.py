"""A Dynamixel protocol 2.0 bus of XM430 servos on a pseudo-terminal, for tests and a digital twin.

Run it as a subprocess (``python -m toolstudio.rig.dxl_emulator --servos 1,2``): it opens a pty,
prints one JSON line ``{"port": "/dev/pts/N", ...}`` and then answers the real ``dynamixel_sdk``
on that port like a chain of servos would. A subprocess, not a thread: the SDK busy-polls the
port and an in-process emulator fighting it for the GIL misses the SDK's ≈34 ms reply timeout.

What it checks is meaning, not bytes: every servo has the XM430 control table of
`toolstudio.rig.xm430`, EEPROM writes with torque on are refused (access error), goal positions
outside the Min/Max Position Limit are refused (data limit error) and not applied, the present
position moves towards the goal at the profile velocity (and profile acceleration, when non-zero)
and the Moving flag is 1 while it does. Options make it misbehave the ways a real bus does:

- ``--obstacle ID=TICK``: the horn hits something at that tick; the servo stops there with a high
  Present Current and Moving = 0 (its velocity is zero), as a blocked servo does.
- ``--overload-after S``: a servo blocked for S seconds (servo time) latches the overload bit of
  Hardware Error Status and turns its torque off, as the XM430's shutdown does.
- ``--baud B``: the servos' baud rate. The emulator reads the termios speed the SDK set on the
  port and drops packets sent at another speed (a real servo sees garbage and stays silent).
- ``--set ID:register=value``: any initial register value (a wrong model number, tighter position
  limits, another operating mode, a latched hardware error, a start position).
- ``--time-scale K``: servo time runs K times faster than the wall clock (profile velocities are
  K times faster), so a 90° move at the paper's speed takes well under a second in a test.
  Logged times ``ts`` are servo seconds; ``t`` is wall seconds since the start.

Outputs for the tests and the twin: ``--log`` (JSON lines, one per instruction received, with the
decoded register values written, plus events such as ``arrived``/``blocked``/``baud_mismatch``),
and ``--status`` (a JSON file replaced atomically a hundred times a second while something changes:
present/goal position, torque, moving, current per servo). `read_status` reads it;
`EmulatorProcess` starts, inspects and stops the subprocess.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import pty
import select
import signal
import subprocess
import sys
import termios
import time
import tty
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from toolstudio.rig import xm430
from toolstudio.rig.xm430 import CONTROL_TABLE, reg

# Instructions and status error numbers of protocol 2.0 (the SDK's robotis_def values).
INST_PING, INST_READ, INST_WRITE, INST_REBOOT = 0x01, 0x02, 0x03, 0x08
INST_STATUS, INST_SYNC_READ, INST_SYNC_WRITE = 0x55, 0x82, 0x83
INSTRUCTION_NAMES = {
    INST_PING: "PING",
    INST_READ: "READ",
    INST_WRITE: "WRITE",
    INST_REBOOT: "REBOOT",
    INST_SYNC_READ: "SYNC_READ",
    INST_SYNC_WRITE: "SYNC_WRITE",
}
BROADCAST_ID = 0xFE
ERR_RESULT_FAIL, ERR_INSTRUCTION, ERR_CRC = 1, 2, 3
ERR_DATA_RANGE, ERR_DATA_LENGTH, ERR_DATA_LIMIT, ERR_ACCESS = 4, 5, 6, 7
ERRBIT_ALERT = 0x80
HEADER = bytes([0xFF, 0xFF, 0xFD, 0x00])

STALL_CURRENT_MA = 1800.0  # what a blocked XM430 at 12 V draws (its stall current ≈ 2.3 A)
MOVING_CURRENT_MA = 120.0

# -- packet codec (CRC-16 poly 0x8005, init 0: the SDK's updateCRC; byte stuffing) ---------------


def _crc_table() -> list[int]:
    table = []
    for i in range(256):
        crc = i << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x8005) if crc & 0x8000 else crc << 1
        table.append(crc & 0xFFFF)
    return table


_CRC_TABLE = _crc_table()


def crc16(data: bytes | bytearray | Sequence[int]) -> int:
    crc = 0
    for b in data:
        crc = ((crc << 8) ^ _CRC_TABLE[((crc >> 8) ^ b) & 0xFF]) & 0xFFFF
    return crc


def _stuff(body: bytes, prefix: bytes) -> bytes:
    """Insert FD after every FF FF FD in body; `prefix` is what precedes it (ID, LEN)."""
    out = bytearray()
    history = bytearray(prefix[-2:])
    for b in body:
        out.append(b)
        if b == 0xFD and history[-2:] == b"\xff\xff":
            out.append(0xFD)
        history = history[-1:] + bytes([b])
    return bytes(out)


def encode_status(servo_id: int, error: int, params: bytes = b"") -> bytes:
    """A status packet exactly as a servo sends it (stuffed, CRC over the stuffed bytes)."""
    body = bytes([INST_STATUS, error & 0xFF]) + bytes(params)
    length = len(body) + 2
    stuffed = _stuff(body, bytes([servo_id, length & 0xFF]))
    length = len(stuffed) + 2
    head = HEADER + bytes([servo_id, length & 0xFF, length >> 8])
    packet = head + stuffed
    crc = crc16(packet)
    return packet + bytes([crc & 0xFF, crc >> 8])


def encode_instruction(servo_id: int, instruction: int, params: bytes = b"") -> bytes:
    """An instruction packet as the SDK's txPacket builds it (used to test the codec)."""
    body = bytes([instruction]) + bytes(params)
    stuffed = _stuff(body, bytes([servo_id, (len(body) + 2) & 0xFF]))
    length = len(stuffed) + 2
    packet = HEADER + bytes([servo_id, length & 0xFF, length >> 8]) + stuffed
    crc = crc16(packet)
    return packet + bytes([crc & 0xFF, crc >> 8])


@dataclass(frozen=True)
class Packet:
    servo_id: int
    instruction: int
    params: bytes
    crc_ok: bool


class PacketParser:
    """Reassembles instruction packets from a byte stream (any split, any garbage in between)."""

    def __init__(self) -> None:
        self._buf = bytearray()

    def feed(self, data: bytes) -> Iterator[Packet]:
        self._buf += data
        while True:
            start = self._buf.find(HEADER)
            if start < 0:
                del self._buf[: max(0, len(self._buf) - 3)]  # keep a possible partial header
                return
            del self._buf[:start]
            if len(self._buf) < 7:
                return
            length = self._buf[5] | (self._buf[6] << 8)
            total = 7 + length
            if length < 3 or length > 1024:
                del self._buf[:1]
                continue
            if len(self._buf) < total:
                return
            raw = bytes(self._buf[:total])
            del self._buf[:total]
            crc_ok = crc16(raw[:-2]) == (raw[-2] | (raw[-1] << 8))
            body = bytearray()
            for j in range(7, total - 2):
                if (
                    raw[j] == 0xFD
                    and raw[j + 1] == 0xFD
                    and raw[j - 1] == 0xFF
                    and raw[j - 2] == 0xFF
                ):
                    continue
                body.append(raw[j])
            yield Packet(raw[4], body[0], bytes(body[1:]), crc_ok)


# -- one servo -----------------------------------------------------------------------------------


def _ticks_per_s(velocity_units: int) -> float:
    return velocity_units * xm430.VELOCITY_UNIT_RPM * xm430.TICKS_PER_REV / 60.0


def _ticks_per_s2(accel_units: int) -> float:
    return accel_units * xm430.ACCELERATION_UNIT_RPM2 * xm430.TICKS_PER_REV / 3600.0


class Servo:
    """The control table of one XM430 and its motion, advanced in servo time."""

    def __init__(self, servo_id: int, obstacle: float | None = None) -> None:
        self.mem = bytearray(xm430.TABLE_SIZE)
        for register in CONTROL_TABLE.values():
            self._store(register, register.default)
        self._store(reg("id"), servo_id)
        self.position = float(xm430.CENTRE_TICK)  # ticks, continuous
        self.speed = 0.0  # |ticks/s| along the present move
        self.obstacle = obstacle
        self.obstacle_side = 1.0  # the wall blocks moves past `obstacle` in this direction
        self.blocked_since: float | None = None
        self.events: list[dict[str, Any]] = []

    # -- memory --------------------------------------------------------------------------------
    def _store(self, register: xm430.Register, value: int) -> None:
        self.mem[register.address : register.address + register.size] = bytes(
            xm430.to_bytes(value, register.size)
        )

    def get(self, name: str) -> int:
        register = reg(name)
        return xm430.from_bytes(
            self.mem[register.address : register.address + register.size], register
        )

    def set(self, name: str, value: int) -> None:
        """Set a register directly (initial state; no access rules)."""
        self._store(reg(name), value)
        if name == "present_position":
            self.position = float(value)
            self._store(reg("goal_position"), value)

    @property
    def servo_id(self) -> int:
        return self.get("id")

    @property
    def alert(self) -> int:
        return ERRBIT_ALERT if self.get("hardware_error_status") else 0

    def read(self, address: int, size: int) -> tuple[int, bytes]:
        if size < 1 or address + size > xm430.TABLE_SIZE:
            return ERR_ACCESS | self.alert, b""
        return self.alert, bytes(self.mem[address : address + size])

    def write(self, address: int, data: bytes, ts: float) -> int:
        """Apply a write the way the firmware does; returns the status error byte."""
        end = address + len(data)
        if not data or end > xm430.TABLE_SIZE:
            return ERR_ACCESS | self.alert
        touched = [
            (name, r)
            for name, r in CONTROL_TABLE.items()
            if r.address < end and address < r.address + r.size
        ]
        if any(r.access == "R" for _, r in touched):
            return ERR_ACCESS | self.alert
        if self.get("torque_enable") and any(r.eeprom for _, r in touched):
            return ERR_ACCESS | self.alert
        new = bytearray(self.mem)
        new[address:end] = data
        goal_reg = reg("goal_position")
        goal = xm430.from_bytes(new[goal_reg.address : goal_reg.address + 4], goal_reg)
        limited = (
            "goal_position" in dict(touched)
            and self.get("operating_mode") == xm430.POSITION_MODE
            and not self.get("min_position_limit") <= goal <= self.get("max_position_limit")
        )
        if limited:
            return ERR_DATA_LIMIT | self.alert
        names = {name for name, _ in touched}
        if "torque_enable" in names and new[reg("torque_enable").address] not in (0, 1):
            return ERR_DATA_RANGE | self.alert
        if "torque_enable" in names and new[reg("torque_enable").address] == 1 and self.alert:
            return ERR_RESULT_FAIL | self.alert  # a latched hardware error keeps torque off
        old_mode, old_torque = self.get("operating_mode"), self.get("torque_enable")
        self.mem[:] = new
        if "operating_mode" in names and self.get("operating_mode") != old_mode:
            self._store(reg("profile_velocity"), 0)  # the firmware resets the profile
            self._store(reg("profile_acceleration"), 0)
        if "torque_enable" in names and self.get("torque_enable") != old_torque:
            self.speed = 0.0
            if self.get("torque_enable"):
                self._store(goal_reg, round(self.position))  # hold where it is
        if "goal_position" in names:
            self.blocked_since = None
            self.speed = 0.0  # a new profile starts from rest
            self.events.append(
                {"event": "goal", "ts": ts, "from": round(self.position), "to": goal}
            )
        self.refresh()
        return self.alert

    def reboot(self) -> None:
        position = self.position
        for register in CONTROL_TABLE.values():
            if not register.eeprom:
                self._store(register, register.default)
        self.position, self.speed, self.blocked_since = position, 0.0, None
        self._store(reg("goal_position"), round(position))
        self.refresh()

    # -- motion --------------------------------------------------------------------------------
    @property
    def blocked(self) -> bool:
        """Pushing against the obstacle: torque on, at the wall, the goal beyond it."""
        return (
            bool(self.get("torque_enable"))
            and self.position == self.obstacle
            and (self.get("goal_position") - self.position) * self.obstacle_side > 0
        )

    def advance(self, t0: float, t1: float) -> None:
        """Move from servo time t0 to t1 at the profile velocity/acceleration; mark arrivals."""
        goal = float(self.get("goal_position"))
        if self.get("torque_enable") and t1 > t0 and self.position != goal:
            v_units = self.get("profile_velocity") or self.get("velocity_limit")
            v_units = min(v_units, self.get("velocity_limit"))
            v_max = _ticks_per_s(v_units)
            a = _ticks_per_s2(self.get("profile_acceleration"))
            direction = 1.0 if goal > self.position else -1.0
            t = t0
            stop = goal
            wall = self.obstacle if direction == self.obstacle_side else None
            if wall is not None and abs(wall - self.position) < abs(goal - self.position):
                stop = wall
            while t < t1 and self.position != stop:
                remaining = abs(stop - self.position)
                if a <= 0:
                    self.speed = v_max
                    step_t = t1 - t
                else:  # trapezoid in 1 ms sub-steps: accelerate, cruise, brake to stop at goal
                    step_t = min(1e-3, t1 - t)
                    braking = self.speed**2 / (2 * a) >= remaining
                    dv = -a * step_t if braking else a * step_t
                    self.speed = min(v_max, max(self.speed + dv, a * step_t))
                step = self.speed * step_t
                if step >= remaining:
                    t_stop = t + remaining / max(self.speed, 1e-9)
                    self.position = stop
                    self.speed = 0.0
                    if stop == goal:
                        self.events.append({"event": "arrived", "ts": t_stop, "tick": round(goal)})
                    break
                self.position += direction * step
                t += step_t
            if self.blocked and self.blocked_since is None:
                self.blocked_since = t1
                self.events.append({"event": "blocked", "ts": t1, "tick": round(self.position)})
        self.refresh()

    def refresh(self) -> None:
        """Moving, current, velocity and position registers from the motion state."""
        goal = self.get("goal_position")
        torque = bool(self.get("torque_enable"))
        if not torque:
            self.speed = 0.0
        direction = 1 if goal >= self.position else -1
        blocked = self.blocked
        moving = self.speed > 0.0
        current = STALL_CURRENT_MA if blocked else MOVING_CURRENT_MA if moving else 0.0
        self._store(reg("moving"), int(moving))
        self._store(reg("moving_status"), 0 if moving else int(self.position == goal))
        self._store(reg("present_current"), round(direction * current / xm430.CURRENT_UNIT_MA))
        velocity = direction * self.speed * 60 / (xm430.VELOCITY_UNIT_RPM * xm430.TICKS_PER_REV)
        self._store(reg("present_velocity"), round(velocity))
        self._store(reg("present_position"), round(self.position))

    def overload_check(self, ts: float, overload_after: float | None) -> None:
        if overload_after is None or self.blocked_since is None:
            return
        if ts - self.blocked_since >= overload_after and self.get("torque_enable"):
            status = self.get("hardware_error_status") | (1 << 5)
            self._store(reg("hardware_error_status"), status)
            self._store(reg("torque_enable"), 0)
            self.refresh()
            self.events.append({"event": "overload", "ts": ts, "tick": round(self.position)})

    def snapshot(self) -> dict[str, Any]:
        return {
            "position": round(self.position),
            "goal": self.get("goal_position"),
            "torque": self.get("torque_enable"),
            # from the motion itself, not the register (which the next advance updates)
            "moving": int(
                bool(self.get("torque_enable"))
                and self.position != self.get("goal_position")
                and not self.blocked
            ),
            "blocked": int(self.blocked),
            "current_ma": round(self.get("present_current") * xm430.CURRENT_UNIT_MA, 1),
            "hardware_error": self.get("hardware_error_status"),
            "operating_mode": self.get("operating_mode"),
            "model_number": self.get("model_number"),
        }


# -- the bus -------------------------------------------------------------------------------------


def _decode_write(address: int, data: bytes) -> dict[str, int]:
    """Register name → value for every register a write covers completely."""
    out = {}
    for name, r in CONTROL_TABLE.items():
        if address <= r.address and r.address + r.size <= address + len(data):
            out[name] = xm430.from_bytes(data[r.address - address :], r)
    return out


@dataclass
class Bus:
    """Servos by ID; `handle` answers one instruction packet with the servos' status packets."""

    servos: dict[int, Servo]
    overload_after: float | None = None
    log: list[dict[str, Any]] = field(default_factory=list)
    ts: float = 0.0

    def advance(self, ts: float) -> None:
        for servo in self.servos.values():
            servo.advance(self.ts, ts)
            servo.overload_check(ts, self.overload_after)
        self.ts = ts
        for servo in self.servos.values():
            for event in servo.events:
                self.log.append({**event, "id": servo.servo_id})
            servo.events.clear()

    def any_moving(self) -> bool:
        return any(
            s.get("torque_enable") and s.position != s.get("goal_position")
            for s in self.servos.values()
        )

    def handle(self, packet: Packet) -> bytes:
        entry: dict[str, Any] = {
            "ts": self.ts,
            "inst": INSTRUCTION_NAMES.get(packet.instruction, f"0x{packet.instruction:02x}"),
            "id": packet.servo_id,
        }
        self.log.append(entry)
        servo = self.servos.get(packet.servo_id)
        if not packet.crc_ok:
            entry["error"] = "crc"
            return encode_status(packet.servo_id, ERR_CRC) if servo else b""
        p, inst = packet.params, packet.instruction
        if inst == INST_PING:
            targets = [servo] if servo else []
            if packet.servo_id == BROADCAST_ID:
                targets = [self.servos[i] for i in sorted(self.servos)]
            return b"".join(
                encode_status(
                    s.servo_id,
                    s.alert,
                    bytes([*xm430.to_bytes(s.get("model_number"), 2), s.get("firmware_version")]),
                )
                for s in targets
            )
        if inst == INST_READ and len(p) == 4:
            address, size = p[0] | p[1] << 8, p[2] | p[3] << 8
            entry.update(addr=address, size=size)
            if not servo:
                return b""
            error, data = servo.read(address, size)
            return encode_status(servo.servo_id, error, data)
        if inst == INST_WRITE and len(p) >= 3:
            address, data = p[0] | p[1] << 8, p[2:]
            entry.update(addr=address, size=len(data))
            entry["writes"] = {str(packet.servo_id): _decode_write(address, data)}
            if not servo:
                return b""
            error = servo.write(address, data, self.ts)
            entry["errors"] = {str(packet.servo_id): error}
            reply = encode_status(packet.servo_id, error)
            if servo.servo_id != packet.servo_id:  # a new ID answers from now on
                self.servos[servo.servo_id] = self.servos.pop(packet.servo_id)
            return reply
        if inst == INST_SYNC_WRITE and len(p) >= 4:
            address, size = p[0] | p[1] << 8, p[2] | p[3] << 8
            entry.update(addr=address, size=size, writes={}, errors={})
            chunks = p[4:]
            for k in range(0, len(chunks) - size, size + 1):
                servo_id, data = chunks[k], chunks[k + 1 : k + 1 + size]
                entry["writes"][str(servo_id)] = _decode_write(address, data)
                target = self.servos.get(servo_id)
                if target is not None:
                    entry["errors"][str(servo_id)] = target.write(address, data, self.ts)
            return b""
        if inst == INST_SYNC_READ and len(p) >= 4:
            address, size = p[0] | p[1] << 8, p[2] | p[3] << 8
            entry.update(addr=address, size=size, ids=list(p[4:]))
            replies = []
            for servo_id in p[4:]:
                target = self.servos.get(servo_id)
                if target is not None:
                    error, data = target.read(address, size)
                    replies.append(encode_status(servo_id, error, data))
            return b"".join(replies)
        if inst == INST_REBOOT:
            if not servo:
                return b""
            reply = encode_status(servo.servo_id, 0)
            servo.reboot()
            return reply
        entry["error"] = "instruction"
        return encode_status(packet.servo_id, ERR_INSTRUCTION) if servo else b""


# -- the pty process -----------------------------------------------------------------------------


def _parse_assignments(items: Sequence[str], what: str) -> list[tuple[int, str]]:
    out = []
    for item in items:
        servo_id, sep, rest = item.partition("=" if what == "obstacle" else ":")
        if not sep or not servo_id.strip().isdigit():
            raise SystemExit(f"dxl_emulator: bad --{what} {item!r}")
        out.append((int(servo_id), rest))
    return out


def build_bus(args: argparse.Namespace) -> Bus:
    ids = [int(s) for s in args.servos.split(",") if s.strip()]
    obstacles = {i: float(t) for i, t in _parse_assignments(args.obstacle, "obstacle")}
    servos = {i: Servo(i, obstacles.get(i)) for i in ids}
    baud_code = {v: k for k, v in xm430.BAUD_RATES.items()}.get(args.baud)
    for servo in servos.values():
        if baud_code is not None:
            servo.set("baud_rate", baud_code)
    for servo_id, assignment in _parse_assignments(args.set, "set"):
        name, sep, value = assignment.partition("=")
        if not sep or servo_id not in servos or name not in CONTROL_TABLE:
            raise SystemExit(f"dxl_emulator: bad --set {servo_id}:{assignment!r}")
        servos[servo_id].set(name, int(value))
    for servo in servos.values():
        if servo.obstacle is not None:  # the wall is on the far side of where the horn starts
            servo.obstacle_side = 1.0 if servo.obstacle > servo.position else -1.0
    return Bus(servos, args.overload_after)


def _write_status(path: Path, bus: Bus, extra: dict[str, Any]) -> None:
    data = {
        **extra,
        "ts": bus.ts,
        "servos": {str(s.servo_id): s.snapshot() for s in bus.servos.values()},
    }
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data))
    os.replace(tmp, path)


def serve(args: argparse.Namespace) -> int:
    bus = build_bus(args)
    master, slave = pty.openpty()
    tty.setraw(master)
    tty.setraw(slave)  # the slave stays open here too, so a client closing it never hangs us up
    port = os.ttyname(slave)
    expected_speed = getattr(termios, f"B{args.baud}", None)
    log_file = open(args.log, "a", buffering=1) if args.log else None  # noqa: SIM115
    status_path = Path(args.status) if args.status else None
    start = time.monotonic()
    parent = os.getppid()
    running = True

    def stop(*_: object) -> None:
        nonlocal running
        running = False

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    info = {"port": port, "pid": os.getpid(), "baud": args.baud, "time_scale": args.time_scale}
    parser = PacketParser()
    last_status, last_parent_check, dirty = -1.0, start, True

    def flush_log(now: float) -> None:
        for entry in bus.log:
            entry.setdefault("t", round(now - start, 6))
            if log_file:
                log_file.write(json.dumps(entry) + "\n")
        bus.log.clear()

    print(json.dumps(info), flush=True)
    while running:
        timeout = 0.002 if bus.any_moving() else 0.05
        try:
            ready, _, _ = select.select([master], [], [], timeout)
        except InterruptedError:
            continue
        now = time.monotonic()
        bus.advance((now - start) * args.time_scale)
        torque_before = [s.get("torque_enable") for s in bus.servos.values()]
        if ready:
            try:
                data = os.read(master, 4096)
            except OSError:
                break
            for packet in parser.feed(data):
                speed = termios.tcgetattr(master)[4]
                if expected_speed is not None and speed != expected_speed:
                    name = INSTRUCTION_NAMES.get(packet.instruction, hex(packet.instruction))
                    bus.log.append(
                        {
                            "event": "baud_mismatch",
                            "ts": bus.ts,
                            "inst": name,
                            "expected": args.baud,
                        }
                    )
                    continue
                reply = bus.handle(packet)
                # logged before the reply: a test reading the log after a call sees the call
                flush_log(now)
                if status_path and packet.instruction in (INST_WRITE, INST_SYNC_WRITE, INST_REBOOT):
                    # before the next packet is read: the reply to any later call implies this state
                    _write_status(status_path, bus, {**info, "t": now - start})
                    last_status = now
                if reply:
                    os.write(master, reply)
            dirty = True
        dirty = dirty or bus.any_moving() or bool(bus.log)
        flush_log(now)
        torque_changed = torque_before != [s.get("torque_enable") for s in bus.servos.values()]
        if status_path and (torque_changed or (dirty and now - last_status >= 0.01)):
            _write_status(status_path, bus, {**info, "t": now - start})
            last_status, dirty = now, False
        if now - last_parent_check > 0.5:
            last_parent_check = now
            if os.getppid() != parent:
                break  # the test or twin that started us is gone: do not linger
    if status_path:
        _write_status(status_path, bus, {**info, "t": time.monotonic() - start, "stopped": True})
    flush_log(time.monotonic())
    if log_file:
        log_file.close()
    os.close(master)
    os.close(slave)
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m toolstudio.rig.dxl_emulator",
        description="Emulate a protocol 2.0 bus of XM430-W350 servos on a pseudo-terminal.",
    )
    p.add_argument("--servos", default="1,2", help="comma-separated IDs (default 1,2)")
    p.add_argument("--baud", type=int, default=1_000_000, help="the servos' baud rate")
    p.add_argument(
        "--time-scale", type=float, default=1.0, help="servo seconds per wall second (default 1)"
    )
    p.add_argument("--log", help="append one JSON line per instruction and event here")
    p.add_argument("--status", help="keep the servos' state in this JSON file (for a twin)")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="ID:REGISTER=VALUE",
        help="initial register value, e.g. 2:model_number=1060 or 1:present_position=2500",
    )
    p.add_argument(
        "--obstacle",
        action="append",
        default=[],
        metavar="ID=TICK",
        help="the servo is blocked at this tick (high current, no progress)",
    )
    p.add_argument(
        "--overload-after",
        type=float,
        default=None,
        metavar="S",
        help="servo seconds blocked before the overload shutdown (default: never)",
    )
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.time_scale <= 0 or not math.isfinite(args.time_scale):
        raise SystemExit("dxl_emulator: --time-scale must be a positive number")
    return serve(args)


# -- the harness used by tests and the digital twin ---------------------------------------------


def read_status(path: str | Path) -> dict[str, Any]:
    """The emulator's latest state (servo IDs as strings → position/goal/torque/...)."""
    return json.loads(Path(path).read_text())


class EmulatorError(RuntimeError):
    """The emulator subprocess did not start or died."""


class EmulatorProcess:
    """Starts the emulator subprocess on a pty and reads its log and status files.

    ``with EmulatorProcess(tmp_path, servos=(1, 2), time_scale=20) as emu: ... emu.port ...``
    """

    def __init__(
        self,
        workdir: str | Path,
        servos: Sequence[int] = (1, 2),
        baud: int = 1_000_000,
        time_scale: float = 1.0,
        set_registers: Sequence[str] = (),
        obstacles: dict[int, int] | None = None,
        overload_after: float | None = None,
        name: str = "dxl",
    ) -> None:
        workdir = Path(workdir)
        workdir.mkdir(parents=True, exist_ok=True)
        self.log_path = workdir / f"{name}.log.jsonl"
        self.status_path = workdir / f"{name}.status.json"
        self.log_path.unlink(missing_ok=True)
        self.status_path.unlink(missing_ok=True)
        self.baud = baud
        self.args = [
            "--servos",
            ",".join(str(i) for i in servos),
            "--baud",
            str(baud),
            "--time-scale",
            str(time_scale),
            "--log",
            str(self.log_path),
            "--status",
            str(self.status_path),
        ]
        for item in set_registers:
            self.args += ["--set", item]
        for servo_id, tick in (obstacles or {}).items():
            self.args += ["--obstacle", f"{servo_id}={tick}"]
        if overload_after is not None:
            self.args += ["--overload-after", str(overload_after)]
        self.proc: subprocess.Popen[str] | None = None
        self.port = ""

    def start(self, timeout: float = 10.0) -> EmulatorProcess:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "toolstudio.rig.dxl_emulator", *self.args],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        assert self.proc.stdout is not None
        ready, _, _ = select.select([self.proc.stdout], [], [], timeout)
        line = self.proc.stdout.readline() if ready else ""
        if not line:
            self.proc.kill()
            _, stderr = self.proc.communicate(timeout=5)
            raise EmulatorError(f"the Dynamixel emulator did not start: {stderr.strip()}")
        self.port = json.loads(line)["port"]
        return self

    def log(self) -> list[dict[str, Any]]:
        """Every instruction and event so far, in order."""
        if not self.log_path.exists():
            return []
        lines = self.log_path.read_text().splitlines()
        out = []
        for line in lines:
            with contextlib.suppress(json.JSONDecodeError):  # a line being written right now
                out.append(json.loads(line))
        return out

    def instructions(self, name: str | None = None) -> list[dict[str, Any]]:
        """The instructions the servos received (dropped packets are events, not instructions)."""
        return [
            e
            for e in self.log()
            if "inst" in e and "event" not in e and (name is None or e["inst"] == name)
        ]

    def goal_writes(self) -> list[dict[int, int]]:
        """Every goal position that reached the bus: one {id: tick} per WRITE / SYNC_WRITE."""
        out = []
        for entry in self.instructions():
            goals = {
                int(i): regs["goal_position"]
                for i, regs in entry.get("writes", {}).items()
                if "goal_position" in regs
            }
            if goals:
                out.append(goals)
        return out

    def status(self, timeout: float = 2.0) -> dict[str, Any]:
        deadline = time.monotonic() + timeout
        while True:
            try:
                return read_status(self.status_path)
            except (OSError, json.JSONDecodeError):
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.01)

    def kill(self) -> None:
        """Pull the plug: the pty disappears and the next SDK call gets EIO."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(5)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        if self.proc is not None:
            for stream in (self.proc.stdout, self.proc.stderr):
                if stream:
                    stream.close()

    def __enter__(self) -> EmulatorProcess:
        return self.start() if self.proc is None else self

    def __exit__(self, *exc: object) -> None:
        self.stop()


if __name__ == "__main__":
    raise SystemExit(main())
