"""A Dynamixel protocol 2.0 bus of XM430 servos on a pseudo-terminal, for tests and a digital twin.

Run it as a subprocess (``python -m toolstudio.rig.twin.dxl_emulator --servos 1,2``): it opens a
pty, prints one JSON line ``{"port": "/dev/pts/N", ...}`` and then answers the real ``dynamixel_sdk``
on that port like a chain of servos would. A subprocess, not a thread: the SDK busy-polls the
port and an in-process emulator fighting it for the GIL misses the SDK's ≈34 ms reply timeout.

What it checks is meaning, not bytes (the XM430 control table of `toolstudio.rig.xm430`, EEPROM
and limit refusals, profile motion, the Bus Watchdog), and its options make it misbehave the ways
a real bus does (an obstacle, an overload, another baud rate, any register). The options and
the ``--log`` and ``--status`` files it writes: docs/hardware.md ("Testing without servos").
`read_status` reads the status; `EmulatorProcess` starts, inspects and stops the subprocess.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import pty
import select
import signal
import termios
import time
import tty
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from toolstudio.rig import xm430
from toolstudio.rig.twin.dxl_bus import Bus
from toolstudio.rig.twin.dxl_protocol import (
    INST_REBOOT,
    INST_SYNC_WRITE,
    INST_WRITE,
    INSTRUCTION_NAMES,
    PacketParser,
)
from toolstudio.rig.twin.dxl_servo import Servo
from toolstudio.rig.xm430 import CONTROL_TABLE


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
    return Bus(servos, args.overload_after, args.time_scale)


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
    """Answer the bus on a new pty until SIGTERM/SIGINT, the port closing or the parent leaving."""
    session = _Session(args)
    running = True

    def stop(*_: object) -> None:
        nonlocal running
        running = False

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    print(json.dumps(session.info), flush=True)
    while running and session.step():
        pass
    session.close()
    return 0


class _Session:
    """One emulator run: the bus, its pty, the log and status files, and the loop's clocks."""

    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
        self.bus = build_bus(args)
        self.master, self.slave = pty.openpty()
        tty.setraw(self.master)
        tty.setraw(
            self.slave
        )  # the slave stays open here too: a client closing it never hangs us up
        self.expected_speed = getattr(termios, f"B{args.baud}", None)
        self.log_file = open(args.log, "a", buffering=1) if args.log else None  # noqa: SIM115
        self.status_path = Path(args.status) if args.status else None
        self.start = time.monotonic()
        self.parent = os.getppid()
        port = os.ttyname(self.slave)
        self.info = {
            "port": port,
            "pid": os.getpid(),
            "baud": args.baud,
            "time_scale": args.time_scale,
        }
        self.parser = PacketParser()
        self.last_status, self.last_parent_check, self.dirty = -1.0, self.start, True

    def step(self) -> bool:
        """Wait for bytes (briefly while a servo moves), advance servo time, answer every packet,
        write the status when it changed; False once the port or the parent is gone."""
        bus = self.bus
        timeout = 0.002 if bus.any_moving() else 0.05
        try:
            ready, _, _ = select.select([self.master], [], [], timeout)
        except InterruptedError:
            return True
        now = time.monotonic()
        bus.advance((now - self.start) * self.args.time_scale)
        torque_before = [s.get("torque_enable") for s in bus.servos.values()]
        if ready:
            try:
                data = os.read(self.master, 4096)
            except OSError:
                return False
            for packet in self.parser.feed(data):
                self._answer(packet, now)
            self.dirty = True
        self.dirty = self.dirty or bus.any_moving() or bool(bus.log)
        self.flush_log(now)
        torque_changed = torque_before != [s.get("torque_enable") for s in bus.servos.values()]
        if self.status_path and (torque_changed or (self.dirty and now - self.last_status >= 0.01)):
            self._write_status(now)
            self.last_status, self.dirty = now, False
        if now - self.last_parent_check > 0.5:
            self.last_parent_check = now
            if os.getppid() != self.parent:
                return False  # the test or twin that started us is gone: do not linger
        return True

    def _answer(self, packet: Any, now: float) -> None:
        """One packet: dropped at the wrong baud rate, else handled, logged, then answered."""
        bus = self.bus
        speed = termios.tcgetattr(self.master)[4]
        if self.expected_speed is not None and speed != self.expected_speed:
            name = INSTRUCTION_NAMES.get(packet.instruction, hex(packet.instruction))
            bus.log.append(
                {"event": "baud_mismatch", "ts": bus.ts, "inst": name, "expected": self.args.baud}
            )
            return
        reply = bus.handle(packet)
        # logged before the reply: a test reading the log after a call sees the call
        self.flush_log(now)
        if self.status_path and packet.instruction in (INST_WRITE, INST_SYNC_WRITE, INST_REBOOT):
            # before the next packet is read: the reply to any later call implies this state
            self._write_status(now)
            self.last_status = now
        if reply:
            os.write(self.master, reply)

    def flush_log(self, now: float) -> None:
        for entry in self.bus.log:
            entry.setdefault("t", round(now - self.start, 6))
            if self.log_file:
                self.log_file.write(json.dumps(entry) + "\n")
        self.bus.log.clear()

    def _write_status(self, now: float, **more: Any) -> None:
        assert self.status_path is not None
        _write_status(self.status_path, self.bus, {**self.info, "t": now - self.start, **more})

    def close(self) -> None:
        """The last status (stopped), the rest of the log, and the pty closed."""
        if self.status_path:
            self._write_status(time.monotonic(), stopped=True)
        self.flush_log(time.monotonic())
        if self.log_file:
            self.log_file.close()
        os.close(self.master)
        os.close(self.slave)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m toolstudio.rig.twin.dxl_emulator",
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


if __name__ == "__main__":
    raise SystemExit(main())
