"""The SVG pieces every template page is drawn with: elements in millimetres and measured text.

Text is placed by its measured width in the PDF's font (DejaVu Sans), so a label that fits here
fits in a browser's sans-serif too, and none runs into the drawing or the scale bar.
"""

from __future__ import annotations

import functools
import threading

from lxml import etree
from matplotlib.font_manager import FontProperties, findfont
from matplotlib.ft2font import FT2Font

SVG_NS = "http://www.w3.org/2000/svg"
FONT = 3.5  # [mm] ≈ 10 pt


def el(
    parent: etree._Element, tag: str, text: str | None = None, **attrs: object
) -> etree._Element:
    e = etree.SubElement(parent, f"{{{SVG_NS}}}{tag}")
    for k, v in attrs.items():
        e.set(k.rstrip("_").replace("_", "-"), f"{v:.3f}" if isinstance(v, float) else str(v))
    if text is not None:
        e.text = text
    return e


Sheet = tuple[etree._Element, float, float]  # a drawing (`<g>`, origin top left), width, height


def group(name: str) -> etree._Element:
    g = etree.Element(f"{{{SVG_NS}}}g", nsmap={None: SVG_NS})
    g.set("id", name)
    return g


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
