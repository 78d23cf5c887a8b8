"""Image or result → fabricated wire and its report; result dir → every fabrication output.

Where a result already carries a wire (the optimiser may output wires directly, or the tool was
given with --tool), that wire is used, not re-traced: it is the tool that was optimised. It
still has to be bendable: a wire written by toolstudio (wire.json with "corners") is taken as
designed; any other polyline is read as corners (Douglas–Peucker at `GIVEN_SIMPLIFY`, so a
densely sampled curve becomes bendable pieces) and repaired by the rules if it breaks them,
which the report says ("given+repaired", deviation in mm). Fidelity is always measured against
the result's tool image.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray
from shapely.geometry import LineString

from toolstudio.config import RigConfig
from toolstudio.fabricate.bed_layout import Bed, lay_out
from toolstudio.fabricate.bend_table import check_springback, write_bend_table
from toolstudio.fabricate.errors import FabricationError
from toolstudio.fabricate.guide_mesh import GuideConfig, SliceSettings, build_guide, write_guide
from toolstudio.fabricate.preview import write_preview
from toolstudio.fabricate.readme import write_readme
from toolstudio.fabricate.report import FabricationReport, measure
from toolstudio.fabricate.rules import BendPlan, BendRules, deviation, enforce
from toolstudio.fabricate.template_pdf import write_template_pdf
from toolstudio.fabricate.template_svg import (
    DEFAULT_TITLE,
    PAPERS,
    save_pages,
    template_pages,
    write_template,
)
from toolstudio.fabricate.trace import TraceConfig, binarize, trace
from toolstudio.fabricate.verdict import VerdictStamp, stamp_of
from toolstudio.inputs import load_json
from toolstudio.results import OptimizeResult
from toolstudio.rig.mujoco.mjcf import rig_mjcf
from toolstudio.rig.mujoco.urdf import rig_urdf
from toolstudio.wire import Wire, WireError

GIVEN_SIMPLIFY = 0.001  # [m] corner tolerance when reading a foreign polyline as a bend plan

WIRE_SCHEMA_VERSION = 1  # of wire.json as fabricate writes it
# Always written (the template may add template-2.svg, ...; a failed answer FAILED-CHECK.txt, ...).
OUTPUTS = (
    "wire.json",
    "bend_table.csv",
    "template.svg",
    "template.pdf",
    "guide.stl",
    "guide.3mf",
    "preview.png",
    "mujoco.xml",
    "rig.urdf",
    "README.md",
)


def _adjustment_warnings(adjustments: list[str]) -> list[str]:
    kinds = {a.split(":", 1)[0] for a in adjustments}
    out = []
    if "sharp-bend" in kinds:
        out.append("a bend sharper than the rig's max_bend_angle was opened up to the limit")
    if "too-long" in kinds:
        out.append("the shape was longer than the rig's max_length: the wire was cut short")
    if kinds & {"outside", "crossing"}:
        out.append("the wire was cut where it would leave the tool frame or cross itself")
    return out


def image_to_wire(
    tool_image: NDArray, rig: RigConfig, config: TraceConfig | None = None
) -> tuple[Wire, FabricationReport]:
    """A bendable one-stroke wire that follows a tool image, and how faithful it is.

    Raises FabricationError for an empty image, one that does not touch the mount, or one whose
    mount-connected pixels are too short for any wire; a shape the rules cannot follow closely
    comes back as a best effort (`report.accepted` False, with warnings).
    """
    rules = BendRules.from_rig(rig)
    img = binarize(tool_image, rig)
    tr = trace(img, rig, rules, config)
    d, coverage, excess, warnings = measure(tr.plan, img, rig)
    report = FabricationReport(
        plan=tr.plan,
        source="traced",
        fidelity_chamfer=d,
        coverage=coverage,
        excess=excess,
        bridges=tr.bridges,
        adjustments=tr.adjustments,
        deviation=deviation(tr.plan.fillet(), tr.path),
        warnings=_adjustment_warnings(tr.adjustments) + warnings,
    )
    if tr.bridges:
        report.warnings.append(
            f"bridged {len(tr.bridges)} gap(s) in the pixels ({sum(tr.bridges) * 1000:.0f} mm)"
        )
    return report.wire, report


def plan_from_wire(
    wire: Wire, rig: RigConfig, corners: ArrayLike | None = None
) -> tuple[BendPlan, list[str]]:
    """A given wire as a bend plan (its own corners if known), repaired only if it must be."""
    rules = BendRules.from_rig(rig)
    try:
        wire.check_fits(rig)
    except WireError as exc:
        raise FabricationError(f"the result's wire cannot be fabricated: {exc}") from exc
    if corners is None:
        corners = wire.corners
    if corners is not None:
        pts = np.asarray(corners, dtype=float)
    else:
        pts = np.asarray(
            LineString(wire.points).simplify(GIVEN_SIMPLIFY, preserve_topology=False).coords
        )
    if np.linalg.norm(pts[0]) > 1e-9:
        pts = np.vstack([np.zeros(2), pts])  # the wire starts at the mount itself
    plan, notes = enforce(pts, rules)
    return plan, notes


def write_wire_template(wire: Wire, rig: RigConfig, path: Path, title: str) -> Path:
    """The 1:1 bending template of a given wire (a tool the real rig asks a person to make);
    FabricationError when the wire cannot be bent as it is."""
    plan, _notes = plan_from_wire(wire, rig)
    return write_template(path, plan, title=title)


def read_wire_file(path: Path) -> tuple[Wire, list | None]:
    """A result's wire and its designed corners (None for a foreign polyline)."""
    try:
        data = load_json(path, "wire file", WireError, "give the wire.json `fabricate` wrote")
        return Wire.from_json(data), data.get("corners")
    except WireError as exc:
        raise FabricationError(f"cannot read the result's wire {path}: {exc}") from exc


