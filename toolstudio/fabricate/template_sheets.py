"""The drawings a template is printed from: the bent shape and the marking strip, at 1:1.

The shape is the bent wire seen from above with the mount at the bottom, as in the tool image,
so a wire laid on the print must match it; the strip is the straight wire before bending with a
mark at every bend (developed lengths, from `bend_table`), wrapped into rows that say where they
go on, and a legend of which way + and − bend. `template_svg` lays them out on pages.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from lxml import etree

from toolstudio.fabricate.bend_table import bend_steps
from toolstudio.fabricate.rules import BendPlan
from toolstudio.fabricate.svg import FONT, Sheet, el, group, text_width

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


def sheets(plan: BendPlan, springback: float) -> tuple[Sheet, Sheet]:
    """The bent shape and the marking strip, each drawn at 1:1 with its size [mm]."""
    mm = plan.fillet() * 1000
    steps = bend_steps(plan, springback)
    pad, pad_x = 14.0, 24.0  # room for the labels around the shape (angles stand beside it)
    x0, y1 = mm[:, 0].min() - pad_x, mm[:, 1].max() + pad
    x1 = max(mm[:, 0].max(), plan.rules.mount_radius * 1000 + 25.0) + pad_x  # "MOUNT END"
    y0 = min(mm[:, 1].min(), -plan.rules.mount_radius * 1000) - 6.0  # mount circle + label
    shape_w, shape_h = x1 - x0, y1 - y0

    def xy(p: np.ndarray) -> tuple[float, float]:
        return float(p[0] - x0 + MARGIN), float(y1 - p[1] + MARGIN)

    sheet = group("shape-sheet")
    shape = el(sheet, "g", id="shape")
    _wire_paths(shape, plan, xy)
    _mount(shape, plan, xy)
    _bend_labels(shape, plan, steps, xy)
    return (sheet, shape_w + 2 * MARGIN, shape_h + 2 * MARGIN), _strip_sheet(plan, steps)


Place = Callable[[np.ndarray], tuple[float, float]]  # a point [mm] of the plan to the sheet's


def _wire_paths(shape: etree._Element, plan: BendPlan, xy: Place) -> None:
    """The wire as bent (its width and centreline) over the designed polyline, dashed."""

    def path(points: np.ndarray) -> str:
        return " ".join(
            ("M" if i == 0 else "L") + "{:.3f},{:.3f}".format(*xy(p)) for i, p in enumerate(points)
        )

    d = path(plan.fillet() * 1000)
    el(
        shape,
        "path",
        id="wire",
        d=d,
        fill="none",
        stroke="#888",
        stroke_width=plan.rules.wire_diameter * 1000,
        stroke_linejoin="round",
    )
    el(shape, "path", id="wire-centreline", d=d, fill="none", stroke="#000", stroke_width=0.3)
    el(
        shape,
        "path",
        id="design",
        d=path(plan.points * 1000),
        fill="none",
        stroke="#39f",
        stroke_width=0.2,
        stroke_dasharray="1,1",
    )


def _mount(shape: etree._Element, plan: BendPlan, xy: Place) -> None:
    """The mount's circle and its "MOUNT END" label: where the wire is held."""
    mount = el(shape, "g", id="mount")
    mx, my = xy(np.zeros(2))
    el(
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
    el(
        mount,
        "text",
        "MOUNT END",
        x=mx + plan.rules.mount_radius * 1000 + 1.5,
        y=my + 4,
        fill="#c00",
        font_family="sans-serif",
        font_size=FONT,
    )


def _bend_labels(shape: etree._Element, plan: BendPlan, steps: list, xy: Place) -> None:
    """At every bend a tick across the wire, its number in a circle and its signed angle."""
    style = {"font_family": "sans-serif", "font_size": FONT}
    r_c = plan.rules.centre_radius * 1000
    for b, step in zip(plan.bends(), steps, strict=False):
        c, p = np.asarray(b.centre) * 1000, np.asarray(b.corner) * 1000
        n = (p - c) / max(np.linalg.norm(p - c), 1e-9)
        mid = c + r_c * n
        g = el(shape, "g", id=f"bend-{b.index}", class_="bend")
        a, e = xy(mid - 2.5 * n), xy(mid + 2.5 * n)
        el(g, "line", x1=a[0], y1=a[1], x2=e[0], y2=e[1], stroke="#c00", stroke_width=0.5)
        lx, ly = xy(mid + 8.0 * n)
        el(g, "circle", cx=lx, cy=ly, r=2.6, fill="none", stroke="#c00", stroke_width=0.3)
        el(g, "text", str(b.index), x=lx, y=ly + 1.2, text_anchor="middle", **style)
        el(
            g,
            "text",
            f"{step.angle_deg:+.0f}°",
            x=lx + 3.5 * (1 if n[0] >= 0 else -1),
            y=ly + 5.5,
            text_anchor="start" if n[0] >= 0 else "end",
            **style,
        )


def _strip_sheet(plan: BendPlan, steps: list) -> Sheet:
    """The straight wire with a mark at every bend, wrapped into rows of STRIP_ROW: a row that
    goes on says "continued" at its end and the next one where it takes over (a person reading
    row 2 as a new wire would mark it from the wrong end), then the legend of the bend sign."""
    total = plan.developed_length * 1000
    rows = max(1, math.ceil(total / STRIP_ROW))
    style = {"font_family": "sans-serif", "font_size": FONT}
    strip_top = MARGIN + 10
    strip_sheet = group("strip-sheet")
    strip = el(strip_sheet, "g", id="marking-strip")
    el(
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
        _strip_row(strip, plan, marks, r, strip_top + 8 + r * STRIP_PITCH, left)
    legend_y = strip_top + 8 + (rows - 1) * STRIP_PITCH + 14  # under the last row's labels
    legend_w = _sign_legend(strip_sheet, MARGIN, legend_y)
    row_end = left + min(total, STRIP_ROW) + (1.5 + text_width(CONTINUED, 2.5) if rows > 1 else 8)
    width = max(row_end, MARGIN + legend_w)
    return strip_sheet, width + MARGIN, legend_y + LEGEND_HEIGHT + MARGIN


def _strip_row(
    strip: etree._Element,
    plan: BendPlan,
    marks: list[tuple[float, str]],
    r: int,
    y: float,
    left: float,
) -> None:
    """Row r of the strip: the wire from r·STRIP_ROW on, its marks, and where it goes on."""
    total = plan.developed_length * 1000
    start = r * STRIP_ROW
    end = min(total, start + STRIP_ROW)
    el(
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
        el(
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
        el(
            strip,
            "text",
            f"continued from row {r}: {start:.0f} mm from the mount end",
            id=f"strip-continues-{r + 1}",
            x=left,
            y=y + 12,
            font_family="sans-serif",
            font_size=2.2,
        )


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
            el(strip, "line", x1=x, y1=y - 4, x2=x, y2=y + 4, stroke="#c00", stroke_width=0.4)
            text = {"M": "mount", "cut": "cut"}.get(label, label)
            el(strip, "text", text, x=x, y=y - 5, text_anchor="middle", **style)
            if label not in ("M", "cut"):
                el(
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
    g = el(parent, "g", id="bend-sign-legend")
    cx, base, fork = x + 8.0, y + LEGEND_HEIGHT - 1.5, y + 4.5
    el(g, "line", x1=cx, y1=base, x2=cx, y2=fork, stroke="#888", stroke_width=1.0)
    el(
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
        el(g, "path", d=d, stroke="#c00", stroke_width=0.5, fill="none")
        el(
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
        el(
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


def stacked(upper: Sheet, lower: Sheet) -> Sheet:
    both = group("sheet")
    both.append(upper[0])
    el(both, "g", transform=f"translate(0,{upper[2]:.3f})").append(lower[0])
    return both, max(upper[1], lower[1]), upper[2] + lower[2]
