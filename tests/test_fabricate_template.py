"""The 1:1 template on paper: A4 and US Letter pages, tiled with alignment marks when it must be."""

from __future__ import annotations

import itertools
import re
import shutil
import subprocess
import zlib
from pathlib import Path

import numpy as np
import pytest
from fabricate_fixtures import KNOWN, LARGE, RULES
from lxml import etree

from toolstudio.fabricate import BendPlan, FabricationError
from toolstudio.fabricate.svg import text_width
from toolstudio.fabricate.template_pdf import write_template_pdf
from toolstudio.fabricate.template_svg import (
    OVERLAP,
    PAPERS,
    SCALE_BAR_MM,
    template_pages,
    write_template_pages,
)

SVG = "{http://www.w3.org/2000/svg}"
RSVG = shutil.which("rsvg-convert")


def tile_geometry(root: etree._Element) -> tuple[np.ndarray, np.ndarray]:
    """(offset sheet → page, window [x0, y0, x1, y1] on the page) of one page."""
    tile = root.find(f".//{SVG}g[@id='tile']")
    offset = np.array([float(v) for v in re.findall(r"-?[\d.]+", tile.get("transform"))])
    rect = root.find(f".//{SVG}clipPath/{SVG}rect")
    x, y, w, h = (float(rect.get(k)) for k in ("x", "y", "width", "height"))
    return offset, np.array([x, y, x + w, y + h])


def wire_points(root: etree._Element) -> np.ndarray:
    d = root.find(f".//{SVG}path[@id='wire-centreline']").get("d")
    return np.array([[float(v) for v in p[1:].split(",")] for p in d.split()])


@pytest.mark.parametrize("paper", list(PAPERS))
@pytest.mark.parametrize("name", ["L", "S", "bent", "diagonal"])
def test_every_page_is_the_paper_and_the_pages_cover_the_drawing(paper: str, name: str) -> None:
    corners = KNOWN[name][0] if name in KNOWN else LARGE[name]
    plan = BendPlan(corners, RULES)
    pages = [p.getroot() for p in template_pages(plan, paper=paper)]
    w, h = PAPERS[paper]
    for k, root in enumerate(pages, start=1):
        assert root.get("width") == f"{w:.3f}mm" and root.get("height") == f"{h:.3f}mm"
        assert [float(v) for v in root.get("viewBox").split()] == [0, 0, w, h]
        number = root.find(f".//{SVG}text[@id='page-number']").text
        assert number.startswith(f"page {k} of {len(pages)}")
        bar = root.find(f".//{SVG}line[@id='scale-bar-line']")
        assert float(bar.get("x2")) - float(bar.get("x1")) == pytest.approx(SCALE_BAR_MM)
        _, window = tile_geometry(root)
        assert window[0] >= 10 and window[1] >= 10 and window[2] <= w - 10 and window[3] <= h - 10
    # Every point of the wire is printed on some page (in that page's window).
    shape_pages = [r for r in pages if r.find(f".//{SVG}path[@id='wire-centreline']") is not None]
    points = wire_points(shape_pages[0])  # sheet coordinates, the same on every page
    seen = np.zeros(len(points), bool)
    for root in shape_pages:
        offset, window = tile_geometry(root)
        on_page = points + offset
        seen |= np.all((on_page >= window[:2]) & (on_page <= window[2:]), axis=1)
    assert seen.all()
    marks = shape_pages[0].findall(f".//{SVG}g[@class='alignment-mark']")
    assert (len(shape_pages) > 1) == bool(marks)
    # Each alignment mark lies in the overlap of two pages, so both print it at the same spot
    # of the drawing: laying one over the other aligns the pages.
    for mark in marks:
        circle = mark.find(f"{SVG}circle")
        at = np.array([float(circle.get("cx")), float(circle.get("cy"))])
        showing = 0
        for root in shape_pages:
            offset, window = tile_geometry(root)
            p = at + offset
            showing += bool(np.all(p - 2.5 >= window[:2]) and np.all(p + 2.5 <= window[2:]))
        assert showing >= 2


