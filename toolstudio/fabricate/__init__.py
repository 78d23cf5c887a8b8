"""From optimised pixels to a real wire: trace, bending rules, bend table, template, guide.

wire, report = image_to_wire(tool_image, rig)   # a bendable wire and its fidelity
report = fabricate(result_dir, out_dir)          # + wire.json, bend_table.csv, template pages,
                                                 #   template.pdf, guide.stl, guide.3mf (laid
                                                 #   out on the bed, with print settings),
                                                 #   preview.png, README.md (verdict first)
"""

from toolstudio.fabricate.bed_layout import Bed, GuideLayout, lay_out
from toolstudio.fabricate.errors import FabricationError
from toolstudio.fabricate.pipeline import (
    OUTPUTS,
    PrintOptions,
    fabricate,
    image_to_wire,
    plan_from_wire,
    wire_for_result,
    write_outputs,
    write_wire_template,
)
from toolstudio.fabricate.report import FabricationReport
from toolstudio.fabricate.rules import BendPlan, BendRules
from toolstudio.fabricate.trace import TraceConfig
from toolstudio.fabricate.verdict import VerdictStamp, stamp_of, verdict_of

__all__ = [
    "OUTPUTS",
    "Bed",
    "BendPlan",
    "BendRules",
    "FabricationError",
    "FabricationReport",
    "GuideLayout",
    "PrintOptions",
    "TraceConfig",
    "VerdictStamp",
    "fabricate",
    "image_to_wire",
    "lay_out",
    "plan_from_wire",
    "stamp_of",
    "verdict_of",
    "wire_for_result",
    "write_outputs",
    "write_wire_template",
]
