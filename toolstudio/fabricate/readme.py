"""README.md of a fabrication: what each file is and how to print it, the verdict on its first line.

Written by the writer every output directory shares (`toolstudio.describe`).

The export of a run is these files in a zip, often opened by someone who never saw the studio,
so the README says whether the answer behind the wire did its task before anything else, and
the marker file (`FAILED-CHECK.txt`, ...) says it again in the file list.
"""

from __future__ import annotations

from pathlib import Path

from toolstudio import describe
from toolstudio.fabricate.bed_layout import GuideLayout
from toolstudio.fabricate.guide_mesh import SliceSettings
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
    settings: SliceSettings,
) -> list[Path]:
    """README.md (the shared writer, `describe.write_readme`) and, for a failed answer, its
    marker file; stale markers are removed. Called last, so every output is listed."""
    written = _markers(directory, verdict)
    head = verdict.headline if verdict else "from a tool image: no optimization result, no verdict"
    sheets = f"{len(pages)} {PAPER_NAMES[paper]} page(s)"
    files = {
        "wire.json": "the bent wire (a toolstudio wire: `optimize --tool wire.json`), its "
        "fidelity, the verdict and the guide layout",
        "template.pdf": f"the template's {sheets} in one PDF at true size; check the 100 mm "
        "bar on every page",
        "guide.stl": _guide_line(layout),
        "guide.3mf": f"{_guide_line(layout)}; with its print settings ({settings.describe()})",
    }
    for k, page in enumerate(pages, start=1):
        files[page.name] = f"template page {k} of {len(pages)} ({PAPER_NAMES[paper]}), 1:1"
    readme = describe.write_readme(
        directory,
        head,
        summary=[report.summary()],
        files=files,
        sections={"Warnings": [f"- {w}" for w in report.warnings]},
    )
    return [readme, *written]


def _markers(directory: Path, verdict: VerdictStamp | None) -> list[Path]:
    """The failed answer's marker file; markers an earlier fabrication left are removed."""
    written = []
    for value, name in MARKERS.items():
        marker = directory / name
        if verdict is not None and verdict.value == value:
            marker.write_text(f"{verdict.headline}\nSee README.md.\n")
            written.append(marker)
        elif marker.is_file():
            marker.unlink()  # left by an earlier fabrication into the same directory
    return written