def test_a_long_wire_is_tiled_with_overlapping_numbered_pages() -> None:
    plan = BendPlan(LARGE["diagonal"], RULES)  # a 290 mm diagonal: wider and taller than A4
    pages = [p.getroot() for p in template_pages(plan, paper="a4")]
    headings = [r.find(f".//{SVG}text[@id='page-number']").text for r in pages]
    assert headings[0] == "page 1 of 5 (shape, row 1 of 2, column 1 of 2)"
    assert headings[-1] == "page 5 of 5 (marking strip)"
    offsets = [tile_geometry(r)[0] for r in pages[:4]]
    _, window = tile_geometry(pages[0])
    step = (offsets[0] - offsets[1])[0]
    assert window[2] - window[0] - step == pytest.approx(OVERLAP)  # neighbours overlap


def test_letter_and_refused_paper() -> None:
    plan = BendPlan(KNOWN["L"][0], RULES)
    [root] = [p.getroot() for p in template_pages(plan, paper="letter")]  # fits one page
    assert root.get("width") == "215.900mm"
    assert root.find(f".//{SVG}g[@id='marking-strip']") is not None
    with pytest.raises(FabricationError, match="paper"):
        template_pages(plan, paper="a3")


def test_stale_pages_of_a_longer_template_are_removed(tmp_path: Path) -> None:
    path = tmp_path / "template.svg"
    long = write_template_pages(path, BendPlan(LARGE["diagonal"], RULES))
    assert [p.name for p in long][:2] == ["template.svg", "template-2.svg"] and len(long) == 5
    short = write_template_pages(path, BendPlan(KNOWN["L"][0], RULES))
    assert short == [path] and sorted(p.name for p in tmp_path.iterdir()) == ["template.svg"]


@pytest.mark.skipif(RSVG is None, reason="rsvg-convert is not installed (Debian: librsvg2-bin)")
def test_a_renderer_prints_the_scale_bar_at_100_mm(tmp_path: Path) -> None:
    [page, _] = write_template_pages(tmp_path / "t.svg", BendPlan(KNOWN["S"][0], RULES))
    png = tmp_path / "t.png"
    subprocess.run(
        [RSVG, "-d", "254", "-p", "254", "-b", "white", str(page), "-o", str(png)], check=True
    )
    import cv2

    img = cv2.imread(str(png), cv2.IMREAD_GRAYSCALE)
    assert img.shape == (2970, 2100)  # A4 at 10 px/mm
    bar = etree.parse(str(page)).getroot().find(f".//{SVG}line[@id='scale-bar-line']")
    x1, x2 = float(bar.get("x1")), float(bar.get("x2"))
    around = round(x1 * 10) - 80  # 8 mm either side of the bar: nothing else is drawn there
    row = img[round(float(bar.get("y1")) * 10), around : round(x2 * 10) + 80]
    dark = np.flatnonzero(row < 128)
    assert dark.max() - dark.min() == pytest.approx(SCALE_BAR_MM * 10, abs=8)


def test_the_marking_strip_ends_with_the_cut_mark() -> None:
    plan = BendPlan(LARGE["bent"], RULES)  # 286.49 mm, its cut mark rounded up to 286.5
    strip = template_pages(plan)[-1].getroot().find(f".//{SVG}g[@id='marking-strip']")
    labels = [t.text for t in strip.iter(f"{SVG}text")]
    assert labels.count("cut") == 1 and labels.count("mount") == 1 and "1" in labels


PT = 72.0 / 25.4  # points per millimetre


def pdf_pages(pdf: bytes) -> list[tuple[list[float], bytes]]:
    """Each page's MediaBox [pt] and decompressed content, read straight from the file."""
    objects = {int(m[1]): m[2] for m in re.finditer(rb"(?s)\n(\d+) 0 obj\s*(.*?)\s*endobj", pdf)}
    pages = []
    for body in objects.values():
        if not re.search(rb"/Type /Page\b", body):
            continue
        box = [float(v) for v in re.search(rb"/MediaBox \[([^\]]*)\]", body)[1].split()]
        ref = int(re.search(rb"/Contents (\d+) 0 R", body)[1])
        stream = re.search(rb"(?s)stream\r?\n(.*?)\r?\nendstream", objects[ref])[1]
        pages.append((box, zlib.decompress(stream)))
    return pages


