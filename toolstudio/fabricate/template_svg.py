"""A 1:1 printable bending template (SVG pages): the bent wire, numbered bend marks, a strip.

The drawing (the "sheet") is the bent wire seen from above with the mount at the bottom, as in
the tool image, so a wire laid on the print must match it; below it the straight wire before
bending with a mark at every bend (developed lengths, from `bend_table`): mark the wire there,
then bend mark 1, 2, ... by the printed angles. A wire of up to 300 mm makes a sheet larger than
a page, so the sheet is tiled over pages of the chosen paper (A4 or US Letter, portrait, 12 mm
margins that any printer can print), each page a valid SVG whose root width/height are the
paper's in millimetres with the same viewBox numbers (one user unit is one millimetre, so it
prints at true size). Neighbouring tiles overlap by `OVERLAP`; ⊕ alignment marks drawn in that
band appear on both pages, so the pages are taped together by laying the marks over each other.
Every page has its page number, "print at 100 %" in its header and a 100 mm scale bar that
checks the printer did not "fit to page"; the footer's title and wire sha256 are fitted into the
room beside the bar (`fit_text`), never over it. A marking strip that wraps says "continued" at
the end of a row and where the next takes over, and a legend under it says which way + and −
bend. `template_pdf` writes the same pages as one PDF.
"""

from __future__ import annotations

import copy
import functools
import math
import threading
from pathlib import Path

import numpy as np
from lxml import etree
from matplotlib.font_manager import FontProperties, findfont
from matplotlib.ft2font import FT2Font

from toolstudio.fabricate.bend_table import bend_steps
from toolstudio.fabricate.errors import FabricationError
from toolstudio.fabricate.rules import BendPlan

SVG_NS = "http://www.w3.org/2000/svg"
SCALE_BAR_MM = 100.0
PAPERS = {"a4": (210.0, 297.0), "letter": (215.9, 279.4)}  # portrait [mm]
PAPER_NAMES = {"a4": "A4", "letter": "US Letter"}
PAGE_MARGIN = 12.0  # [mm] left blank along every edge of a page
HEADER = 12.0  # [mm] below the top margin: page number, the verdict of a failed answer
FOOTER = 14.0  # [mm] above the bottom margin: the scale bar
OVERLAP = 12.0  # [mm] of the sheet printed on both of two neighbouring pages
MARGIN = 4.0  # [mm] around the drawing on the sheet
STRIP_ROW = 150.0  # the marking strip wraps here so a row fits one page's width
STRIP_PITCH = 22.0  # [mm] from one row of the strip to the next
CONTINUED = "continued ↓"  # at the end of a row of the strip that goes on in the next row
LEGEND_HEIGHT = 10.5  # [mm] of the bend sign's legend under the strip
LEGEND_TEXT = 18.0  # [mm] from the legend's left edge to its text (the drawing is left of it)
SIGN_LEGEND = (  # which way + and - bend: the template's drawing is seen from above
    "bend sign, as drawn: print face up, the wire lying on it, its mount end toward you:",
    "+ (e.g. +60°): the free end turns LEFT, counter-clockwise seen from above;",
    "− (e.g. -60°): the free end turns RIGHT, clockwise. Turned over, left and right swap.",
)
FONT = 3.5  # [mm] ≈ 10 pt
FOOTER_GAP = 4.0  # [mm] between the scale bar and the title beside it
DEFAULT_TITLE = "toolstudio wire template - print at 100 % (actual size)"
PRINT_SCALE = "print at 100 % / actual size, not fit to page"
TAPE_NOTE = (
    "trim along the dashed frame where pages overlap, lay the ⊕ marks over the same marks of "
    "the neighbouring page and tape"
)


def _el(
    parent: etree._Element, tag: str, text: str | None = None, **attrs: object
) -> etree._Element:
    e = etree.SubElement(parent, f"{{{SVG_NS}}}{tag}")
    for k, v in attrs.items():
        e.set(k.rstrip("_").replace("_", "-"), f"{v:.3f}" if isinstance(v, float) else str(v))
    if text is not None:
        e.text = text
    return e


Sheet = tuple[etree._Element, float, float]  # a drawing (`<g>`, origin top left), width, height


def _group(name: str) -> etree._Element:
    g = etree.Element(f"{{{SVG_NS}}}g", nsmap={None: SVG_NS})
    g.set("id", name)
    return g