def wire_file_to_plan(path: Path, rig: RigConfig) -> tuple[BendPlan, list[str], Wire]:
    wire, corners = read_wire_file(path)
    plan, notes = plan_from_wire(wire, rig, corners)
    return plan, notes, wire


def fabricate_plan(
    plan: BendPlan,
    image: NDArray,
    rig: RigConfig,
    source: str,
    notes: list[str],
    reference: NDArray,
) -> FabricationReport:
    img = binarize(image, rig)
    d, coverage, excess, warnings = measure(plan, img, rig)
    dev = deviation(plan.fillet(), reference)
    if notes:
        warnings.insert(
            0,
            f"the given wire breaks the bending rules; fabricated the closest bendable wire "
            f"({dev * 1000:.1f} mm from it): {'; '.join(notes[:3])}",
        )
    return FabricationReport(
        plan=plan,
        source=source,
        fidelity_chamfer=d,
        coverage=coverage,
        excess=excess,
        adjustments=notes,
        deviation=dev,
        warnings=_adjustment_warnings(notes) + warnings,
    )


def wire_for_tool(
    image: NDArray, rig: RigConfig, wire: Wire | None = None, corners: list | None = None
) -> FabricationReport:
    """The fabricated wire of an optimised tool held in memory: its own wire if it has one
    (with its corners when known), else traced from the image."""
    if wire is None:
        return image_to_wire(image, rig)[1]
    plan, notes = plan_from_wire(wire, rig, corners)
    source = "given+repaired" if notes else "given"
    return fabricate_plan(plan, image, rig, source, notes, wire.points)


def wire_for_result(result_dir: str | Path) -> tuple[FabricationReport, OptimizeResult, RigConfig]:
    """The fabricated wire of a result directory (its own wire if it has one, else traced)."""
    result_dir = Path(result_dir)
    result = OptimizeResult.load(result_dir)
    rig = result.rig_config()
    image = result.tool(result_dir)
    wire, corners = read_wire_file(result_dir / result.wire) if result.wire else (None, None)
    return wire_for_tool(image, rig, wire, corners), result, rig


@dataclass(frozen=True)
class PrintOptions:
    """The user's printer and paper: the guide is laid out for `bed`, the template tiled on `paper`."""

    bed: Bed = field(default_factory=Bed)
    paper: str = "a4"  # a key of template_svg.PAPERS
    guide: GuideConfig = field(default_factory=GuideConfig)
    slicing: SliceSettings = field(default_factory=SliceSettings)  # carried in guide.3mf

    def __post_init__(self) -> None:
        if self.paper not in PAPERS:
            raise FabricationError(
                f"paper {self.paper!r} is not one of {', '.join(PAPERS)}; choose with --paper"
            )


