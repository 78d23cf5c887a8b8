"""A 1:1 printable bending template (SVG): the bent wire, numbered bend marks, a marking strip.

The root's width/height are in millimetres and its viewBox has the same numbers, so one user
unit is one millimetre and the page prints at true size; the 50 mm scale bar checks the printer
did not "fit to page". The shape is drawn seen from above with the mount at the bottom, as in
the tool image, so a wire laid on the print must match it. Below it, the straight wire before
bending with a mark at every bend (developed lengths, from `bend_table`): mark the wire there,
then bend mark 1, 2, ... by the printed angles.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from lxml import etree

from toolstudio.fabricate.bend_table import bend_steps
from toolstudio.fabricate.rules import BendPlan

SVG_NS = "http://www.w3.org/2000/svg"
SCALE_BAR_MM = 50.0
MARGIN = 15.0  # [mm]
STRIP_ROW = 170.0  # the marking strip wraps here so the page fits A4 portrait width
FONT = 3.5  # [mm] ≈ 10 pt


def _el(
    parent: etree._Element, tag: str, text: str | None = None, **attrs: object
) -> etree._Element:
    e = etree.SubElement(parent, f"{{{SVG_NS}}}{tag}")
    for k, v in attrs.items():
        e.set(k.rstrip("_").replace("_", "-"), f"{v:.3f}" if isinstance(v, float) else str(v))
    if text is not None:
        e.text = text
    return e


def template_svg(plan: BendPlan, springback: float = 1.0, title: str = "") -> etree._ElementTree:
    mm = plan.fillet() * 1000
    corners = plan.points * 1000
    bends = plan.bends()
    steps = bend_steps(plan, springback)
    pad = 14.0  # room for the labels around the shape
    x0, y1 = mm[:, 0].min() - pad, mm[:, 1].max() + pad
    x1, y0 = mm[:, 0].max() + pad, min(mm[:, 1].min(), -plan.rules.mount_radius * 1000) - pad
    shape_w, shape_h = x1 - x0, y1 - y0
    total = plan.developed_length * 1000
    rows = max(1, math.ceil(total / STRIP_ROW))
    strip_w = min(total, STRIP_ROW)
    width = max(shape_w, strip_w + 20, SCALE_BAR_MM + 40) + 2 * MARGIN
    top = MARGIN + 8  # title line
    scale_y = top + shape_h + 10
    strip_top = scale_y + 16
    height = strip_top + rows * 22 + MARGIN

    root = etree.Element(f"{{{SVG_NS}}}svg", nsmap={None: SVG_NS})
    root.set("width", f"{width:.3f}mm")
    root.set("height", f"{height:.3f}mm")
    root.set("viewBox", f"0 0 {width:.3f} {height:.3f}")
    style = {"font_family": "sans-serif", "font_size": FONT}
    _el(
        root,
        "text",
        title or "toolstudio wire template - print at 100 % (actual size), check the 50 mm bar",
        x=MARGIN,
        y=MARGIN + 2,
        **style,
    )

    def xy(p: np.ndarray) -> tuple[float, float]:
        return float(p[0] - x0 + MARGIN), float(y1 - p[1] + top)

    shape = _el(root, "g", id="shape")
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

    bar = _el(root, "g", id="scale-bar")
    bx = MARGIN
    _el(
        bar,
        "line",
        id="scale-bar-line",
        x1=bx,
        y1=scale_y,
        x2=bx + SCALE_BAR_MM,
        y2=scale_y,
        stroke="#000",
        stroke_width=0.5,
    )
    for k in range(6):
        tx = bx + k * SCALE_BAR_MM / 5
        _el(
            bar,
            "line",
            x1=tx,
            y1=scale_y - (2.5 if k in (0, 5) else 1.5),
            x2=tx,
            y2=scale_y,
            stroke="#000",
            stroke_width=0.3,
        )
    _el(
        bar,
        "text",
        f"{SCALE_BAR_MM:.0f} mm: measure this bar; if it is not {SCALE_BAR_MM:.0f} mm, reprint at 100 %",
        x=bx + SCALE_BAR_MM + 4,
        y=scale_y + 1.2,
        **style,
    )

    strip = _el(root, "g", id="marking-strip")
    _el(
        strip,
        "text",
        f"straight wire before bending: cut {total:.1f} mm, mark from the mount end",
        x=MARGIN,
        y=strip_top - 2,
        **style,
    )
    marks = [(0.0, "M")] + [(s.mark_mm, s.step) for s in steps]
    for r in range(rows):
        y = strip_top + 8 + r * 22
        start = r * STRIP_ROW
        end = min(total, start + STRIP_ROW)
        _el(
            strip,
            "line",
            id=f"strip-row-{r + 1}",
            x1=MARGIN,
            y1=y,
            x2=MARGIN + end - start,
            y2=y,
            stroke="#888",
            stroke_width=plan.rules.wire_diameter * 1000,
        )
        for pos, label in marks:
            if start - 1e-9 <= pos <= end + 1e-9 and not (pos == end and end < total):
                x = MARGIN + pos - start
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
    return etree.ElementTree(root)


def write_template(
    path: str | Path, plan: BendPlan, springback: float = 1.0, title: str = ""
) -> Path:
    path = Path(path)
    template_svg(plan, springback, title).write(
        str(path), xml_declaration=True, encoding="utf-8", pretty_print=True
    )
    return path
