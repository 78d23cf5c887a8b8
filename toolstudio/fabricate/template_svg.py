"""A 1:1 printable bending template: the drawings of `template_sheets` laid out on SVG pages.

A wire of up to 300 mm makes a sheet larger than a page, so the sheet is tiled over pages of the
chosen paper (portrait, margins any printer can print); one user unit is one millimetre, so a
page prints at true size. Tiles overlap by `OVERLAP` with ⊕ marks in the band, so the pages are
taped mark on mark. Each page's 100 mm scale bar shows whether the printer did "fit to page",
and its footer's wire sha256 ties the paper in a person's hand to the wire that was checked.
`template_pdf` writes the same pages as one PDF.
"""

from __future__ import annotations

import copy
import math
from pathlib import Path

import numpy as np
from lxml import etree

from toolstudio.fabricate.errors import FabricationError
from toolstudio.fabricate.rules import BendPlan
from toolstudio.fabricate.svg import FONT, SVG_NS, el, fit_text
from toolstudio.fabricate.template_sheets import sheets, stacked

SCALE_BAR_MM = 100.0
PAPERS = {"a4": (210.0, 297.0), "letter": (215.9, 279.4)}  # portrait [mm]
PAPER_NAMES = {"a4": "A4", "letter": "US Letter"}
PAGE_MARGIN = 12.0  # [mm] left blank along every edge of a page
HEADER = 12.0  # [mm] below the top margin: page number, the verdict of a failed answer
FOOTER = 14.0  # [mm] above the bottom margin: the scale bar
OVERLAP = 12.0  # [mm] of the sheet printed on both of two neighbouring pages
FOOTER_GAP = 4.0  # [mm] between the scale bar and the title beside it
DEFAULT_TITLE = "toolstudio wire template - print at 100 % (actual size)"
PRINT_SCALE = "print at 100 % / actual size, not fit to page"
TAPE_NOTE = (
    "trim along the dashed frame where pages overlap, lay the ⊕ marks over the same marks of "
    "the neighbouring page and tape"
)


def _scale_bar(page: etree._Element, x: float, y: float) -> None:
    bar = el(page, "g", id="scale-bar")
    el(
        bar,
        "line",
        id="scale-bar-line",
        x1=x,
        y1=y,
        x2=x + SCALE_BAR_MM,
        y2=y,
        stroke="#000",
        stroke_width=0.5,
    )
    for k in range(11):
        tx = x + k * SCALE_BAR_MM / 10
        tick = 2.5 if k in (0, 10) else (2.0 if k == 5 else 1.2)
        el(bar, "line", x1=tx, y1=y - tick, x2=tx, y2=y, stroke="#000", stroke_width=0.3)
    el(
        bar,
        "text",
        f"{SCALE_BAR_MM:.0f} mm: if this bar is not {SCALE_BAR_MM:.0f} mm, reprint at 100 %",
        id="scale-bar-label",
        x=x,
        y=y + 4.2,
        font_family="sans-serif",
        font_size=3.0,
    )


def _alignment_marks(sheet: etree._Element, cuts_x: list[float], cuts_y: list[float], w, h) -> None:
    """⊕ marks in the middle of every overlap band, labelled with the seam they align."""
    marks = el(sheet, "g", id="alignment-marks")

    def mark(x: float, y: float, label: str) -> None:
        g = el(marks, "g", class_="alignment-mark")
        el(g, "circle", cx=x, cy=y, r=2.5, fill="none", stroke="#090", stroke_width=0.3)
        el(g, "line", x1=x - 4, y1=y, x2=x + 4, y2=y, stroke="#090", stroke_width=0.3)
        el(g, "line", x1=x, y1=y - 4, x2=x, y2=y + 4, stroke="#090", stroke_width=0.3)
        el(g, "text", label, x=x + 3, y=y - 3, fill="#090", font_family="sans-serif", font_size=2.5)

    def along(length: float) -> np.ndarray:
        n = max(2, math.ceil(length / 60.0))
        return np.linspace(10.0, length - 10.0, n)

    for k, cx in enumerate(cuts_x):
        for y in along(h):
            mark(cx, float(y), f"V{k + 1}")
    for k, cy in enumerate(cuts_y):
        for x in along(w):
            mark(float(x), cy, f"H{k + 1}")