def _sheets(plan: BendPlan, springback: float) -> tuple[Sheet, Sheet]:
    """The bent shape and the marking strip, each drawn at 1:1 with its size [mm]."""
    mm = plan.fillet() * 1000
    corners = plan.points * 1000
    bends = plan.bends()
    steps = bend_steps(plan, springback)
    pad, pad_x = 14.0, 24.0  # room for the labels around the shape (angles stand beside it)
    x0, y1 = mm[:, 0].min() - pad_x, mm[:, 1].max() + pad
    x1 = max(mm[:, 0].max(), plan.rules.mount_radius * 1000 + 25.0) + pad_x  # "MOUNT END"
    y0 = min(mm[:, 1].min(), -plan.rules.mount_radius * 1000) - 6.0  # mount circle + label
    shape_w, shape_h = x1 - x0, y1 - y0
    top = MARGIN

    sheet = _group("shape-sheet")
    style = {"font_family": "sans-serif", "font_size": FONT}

    def xy(p: np.ndarray) -> tuple[float, float]:
        return float(p[0] - x0 + MARGIN), float(y1 - p[1] + top)

    shape = _el(sheet, "g", id="shape")
    d = " ".join(
        ("M" if i == 0 else "L") + "{:.3f},{:.3f}".format(*xy(p)) for i, p in enumerate(mm)
    )
    _el(
        shape,
        "path",
        id="wire",
        d=d,
        fill="none",
        stroke="#888",
        stroke_width=plan.rules.wire_diameter * 1000,
        stroke_linejoin="round",
    )
    _el(shape, "path", id="wire-centreline", d=d, fill="none", stroke="#000", stroke_width=0.3)
    design = " ".join(
        ("M" if i == 0 else "L") + "{:.3f},{:.3f}".format(*xy(p)) for i, p in enumerate(corners)
    )
    _el(
        shape,
        "path",
        id="design",
        d=design,
        fill="none",
        stroke="#39f",
        stroke_width=0.2,
        stroke_dasharray="1,1",
    )

    mount = _el(shape, "g", id="mount")
    mx, my = xy(np.zeros(2))
    _el(
        mount,
        "circle",
        cx=mx,
        cy=my,
        r=plan.rules.mount_radius * 1000,
        fill="none",
        stroke="#c00",
        stroke_width=0.4,
        stroke_dasharray="2,1",
    )
    _el(
        mount,
        "text",
        "MOUNT END",
        x=mx + plan.rules.mount_radius * 1000 + 1.5,
        y=my + 4,
        fill="#c00",
        **style,
    )

    r_c = plan.rules.centre_radius * 1000
    for b, step in zip(bends, steps, strict=False):
        c, p = np.asarray(b.centre) * 1000, np.asarray(b.corner) * 1000
        n = (p - c) / max(np.linalg.norm(p - c), 1e-9)
        mid = c + r_c * n
        g = _el(shape, "g", id=f"bend-{b.index}", class_="bend")
        a, e = xy(mid - 2.5 * n), xy(mid + 2.5 * n)
        _el(g, "line", x1=a[0], y1=a[1], x2=e[0], y2=e[1], stroke="#c00", stroke_width=0.5)
        lx, ly = xy(mid + 8.0 * n)
        _el(g, "circle", cx=lx, cy=ly, r=2.6, fill="none", stroke="#c00", stroke_width=0.3)
        _el(g, "text", str(b.index), x=lx, y=ly + 1.2, text_anchor="middle", **style)
        _el(
            g,
            "text",
            f"{step.angle_deg:+.0f}°",
            x=lx + 3.5 * (1 if n[0] >= 0 else -1),
            y=ly + 5.5,
            text_anchor="start" if n[0] >= 0 else "end",
            **style,
        )

    return (sheet, shape_w + 2 * MARGIN, shape_h + 2 * MARGIN), _strip_sheet(plan, steps)


