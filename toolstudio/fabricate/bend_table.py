"""The bending sequence a person follows, from the mount end: feed, bend, feed, bend, ..., cut.

Feeds are *developed* lengths (along the straight wire before bending): each bend is marked at
the middle of its arc, so marking the straight wire at `mark_mm` and bending there reproduces the
plan. The wire is planar, so "rotate the wire 0° or 180° about its axis" is folded into the sign
of the angle (+ = to the left, counter-clockwise seen from above, travelling away from the
mount); `rotate_deg` spells it out for benders that only bend one way. Steel springs back, so
`bend_to_deg` is the angle to bend to: the target times the over-bend factor `springback`.
"""

from __future__ import annotations

import csv
import math
from dataclasses import asdict, dataclass
from pathlib import Path

from toolstudio.fabricate.errors import FabricationError
from toolstudio.fabricate.rules import BendPlan

COLUMNS = ("step", "feed_mm", "angle_deg", "rotate_deg", "springback", "bend_to_deg", "mark_mm")
MAX_SPRINGBACK = 2.0


@dataclass(frozen=True)
class BendStep:
    step: str  # "1", "2", ... or "cut"
    feed_mm: float  # developed length since the previous mark (or the mount end)
    angle_deg: float | None  # signed target angle; None on the final "cut" row
    rotate_deg: int | None  # 180 when the bend goes the other way than the previous one
    springback: float
    bend_to_deg: float | None
    mark_mm: float  # developed length from the mount end


def check_springback(springback: float) -> float:
    if not (math.isfinite(springback) and 1.0 <= springback < MAX_SPRINGBACK):
        raise FabricationError(
            f"springback over-bend factor {springback} is out of range: use 1.0 (no over-bend) "
            f"up to below {MAX_SPRINGBACK} (steel wire is typically 1.05-1.2)"
        )
    return float(springback)


def bend_steps(plan: BendPlan, springback: float = 1.0) -> list[BendStep]:
    springback = check_springback(springback)
    steps: list[BendStep] = []
    previous_mark, previous_sign = 0.0, 0.0
    for b in plan.bends():
        deg = math.degrees(b.angle)
        sign = math.copysign(1.0, deg)
        steps.append(
            BendStep(
                step=str(b.index),
                feed_mm=round((b.mark - previous_mark) * 1000, 1),
                angle_deg=round(deg, 1),
                rotate_deg=180 if previous_sign and sign != previous_sign else 0,
                springback=springback,
                bend_to_deg=round(math.copysign(min(abs(deg) * springback, 180.0), deg), 1),
                mark_mm=round(b.mark * 1000, 1),
            )
        )
        previous_mark, previous_sign = b.mark, sign
    total = plan.developed_length
    steps.append(
        BendStep(
            "cut",
            round((total - previous_mark) * 1000, 1),
            None,
            None,
            springback,
            None,
            round(total * 1000, 1),
        )
    )
    return steps


def write_bend_table(path: str | Path, plan: BendPlan, springback: float = 1.0) -> Path:
    path = Path(path)
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=COLUMNS)
        writer.writeheader()
        for s in bend_steps(plan, springback):
            writer.writerow({k: "" if v is None else v for k, v in asdict(s).items()})
    return path