def horizontal_segments(content: bytes) -> list[tuple[float, float, float]]:
    """(x0, x1, y) [pt] of every straight horizontal `m ... l` segment drawn on a page."""
    pairs = re.findall(rb"([\d.]+) ([\d.]+) m\s+([\d.]+) ([\d.]+) l\s", content)
    return [
        (float(x0), float(x1), float(y0))
        for x0, y0, x1, y1 in pairs
        if abs(float(y0) - float(y1)) < 1e-6
    ]


@pytest.mark.parametrize(("paper", "name"), [("a4", "S"), ("letter", "L")])
def test_the_pdf_is_the_pages_at_true_size(tmp_path: Path, paper: str, name: str) -> None:
    pages = template_pages(BendPlan(KNOWN[name][0], RULES), paper=paper)
    path = write_template_pdf(tmp_path / "template.pdf", pages, "t")
    pdf = path.read_bytes()
    w, h = PAPERS[paper]
    read = pdf_pages(pdf)
    assert len(read) == len(pages)
    bar = pages[0].getroot().find(f".//{SVG}line[@id='scale-bar-line']")
    x1, y = float(bar.get("x1")), float(bar.get("y1"))
    for box, content in read:
        assert box == pytest.approx([0, 0, w * PT, h * PT], abs=1e-3)  # A4: 595.28 × 841.89
        # The 100 mm bar is 283.46 pt long, where the SVG puts it (PDF y runs up).
        bars = [s for s in horizontal_segments(content) if s[0] == pytest.approx(x1 * PT)]
        assert any(
            x_end - x0 == pytest.approx(283.4646, abs=0.01) and yb == pytest.approx((h - y) * PT)
            for x0, x_end, yb in bars
        )
    # Print dialogs default to actual size, and the file says how to print it.
    assert b"/ViewerPreferences << /PrintScaling /None >>" in pdf
    assert b"/Subject (print at 100 % \\(Actual size\\)" in pdf
    assert pdf.rstrip().endswith(b"%%EOF")
    for at in re.findall(rb"startxref\s+(\d+)", pdf):  # each cross-reference table is where
        assert pdf[int(at) :].startswith(b"xref")  # its trailer says, and its entries too
    for section in re.findall(rb"(?s)(?<!start)xref\n(.*?)trailer", pdf):
        lines, k = section.split(b"\n"), 0
        while k < len(lines) and lines[k]:
            first, count = (int(v) for v in lines[k].split())
            for n, entry in enumerate(lines[k + 1 : k + 1 + count], start=first):
                if entry.endswith(b"n "):
                    assert pdf[int(entry[:10]) :].startswith(f"{n} 0 obj".encode())
            k += 1 + count
    scale = pages[0].getroot().find(f".//{SVG}text[@id='print-scale']").text
    assert "100 %" in scale and "actual size" in scale


def text_box(e: etree._Element) -> tuple[float, float, float, float]:
    """[x0, y0, x1, y1] of an SVG text in DejaVu Sans (wider than a browser's sans-serif)."""
    size, x, y = float(e.get("font-size")), float(e.get("x")), float(e.get("y"))
    width = text_width(e.text, size)
    x0 = {"end": x - width, "middle": x - width / 2}.get(e.get("text-anchor", ""), x)
    return x0, y - 0.8 * size, x0 + width, y + 0.25 * size


def group_box(g: etree._Element) -> tuple[float, float, float, float]:
    boxes = [text_box(t) for t in g.iter(f"{SVG}text")]
    for line in g.iter(f"{SVG}line"):
        xs, ys = (
            [float(line.get(k)) for k in ("x1", "x2")],
            [float(line.get(k)) for k in ("y1", "y2")],
        )
        boxes.append((min(xs), min(ys), max(xs), max(ys)))
    a = np.array(boxes)
    return a[:, 0].min(), a[:, 1].min(), a[:, 2].max(), a[:, 3].max()


