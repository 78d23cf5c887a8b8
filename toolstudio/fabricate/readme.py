"""README.md of a fabrication: what each file is and how to print it, the verdict on its first line.

The export of a run is these files in a zip, often opened by someone who never saw the studio,
so the README says whether the answer behind the wire did its task before anything else, and
the marker file (`FAILED-CHECK.txt`, ...) says it again in the file list.
"""

from __future__ import annotations

from pathlib import Path

from toolstudio.fabricate.bed_layout import GuideLayout
from toolstudio.fabricate.report import FabricationReport
from toolstudio.fabricate.template_svg import PAPER_NAMES
from toolstudio.fabricate.verdict import MARKERS, VerdictStamp


def _guide_line(layout: GuideLayout) -> str:
    pieces = len(layout.pieces)
    how = (
        "in one piece"
        if pieces == 1
        else f"in {pieces} numbered pieces keyed by dovetails: press them together from above "
        "in number order"
    )
    if layout.scale < 1.0:
        how += f", SCALED TO {layout.scale:.0%} (the wire does not fit its groove)"
    return f"the bending guide laid out for a {layout.bed} bed, {how}"


def write_readme(
    directory: Path,
    report: FabricationReport,
    verdict: VerdictStamp | None,
    layout: GuideLayout,
    pages: list[Path],
    paper: str,
) -> list[Path]:
    """README.md and, for a failed answer, its marker file; stale markers are removed."""
    head = verdict.headline if verdict else "from a tool image: no optimisation result, no verdict"
    template = ", ".join(f"`{p.name}`" for p in pages)
    lines = [
        f"# {head}",
        "",
        report.summary(),
        "",
        "## Files",
        "",
        "- `wire.json`: the bent wire (a toolstudio wire: `optimize --tool wire.json`), its "
        "fidelity, the verdict and the guide layout",
        "- `bend_table.csv`: feed and bend steps from the mount end",
        f"- {template}: the 1:1 template on {len(pages)} {PAPER_NAMES[paper]} page(s); print at 100 % "
        "(actual size) and check the 100 mm bar on every page",
        f"- `guide.stl`, `guide.3mf`: {_guide_line(layout)}",
        "- `preview.png`: everything above on one picture"
        if (directory / "preview.png").is_file()
        else "- no `preview.png` (a cancelled run: `toolstudio fabricate` on its result draws it)",
        "- `mujoco.xml`: the rig with this wire as MJCF, for MuJoCo (`mujoco.MjModel.from_xml_path`)",
    ]
    if report.warnings:
        lines += ["", "## Warnings", "", *[f"- {w}" for w in report.warnings]]
    readme = directory / "README.md"
    readme.write_text("\n".join(lines) + "\n")
    written = [readme]
    for value, name in MARKERS.items():
        marker = directory / name
        if verdict is not None and verdict.value == value:
            marker.write_text(f"{verdict.headline}\nSee README.md.\n")
            written.append(marker)
        elif marker.is_file():
            marker.unlink()  # left by an earlier fabrication into the same directory
    return written