def _tiles(length: float, window: float) -> list[float]:
    """Start of every tile along one axis: one tile if it fits, else tiles overlapping by OVERLAP."""
    if length <= window:
        return [0.0]
    n = math.ceil((length - OVERLAP) / (window - OVERLAP))
    return [k * (window - OVERLAP) for k in range(n)]


def _page(
    paper: tuple[float, float], heading: str, title: str, banner: str, tiled: bool, sha256: str
) -> etree._Element:
    """An empty page: header (page number, title, verdict), window frame, scale bar, and in the
    footer the wire's sha256: the same as in result.json and wire.json, so the page in a
    person's hand is provably the wire that was checked."""
    page_w, page_h = paper
    root = etree.Element(f"{{{SVG_NS}}}svg", nsmap={None: SVG_NS})
    root.set("width", f"{page_w:.3f}mm")
    root.set("height", f"{page_h:.3f}mm")
    root.set("viewBox", f"0 0 {page_w:.3f} {page_h:.3f}")
    x, (win_y, win_w, win_h) = PAGE_MARGIN, _window(paper)
    el(
        el(el(root, "defs"), "clipPath", id="window"),
        "rect",
        x=x,
        y=win_y,
        width=win_w,
        height=win_h,
    )
    style = {"font_family": "sans-serif", "font_size": FONT}
    el(root, "text", heading, id="page-number", x=x, y=PAGE_MARGIN + 3, **style)
    right = {"x": page_w - PAGE_MARGIN, "text_anchor": "end", "font_family": "sans-serif"}
    el(root, "text", PRINT_SCALE, id="print-scale", y=PAGE_MARGIN + 3, font_size=3.0, **right)
    bar_y = page_h - PAGE_MARGIN - 6
    _footer_text(root, paper, bar_y, title, sha256)
    if banner:
        el(
            root,
            "text",
            banner,
            id="verdict",
            x=x,
            y=PAGE_MARGIN + 8.5,
            fill="#060" if banner.startswith("success:") else "#c00",
            font_weight="bold",
            font_family="sans-serif",
            font_size=3.2,
        )
    if tiled:
        _tape_note_and_frame(root, paper)
    _scale_bar(root, x, bar_y)
    return root


def _footer_text(
    root: etree._Element, paper: tuple[float, float], bar_y: float, title: str, sha256: str
) -> None:
    """The title and the wire's sha256, fitted into the column beside the scale bar."""
    page_w, page_h = paper
    right = {"x": page_w - PAGE_MARGIN, "text_anchor": "end", "font_family": "sans-serif"}
    column = page_w - 2 * PAGE_MARGIN - SCALE_BAR_MM - FOOTER_GAP  # beside the bar
    text, size = fit_text(title, 2.5, column)
    el(root, "text", text, id="title", y=bar_y, font_size=size, **right)
    text, size = fit_text(f"wire sha256 {sha256}", 1.8, column, smallest=1.2)
    el(root, "text", text, id="wire-sha256", y=page_h - PAGE_MARGIN - 1.2, font_size=size, **right)


def _tape_note_and_frame(root: etree._Element, paper: tuple[float, float]) -> None:
    """On a tiled page: how to tape it to its neighbours, and the dashed frame to trim along."""
    page_w, page_h = paper
    x, (win_y, win_w, win_h) = PAGE_MARGIN, _window(paper)
    text, size = fit_text(TAPE_NOTE, 2.5, page_w - 2 * PAGE_MARGIN)
    el(
        root,
        "text",
        text,
        id="tape-note",
        x=x,
        y=page_h - PAGE_MARGIN - FOOTER + 3,
        font_family="sans-serif",
        font_size=size,
    )
    el(
        root,
        "rect",
        id="window-frame",
        x=x,
        y=win_y,
        width=win_w,
        height=win_h,
        fill="none",
        stroke="#888",
        stroke_width=0.2,
        stroke_dasharray="2,2",
    )