def overlap(a: tuple, b: tuple) -> bool:
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


@pytest.mark.parametrize("paper", list(PAPERS))
def test_header_and_footer_are_clear_of_the_scale_bar_and_each_other(paper: str) -> None:
    long_title = "toolstudio wire for push-away-seed-14-with-a-long-name (both, toolstudio) - print"
    plan = BendPlan(LARGE["diagonal"], RULES)  # tiled: the taping note is in the footer too
    root = template_pages(plan, title=long_title, paper=paper, banner="success: 9 of 10")[0]
    root = root.getroot()
    w, h = PAPERS[paper]
    boxes = {"scale bar": group_box(root.find(f".//{SVG}g[@id='scale-bar']"))}
    for key in ("page-number", "print-scale", "title", "wire-sha256", "tape-note", "verdict"):
        boxes[key] = text_box(root.find(f".//{SVG}text[@id='{key}']"))
    for a, b in itertools.combinations(boxes, 2):
        assert not overlap(boxes[a], boxes[b]), (a, b, boxes[a], boxes[b])
    for key, (x0, y0, x1, y1) in boxes.items():  # on the paper, inside its margins
        assert x0 >= 10 and y0 >= 10 and x1 <= w - 10 and y1 <= h - 10, key
    _, window = tile_geometry(root)
    for key in ("scale bar", "title", "wire-sha256", "tape-note"):
        assert boxes[key][1] >= window[3], key  # below the drawing's window
    full = root.find(f".//{SVG}text[@id='wire-sha256']").text
    assert full == f"wire sha256 {plan.sha256}"  # shrunk to fit, never cut


def strip_of(plan: BendPlan) -> etree._Element:
    return template_pages(plan)[-1].getroot().find(f".//{SVG}g[@id='strip-sheet']")


def test_a_wrapped_strip_says_continued_and_the_legend_gives_the_sign() -> None:
    plan = BendPlan(LARGE["bent"], RULES)  # 286 mm: two rows of the marking strip
    strip = strip_of(plan)
    row1 = strip.find(f".//{SVG}line[@id='strip-row-1']")
    cont = strip.find(f".//{SVG}text[@id='strip-continued-1']")
    assert "continued" in cont.text and float(cont.get("x")) > float(row1.get("x2"))
    assert float(cont.get("y")) == pytest.approx(float(row1.get("y1")), abs=2)
    taken_up = strip.find(f".//{SVG}text[@id='strip-continues-2']").text
    assert taken_up.startswith("continued from row 1: 150 mm")
    assert strip.find(f".//{SVG}text[@id='strip-continued-2']") is None  # the last row ends
    short = strip_of(BendPlan(np.array([[0.0, 0.0], [0.0, 0.12]]), RULES))  # 120 mm: one row
    assert not [t for t in short.iter(f"{SVG}text") if "continued" in (t.text or "")]
    # The legend's words match the drawing: bend 1 of the S is +60° and, as drawn (y down on
    # the page), the wire turns left there, bend 2 (−60°) right.
    legend = " ".join(
        t.text for t in strip.iter(f"{SVG}text") if t.get("id", "").startswith("bend-sign")
    )
    assert "+ (e.g. +60°): the free end turns LEFT" in legend
    assert "− (e.g. -60°): the free end turns RIGHT" in legend
    s = BendPlan(KNOWN["S"][0], RULES)
    drawn = wire_points(template_pages(s)[0].getroot())
    corners = s.points * 1000 * [1, -1]  # the page's axes: y down
    d = np.diff(corners, axis=0)
    turn = np.sign(d[:-1, 0] * d[1:, 1] - d[:-1, 1] * d[1:, 0])  # on the page, < 0 is a left turn
    assert list(turn) == [-1, 1] and list(np.sign(s.angles)) == [1, -1]
    assert np.ptp(drawn[:, 1]) == pytest.approx(np.ptp(corners[:, 1]), abs=30)  # same picture