def _strip_sheet(plan: BendPlan, steps: list) -> Sheet:
    """The straight wire with a mark at every bend, wrapped into rows of STRIP_ROW: a row that
    goes on says "continued" at its end and the next one where it takes over (a person reading
    row 2 as a new wire would mark it from the wrong end), then the legend of the bend sign."""
    total = plan.developed_length * 1000
    rows = max(1, math.ceil(total / STRIP_ROW))
    style = {"font_family": "sans-serif", "font_size": FONT}
    strip_top = MARGIN + 10
    strip_sheet = _group("strip-sheet")
    strip = _el(strip_sheet, "g", id="marking-strip")
    _el(
        strip,
        "text",
        f"straight wire before bending: cut {total:.1f} mm, mark from the mount end",
        x=MARGIN,
        y=strip_top - 2,
        **style,
    )
    left = MARGIN + 8.0  # room for the "mount" label centred on the strip's start
    marks = [(0.0, "M")] + [(s.mark_mm, s.step) for s in steps]
    for r in range(rows):
        y = strip_top + 8 + r * STRIP_PITCH
        start = r * STRIP_ROW
        end = min(total, start + STRIP_ROW)
        _el(
            strip,
            "line",
            id=f"strip-row-{r + 1}",
            x1=left,
            y1=y,
            x2=left + end - start,
            y2=y,
            stroke="#888",
            stroke_width=plan.rules.wire_diameter * 1000,
        )
        _strip_marks(strip, marks, left, y, start, end, total)
        if end < total:
            _el(
                strip,
                "text",
                CONTINUED,
                id=f"strip-continued-{r + 1}",
                x=left + end - start + 1.5,
                y=y + 1,
                font_family="sans-serif",
                font_size=2.5,
            )
        if r:
            _el(
                strip,
                "text",
                f"continued from row {r}: {start:.0f} mm from the mount end",
                id=f"strip-continues-{r + 1}",
                x=left,
                y=y + 12,
                font_family="sans-serif",
                font_size=2.2,
            )
    legend_y = strip_top + 8 + (rows - 1) * STRIP_PITCH + 14  # under the last row's labels
    legend_w = _sign_legend(strip_sheet, MARGIN, legend_y)
    row_end = left + min(total, STRIP_ROW) + (1.5 + text_width(CONTINUED, 2.5) if rows > 1 else 8)
    width = max(row_end, MARGIN + legend_w)
    return strip_sheet, width + MARGIN, legend_y + LEGEND_HEIGHT + MARGIN


def _strip_marks(
    strip: etree._Element,
    marks: list[tuple[float, str]],
    left: float,
    y: float,
    start: float,
    end: float,
    total: float,
) -> None:
    """The marks of one row of the strip: a tick, its label above, its distance below."""
    style = {"font_family": "sans-serif", "font_size": FONT}
    for pos, label in marks:
        tol = 0.05 + 1e-9  # marks are rounded to 0.1 mm
        if start - tol <= pos <= end + tol and not (abs(pos - end) <= tol and end < total):
            x = left + pos - start
            _el(strip, "line", x1=x, y1=y - 4, x2=x, y2=y + 4, stroke="#c00", stroke_width=0.4)
            text = {"M": "mount", "cut": "cut"}.get(label, label)
            _el(strip, "text", text, x=x, y=y - 5, text_anchor="middle", **style)
            if label not in ("M", "cut"):
                _el(
                    strip,
                    "text",
                    f"{pos:.1f}",
                    x=x,
                    y=y + 8,
                    text_anchor="middle",
                    font_family="sans-serif",
                    font_size=2.5,
                )


def _sign_legend(parent: etree._Element, x: float, y: float) -> float:
    """Which way a signed angle bends, drawn as a wire from its mount end with both turns;
    returns the legend's width [mm]."""
    g = _el(parent, "g", id="bend-sign-legend")
    cx, base, fork = x + 8.0, y + LEGEND_HEIGHT - 1.5, y + 4.5
    _el(g, "line", x1=cx, y1=base, x2=cx, y2=fork, stroke="#888", stroke_width=1.0)
    _el(
        g,
        "text",
        "mount end",
        x=cx - 1.2,
        y=base,
        text_anchor="end",
        font_family="sans-serif",
        font_size=1.8,
    )
    for side, label in ((-1, "+"), (1, "−")):
        tip = (cx + side * 5.0, y + 1.5)
        d = f"M{cx:.3f},{fork:.3f} L{tip[0]:.3f},{tip[1]:.3f}"
        _el(g, "path", d=d, stroke="#c00", stroke_width=0.5, fill="none")
        _el(
            g,
            "text",
            label,
            x=tip[0] + side * 1.8,
            y=tip[1] + 1.5,
            text_anchor="middle",
            font_family="sans-serif",
            font_size=FONT,
            font_weight="bold",
        )
    for k, line in enumerate(SIGN_LEGEND):
        _el(
            g,
            "text",
            line,
            id=f"bend-sign-{k + 1}",
            x=x + LEGEND_TEXT,
            y=y + 3.0 + k * 3.3,
            font_family="sans-serif",
            font_size=2.5,
        )
    return LEGEND_TEXT + max(text_width(line, 2.5) for line in SIGN_LEGEND)


def _stacked(upper: Sheet, lower: Sheet) -> Sheet:
    both = _group("sheet")
    both.append(upper[0])
    _el(both, "g", transform=f"translate(0,{upper[2]:.3f})").append(lower[0])
    return both, max(upper[1], lower[1]), upper[2] + lower[2]