def write_outputs(
    report: FabricationReport,
    image: NDArray,
    rig: RigConfig,
    out_dir: str | Path,
    springback: float = 1.0,
    title: str = "",
    options: PrintOptions | None = None,
    verdict: VerdictStamp | None = None,
) -> dict[str, Path]:
    """wire.json, bend_table.csv, template pages (SVG, and all in template.pdf), guide.stl,
    guide.3mf (with its print settings), preview.png, mujoco.xml, rig.urdf, README.md.

    The guide is laid out on the bed and the template tiled on the paper of `options`; what the
    layout took (pieces, scaling) is added to the report's warnings, and with the verdict of the
    answer (None for a bare tool image) to wire.json.
    """
    check_springback(springback)
    opts = options or PrintOptions()
    out = Path(out_dir)
    guide = build_guide(report.plan, opts.guide)
    layout = lay_out(guide, opts.bed, opts.guide)
    if verdict is not None and verdict.failed:
        report.warnings.insert(0, verdict.headline)
    report.warnings += [w for w in layout.warnings if w not in report.warnings]
    body = {"schema_version": WIRE_SCHEMA_VERSION} | report.to_json()
    body |= {
        "verdict": None if verdict is None else str(verdict.value),
        "verdict_text": None if verdict is None else verdict.sentence,
        "confirmed": None if verdict is None else verdict.confirmed,
        "springback": springback,
        "guide": layout.to_json(),
        "paper": opts.paper,
        "rig": rig.to_dict(),
    }
    out.mkdir(parents=True, exist_ok=True)
    paths = {"wire.json": out / "wire.json"}
    paths["wire.json"].write_text(json.dumps(body, indent=2))
    paths["bend_table.csv"] = write_bend_table(out / "bend_table.csv", report.plan, springback)
    banner = "" if verdict is None else verdict.banner
    drawn = template_pages(report.plan, springback, title, opts.paper, banner)
    pages = save_pages(out / "template.svg", drawn)
    paths |= {p.name: p for p in pages}
    paths["template.pdf"] = write_template_pdf(out / "template.pdf", drawn, title or DEFAULT_TITLE)
    bed = (opts.bed.width, opts.bed.depth)
    paths["guide.stl"], paths["guide.3mf"] = write_guide(out, layout.mesh, opts.slicing, bed)
    paths["preview.png"] = write_preview(
        out / "preview.png", report, binarize(image, rig), rig, guide, springback
    )
    # the rig with this very wire in MuJoCo's format: the second engine's world (docs/worlds.md)
    paths["mujoco.xml"] = out / "mujoco.xml"
    paths["mujoco.xml"].write_text(rig_mjcf(rig, report.wire))
    # the arm and this wire as URDF, for robot tools (ROS, PyBullet, Drake); the scene is above
    paths["rig.urdf"] = out / "rig.urdf"
    paths["rig.urdf"].write_text(rig_urdf(rig, report.wire))
    for p in write_readme(out, report, verdict, layout, pages, opts.paper, opts.slicing):
        paths[p.name] = p
    report.files = list(paths)
    return paths


def fabricate(
    result_dir: str | Path,
    out_dir: str | Path,
    springback: float = 1.0,
    options: PrintOptions | None = None,
) -> FabricationReport:
    """Every fabrication output of an optimisation result, written to out_dir.

    A failed answer (its verdict: failed check, out of reach, cancelled) is still fabricated,
    as what it is: the verdict heads the report's warnings, wire.json, the template pages and
    the README, and a marker file is named after it.
    """
    check_springback(springback)
    report, result, rig = wire_for_result(result_dir)
    verdict = stamp_of(result)
    title = result_title(Path(result_dir).name, result.mode, result.variant)
    write_outputs(
        report,
        result.tool(result_dir),
        rig,
        out_dir,
        springback,
        title=title,
        options=options,
        verdict=verdict,
    )
    return report


def result_title(name: str, mode: str, variant: str) -> str:
    """The template's title line for the result directory `name`."""
    return f"toolstudio wire for {name} ({mode}, {variant}) - print at 100 %"
