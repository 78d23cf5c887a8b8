"""The emulated bus: servos by ID, one instruction packet in, their status packets out."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from toolstudio.rig import xm430
from toolstudio.rig.twin.dxl_protocol import (
    BROADCAST_ID,
    ERR_CRC,
    ERR_INSTRUCTION,
    INST_PING,
    INST_READ,
    INST_REBOOT,
    INST_SYNC_READ,
    INST_SYNC_WRITE,
    INST_WRITE,
    INSTRUCTION_NAMES,
    Packet,
    encode_status,
)
from toolstudio.rig.twin.dxl_servo import Servo
from toolstudio.rig.xm430 import CONTROL_TABLE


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
    time_scale: float = 1.0  # servo seconds per wall second (the watchdog times wall seconds)
    log: list[dict[str, Any]] = field(default_factory=list)
    ts: float = 0.0

    def advance(self, ts: float) -> None:
        for servo in self.servos.values():
            expiry = servo.watchdog_expiry(self.time_scale)
            if expiry is not None and expiry <= ts:  # it fires at its instant, not when looked at
                fired = max(expiry, self.ts)
                servo.advance(self.ts, fired)
                servo.trip_watchdog(fired)
                servo.advance(fired, ts)
            else:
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

    def _addressed(self, packet: Packet) -> list[Servo]:
        """The servos an instruction is for: its ID, the IDs a sync instruction lists, or all."""
        p, inst = packet.params, packet.instruction
        if packet.servo_id != BROADCAST_ID:
            servo = self.servos.get(packet.servo_id)
            return [servo] if servo else []
        if inst == INST_SYNC_READ and len(p) >= 4:
            ids = list(p[4:])
        elif inst == INST_SYNC_WRITE and len(p) >= 4:
            size = p[2] | p[3] << 8
            ids = list(p[4 :: size + 1])
        else:
            ids = list(self.servos)
        return [self.servos[i] for i in ids if i in self.servos]

    # long: the Protocol 2.0 instruction dispatch, one branch per instruction as the spec lists them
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
        for target in self._addressed(packet):
            target.heard_at = self.ts  # any instruction to a servo feeds its watchdog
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
                addressed = self.servos.get(servo_id)
                if addressed is not None:
                    entry["errors"][str(servo_id)] = addressed.write(address, data, self.ts)
            return b""
        if inst == INST_SYNC_READ and len(p) >= 4:
            address, size = p[0] | p[1] << 8, p[2] | p[3] << 8
            entry.update(addr=address, size=size, ids=list(p[4:]))
            replies = []
            for servo_id in p[4:]:
                addressed = self.servos.get(servo_id)
                if addressed is not None:
                    error, data = addressed.read(address, size)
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
