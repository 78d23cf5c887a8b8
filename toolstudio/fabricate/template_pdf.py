"""The template's SVG pages as one PDF (`template.pdf`), page for page and millimetre for millimetre.

Why a PDF beside the SVG: a browser prints an SVG at whatever scale its dialog defaults to, and
"100 %" is hard to find; every PDF viewer has "Actual size", and the PDF asks for it
(/ViewerPreferences /PrintScaling /None, the hint Acrobat and PDFium-based viewers read for the
dialog's default). The PDF is drawn from the very SVG trees that are written (the subset
`template_svg` uses: lines, M/L paths, circles, rectangles, text, translated groups and one
clip rectangle), so the two cannot drift apart. Each page's MediaBox is the paper in points
(1 mm = 72 / 25.4 pt), so a 100 mm scale bar is 283.46 pt long.

Drawn with matplotlib's PDF backend (a dependency already), not an SVG converter (cairosvg,
rsvg-convert), so a fresh install from pyproject produces it.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import matplotlib as mpl
from lxml import etree
from matplotlib.artist import Artist
from matplotlib.axes import Axes
from matplotlib.backends.backend_pdf import PdfPages
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Circle, Patch, Rectangle

PT_PER_MM = 72.0 / 25.4
PDF_SUBJECT = "print at 100 % (Actual size), not Fit to page: check the 100 mm bar on every page"
_NUMBER = re.compile(r"-?\d+(?:\.\d+)?")


def _local(tag: object) -> str:
    return str(tag).rsplit("}", 1)[-1]


def _num(e: etree._Element, key: str, default: float = 0.0) -> float:
    value = e.get(key)
    return default if value is None else float(_NUMBER.findall(value)[0])


def _stroke(e: etree._Element) -> dict:
    """Line colour, width [pt] and dashes [pt] of an SVG element, for a matplotlib artist."""
    out: dict = {
        "color": e.get("stroke", "#000"),
        "linewidth": _num(e, "stroke-width", 1.0) * PT_PER_MM,
    }
    dash = e.get("stroke-dasharray")
    if dash:
        on_off = [float(v) * PT_PER_MM for v in _NUMBER.findall(dash)]
        out["linestyle"] = (0.0, tuple(on_off))
    return out


def _artists(
    e: etree._Element, dx: float, dy: float
) -> Iterator[tuple[Line2D | Patch | dict, bool]]:
    """The element's matplotlib artists (text as a dict of ax.text arguments), each with
    whether it is drawn at all (fill and stroke "none" draws nothing)."""
    tag = _local(e.tag)
    if tag == "line":
        xs = [_num(e, "x1") + dx, _num(e, "x2") + dx]
        ys = [_num(e, "y1") + dy, _num(e, "y2") + dy]
        yield Line2D(xs, ys, solid_capstyle="butt", dash_capstyle="butt", **_stroke(e)), True
    elif tag == "path":
        pts = [[float(v) for v in _NUMBER.findall(p)] for p in re.split(r"[ML]", e.get("d", ""))]
        xy = [(p[0] + dx, p[1] + dy) for p in pts if len(p) == 2]
        join = e.get("stroke-linejoin", "miter")
        yield (
            Line2D(
                [p[0] for p in xy],
                [p[1] for p in xy],
                solid_joinstyle=join,
                solid_capstyle="butt",
                **_stroke(e),
            ),
            True,
        )
    elif tag in ("circle", "rect"):
        fill = e.get("fill", "#000")
        style = _stroke(e) if e.get("stroke") else {"linewidth": 0.0}
        edge = style.pop("color", "none")
        common = {"facecolor": "none" if fill == "none" else fill, "edgecolor": edge, **style}
        if tag == "circle":
            shape: Patch = Circle((_num(e, "cx") + dx, _num(e, "cy") + dy), _num(e, "r"), **common)
        else:
            xy0 = (_num(e, "x") + dx, _num(e, "y") + dy)
            shape = Rectangle(xy0, _num(e, "width"), _num(e, "height"), **common)
        yield shape, fill != "none" or edge != "none"
    elif tag == "text" and e.text:
        yield (
            {
                "x": _num(e, "x") + dx,
                "y": _num(e, "y") + dy,
                "s": e.text,
                "fontsize": _num(e, "font-size", 3.5) * PT_PER_MM,
                "color": e.get("fill", "#000"),
                "fontweight": e.get("font-weight", "normal"),
                "ha": {"middle": "center", "end": "right"}.get(e.get("text-anchor", ""), "left"),
                "va": "baseline",
            },
            True,
        )


def _draw(ax: Axes, e: etree._Element, dx: float, dy: float, clip: Rectangle | None) -> None:
    """Draw `e` and its children, translated by (dx, dy) [mm], clipped to `clip`."""
    tag = _local(e.tag)
    if tag in ("defs", "clipPath"):
        return
    if tag == "g":
        move = (
            _NUMBER.findall(e.get("transform", "")) if "translate" in e.get("transform", "") else []
        )
        if move:
            dx, dy = dx + float(move[0]), dy + float(move[1] if len(move) > 1 else 0.0)
        if e.get("clip-path"):
            clip = _clip_rect(e, ax)
        for child in e:
            _draw(ax, child, dx, dy, clip)
        return
    for artist, visible in _artists(e, dx, dy):
        if not visible:
            continue
        drawn: Artist
        if isinstance(artist, dict):
            drawn = ax.text(clip_on=clip is not None, **artist)
        elif isinstance(artist, Line2D):
            drawn = ax.add_line(artist)
        else:
            drawn = ax.add_patch(artist)
        if clip is not None:
            drawn.set_clip_path(clip)


def _clip_rect(g: etree._Element, ax: Axes) -> Rectangle:
    """The page's clip rectangle (`url(#id)` in its <defs>), in the page's millimetres."""
    ref = re.findall(r"#([\w-]+)", g.get("clip-path", ""))
    root = g.getroottree().getroot()
    rect = root.find(f".//{{*}}clipPath[@id='{ref[0]}']/{{*}}rect") if ref else None
    if rect is None:
        raise ValueError(f"the template's clip path {g.get('clip-path')} is not a rectangle")
    x, y, w, h = (_num(rect, k) for k in ("x", "y", "width", "height"))
    return Rectangle((x, y), w, h, transform=ax.transData, facecolor="none", edgecolor="none")


def _page_figure(root: etree._Element) -> Figure:
    """One page: a figure the size of the paper, its axes the page in millimetres (y down)."""
    w, h = _num(root, "width"), _num(root, "height")
    fig = Figure(figsize=(w / 25.4, h / 25.4))
    ax = fig.add_axes((0.0, 0.0, 1.0, 1.0))
    ax.set_xlim(0.0, w)
    ax.set_ylim(h, 0.0)
    ax.set_axis_off()
    for child in root:
        _draw(ax, child, 0.0, 0.0, None)
    return fig


@contextmanager
def _pdf_style() -> Iterator[None]:
    """Dashes in points (not multiples of the line width, as SVG's); text in Type 3 fonts of
    the used glyphs only: Type 42 (whole TrueType subsets through fontTools) took 4 s of a
    studio run's write, Type 3 a fifth of a second."""
    with mpl.rc_context(
        {"lines.scale_dashes": False, "pdf.fonttype": 3, "font.family": "sans-serif"}
    ):
        yield


def write_template_pdf(path: str | Path, pages: list[etree._ElementTree], title: str) -> Path:
    """All pages into one PDF at true size, asking the print dialog for actual size."""
    path = Path(path)
    with _pdf_style(), PdfPages(path, metadata={"Title": title, "Subject": PDF_SUBJECT}) as pdf:
        for page in pages:
            pdf.savefig(_page_figure(page.getroot()))
    _ask_for_actual_size(path)
    return path


def _ask_for_actual_size(path: Path) -> None:
    """Append an incremental update (PDF 1.7, 7.5.6) whose catalog adds /ViewerPreferences
    << /PrintScaling /None >>: the print dialog then defaults to actual size."""
    data = path.read_bytes()
    root = re.findall(rb"/Root (\d+) 0 R", data)[-1]
    head = data.find(b"\n" + root + b" 0 obj")
    end = data.find(b"endobj", head)
    catalog = data[head:end].split(b"obj", 1)[-1].strip() if head >= 0 <= end else b""
    if not (catalog.startswith(b"<<") and catalog.endswith(b">>")):
        raise ValueError(f"{path}: cannot find the PDF's catalog")
    size = re.findall(rb"/Size (\d+)", data)[-1]
    xref = re.findall(rb"startxref\s+(\d+)", data)[-1]
    # its last >> closes it: what it holds (nested dictionaries too) stays as it was
    catalog = catalog[:-2].rstrip() + b" /ViewerPreferences << /PrintScaling /None >> >>"
    offset = len(data)
    body = root + b" 0 obj\n" + catalog + b"\nendobj\n"
    # the free list's head (object 0) first, as readers expect, then the new catalog
    table = b"xref\n0 1\n0000000000 65535 f \n" + root + b" 1\n"
    table += f"{offset:010d} 00000 n \n".encode()
    info = re.findall(rb"/Info (\d+ 0 R)", data)
    extra = b" /Info " + info[-1] if info else b""
    trailer = (
        b"trailer\n<< /Size "
        + size
        + b" /Root "
        + root
        + b" 0 R"
        + extra
        + b" /Prev "
        + xref
        + b" >>\n"
        b"startxref\n" + str(offset + len(body)).encode() + b"\n%%EOF\n"
    )
    path.write_bytes(data + body + table + trailer)