def text_width(text: str, size: float) -> float:
    """Width [mm] of `text` at `size` [mm] in DejaVu Sans: the PDF's font and wider than the
    sans-serif a browser picks, so text placed by this measure fits in either."""
    with _FONT_LOCK:  # one shared font object: set_text, then read, from one thread at a time
        font = _font()
        font.set_text(text, 0.0)
        width = font.get_width_height()[0]
    return width / 64 * size / _EM  # 26.6 fixed point, at _EM px per em


_FONT_LOCK = threading.Lock()
_EM = 100.0  # the measuring font's size [px per em]; widths scale linearly with the size


@functools.cache
def _font() -> FT2Font:
    font = FT2Font(findfont(FontProperties(family="DejaVu Sans")))
    font.set_size(_EM, 72)  # 72 dpi: one point is one pixel
    return font


def fit_text(text: str, size: float, width: float, smallest: float = 1.5) -> tuple[str, float]:
    """`text` and a font size ≤ `size` that fit `width` [mm]: shrunk to `smallest`, then cut in
    the middle (…) so a long result name never runs into the scale bar."""
    w = text_width(text, size)
    if w <= width:
        return text, size
    size = max(smallest, size * width / w * 0.98)
    while text_width(text, size) > width and len(text) > 8:
        half = len(text) // 2
        text = text[: half - 1] + "…" + text[half + 2 :]
    return text, size


def _scale_bar(page: etree._Element, x: float, y: float) -> None:
    bar = _el(page, "g", id="scale-bar")
    _el(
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
        _el(bar, "line", x1=tx, y1=y - tick, x2=tx, y2=y, stroke="#000", stroke_width=0.3)
    _el(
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
    marks = _el(sheet, "g", id="alignment-marks")

    def mark(x: float, y: float, label: str) -> None:
        g = _el(marks, "g", class_="alignment-mark")
        _el(g, "circle", cx=x, cy=y, r=2.5, fill="none", stroke="#090", stroke_width=0.3)
        _el(g, "line", x1=x - 4, y1=y, x2=x + 4, y2=y, stroke="#090", stroke_width=0.3)
        _el(g, "line", x1=x, y1=y - 4, x2=x, y2=y + 4, stroke="#090", stroke_width=0.3)
        _el(
            g, "text", label, x=x + 3, y=y - 3, fill="#090", font_family="sans-serif", font_size=2.5
        )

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
    _el(
        _el(_el(root, "defs"), "clipPath", id="window"),
        "rect",
        x=x,
        y=win_y,
        width=win_w,
        height=win_h,
    )
    style = {"font_family": "sans-serif", "font_size": FONT}
    _el(root, "text", heading, id="page-number", x=x, y=PAGE_MARGIN + 3, **style)
    right = {"x": page_w - PAGE_MARGIN, "text_anchor": "end", "font_family": "sans-serif"}
    _el(root, "text", PRINT_SCALE, id="print-scale", y=PAGE_MARGIN + 3, font_size=3.0, **right)
    bar_y = page_h - PAGE_MARGIN - 6
    column = page_w - 2 * PAGE_MARGIN - SCALE_BAR_MM - FOOTER_GAP  # beside the bar
    text, size = fit_text(title, 2.5, column)
    _el(root, "text", text, id="title", y=bar_y, font_size=size, **right)
    text, size = fit_text(f"wire sha256 {sha256}", 1.8, column, smallest=1.2)
    _el(root, "text", text, id="wire-sha256", y=page_h - PAGE_MARGIN - 1.2, font_size=size, **right)
    if banner:
        _el(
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
        text, size = fit_text(TAPE_NOTE, 2.5, page_w - 2 * PAGE_MARGIN)
        _el(
            root,
            "text",
            text,
            id="tape-note",
            x=x,
            y=page_h - PAGE_MARGIN - FOOTER + 3,
            font_family="sans-serif",
            font_size=size,
        )
        _el(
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
    _scale_bar(root, x, bar_y)
    return root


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
    shape, strip = _sheets(plan, springback)
    if max(shape[1], strip[1]) <= win_w and shape[2] + strip[2] <= win_h:
        sheets = [("", _stacked(shape, strip))]
    else:
        sheets = [("shape", shape), ("marking strip", strip)]
    tiles = []
    for name, (sheet, width, height) in sheets:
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
        view = _el(root, "g", clip_path="url(#window)")
        moved = _el(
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
