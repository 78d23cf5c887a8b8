"""What fabrication tells its user: how faithful the wire is and what had to change.

The point is honesty: the optimised pixels are not a wire, so every fabricated wire says
how far its raster is from the optimised image (d_chamfer, the paper's measure with its 150 px
acceptance), how much of the drawing it covers, and which rules forced which changes.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from toolstudio import paper
from toolstudio.config import RigConfig
from toolstudio.fabricate.rules import BendPlan
from toolstudio.imaging import Image, chamfer, distance_to_white
from toolstudio.wire import Wire, rasterize


@dataclass
class FabricationReport:
    """The figures of one fabricated wire; `to_json` is the body of wire.json."""

    plan: BendPlan
    source: str  # "traced" (from the image) | "given" (the result's wire) | "given+repaired"
    fidelity_chamfer: float  # d_chamfer(rasterize(wire), optimised tool image) [px]
    coverage: float  # fraction of the image's white pixels within 1 px of the wire's raster
    excess: float  # fraction of the wire's raster pixels more than 1 px from any white pixel
    bridges: list[float] = field(default_factory=list)  # gaps the wire bridges [m]
    adjustments: list[str] = field(default_factory=list)  # rule repairs, in order
    deviation: float = 0.0  # Hausdorff distance of the wire from the traced / given shape [m]
    warnings: list[str] = field(default_factory=list)
    files: list[str] = field(default_factory=list)  # what `write_outputs` wrote, by name
    acceptance_chamfer: float = paper.d_chamfer_same_tool

    @property
    def wire(self) -> Wire:
        return self.plan.wire("fabricated")

    @property
    def length_m(self) -> float:
        return self.plan.developed_length

    @property
    def bends(self) -> int:
        return len(self.plan.angles)

    @property
    def accepted(self) -> bool:
        """The paper's criterion for "the same tool": d_chamfer below 150 px."""
        return self.fidelity_chamfer < self.acceptance_chamfer

    def summary(self) -> str:
        verdict = "accepted" if self.accepted else "BEST EFFORT (above the paper's acceptance)"
        return (
            f"wire {self.length_m * 1000:.0f} mm, {self.bends} bend(s), shape fidelity "
            f"{self.fidelity_chamfer:.0f} px (d_chamfer of the wire's image to the optimized tool "
            f"image; < {self.acceptance_chamfer:.0f} px: {verdict}), covers {self.coverage:.0%} of it"
        )

    def to_json(self) -> dict:
        wire = self.wire
        return {
            **wire.to_json(),
            "length_m": self.length_m,
            "bends": self.bends,
            "fidelity_chamfer": self.fidelity_chamfer,
            "acceptance_chamfer": self.acceptance_chamfer,
            "accepted": self.accepted,
            "best_effort": not self.accepted,
            "coverage": self.coverage,
            "excess": self.excess,
            "source": self.source,
            "bridged_gaps": len(self.bridges),
            "bridged_mm": round(sum(self.bridges) * 1000, 2),
            "deviation_mm": round(self.deviation * 1000, 2),
            "adjustments": self.adjustments,
            "warnings": self.warnings,
            **self.plan.to_json(),
            "rules": self.plan.rules.to_json(),
        }


def measure(plan: BendPlan, image: Image, rig: RigConfig) -> tuple[float, float, float, list[str]]:
    """d_chamfer, coverage, excess of the plan's bent wire against the image, plus warnings."""
    raster = rasterize(Wire(plan.fillet()), rig)
    d = chamfer(raster, image)
    near = 1.0 + 1e-6
    white = image > 0
    coverage = float((distance_to_white(raster)[white] <= near).mean()) if white.any() else 0.0
    excess = float((distance_to_white(image)[raster > 0] > near).mean()) if raster.any() else 0.0
    warnings = []
    if d >= paper.d_chamfer_same_tool:
        warnings.append(
            f"shape fidelity {d:.0f} px (d_chamfer between the wire and the optimized image) is "
            "above the paper's "
            f"{paper.d_chamfer_same_tool:.0f} px: this is a best effort, not the optimized tool; "
            "re-optimize the trajectory for this wire (optimize --mode trajectory --tool "
            "wire.json) before trusting an execution"
        )
    pieces, _ = cv2.connectedComponents((image > 0).astype(np.uint8), connectivity=8)
    if pieces - 1 > 1:
        warnings.append(
            f"the image has {pieces - 1} separate white pieces; the one-stroke wire covers "
            f"{coverage:.0%} of its white pixels"
        )
    return d, coverage, excess, warnings