def _window(paper: tuple[float, float]) -> tuple[float, float, float]:
    """Top, width and height of the part of a page the drawing is printed in [mm]."""
    top = PAGE_MARGIN + HEADER
    return top, paper[0] - 2 * PAGE_MARGIN, paper[1] - PAGE_MARGIN - FOOTER - top


def template_pages(
    plan: BendPlan,
    springback: float = 1.0,
    title: str = "",
    paper: str = "a4",
    banner: str = "",
) -> list[etree._ElementTree]:
    """The template as pages of `paper` ("a4" | "letter"), portrait; `banner` tops each page.

    Shape and marking strip share a page when they fit one; otherwise the shape is tiled over
    as many pages as it needs and the strip follows on its own page.
    """
    if paper not in PAPERS:
        raise FabricationError(f"paper {paper!r} is not one of {', '.join(PAPERS)}")
    size = PAPERS[paper]
    win_y, win_w, win_h = _window(size)
    shape, strip = sheets(plan, springback)
    if max(shape[1], strip[1]) <= win_w and shape[2] + strip[2] <= win_h:
        laid = [("", stacked(shape, strip))]
    else:
        laid = [("shape", shape), ("marking strip", strip)]
    tiles = []
    for name, (sheet, width, height) in laid:
        xs, ys = _tiles(width, win_w), _tiles(height, win_h)
        if len(xs) * len(ys) > 1:
            cuts_x = [x + OVERLAP / 2 for x in xs[1:]]
            _alignment_marks(sheet, cuts_x, [y + OVERLAP / 2 for y in ys[1:]], width, height)
        for r, ty in enumerate(ys):
            for c, tx in enumerate(xs):
                parts = [name] if name else []
                if len(xs) * len(ys) > 1:
                    parts.append(f"row {r + 1} of {len(ys)}, column {c + 1} of {len(xs)}")
                tiles.append((sheet, tx, ty, ", ".join(parts), len(xs) * len(ys) > 1))
    pages = []
    for k, (sheet, tx, ty, where, tiled) in enumerate(tiles, start=1):
        heading = f"page {k} of {len(tiles)}" + (f" ({where})" if where else "")
        root = _page(size, heading, title or DEFAULT_TITLE, banner, tiled, plan.sha256)
        view = el(root, "g", clip_path="url(#window)")
        moved = el(
            view, "g", id="tile", transform=f"translate({PAGE_MARGIN - tx:.3f},{win_y - ty:.3f})"
        )
        moved.append(copy.deepcopy(sheet))
        pages.append(etree.ElementTree(root))
    return pages


def page_path(path: Path, k: int) -> Path:
    """Page k's file: `template.svg` for page 1, then `template-2.svg`, ..."""
    return path if k == 1 else path.with_name(f"{path.stem}-{k}{path.suffix}")


def write_template_pages(
    path: str | Path,
    plan: BendPlan,
    springback: float = 1.0,
    title: str = "",
    paper: str = "a4",
    banner: str = "",
) -> list[Path]:
    """Every page (see `page_path`); pages an earlier, longer template left behind are removed."""
    return save_pages(path, template_pages(plan, springback, title, paper, banner))


def save_pages(path: str | Path, pages: list[etree._ElementTree]) -> list[Path]:
    """The pages of `template_pages` as `path`, `path-2`, ... (and no stale ones after them)."""
    path = Path(path)
    out = []
    for k, page in enumerate(pages, start=1):
        out.append(page_path(path, k))
        page.write(str(out[-1]), xml_declaration=True, encoding="utf-8", pretty_print=True)
    k = len(pages) + 1
    while page_path(path, k).is_file():
        page_path(path, k).unlink()
        k += 1
    return out


def write_template(
    path: str | Path, plan: BendPlan, springback: float = 1.0, title: str = ""
) -> Path:
    """The template on A4 pages; returns page 1 (`template.svg`), the others are beside it."""
    return write_template_pages(path, plan, springback, title)[0]
