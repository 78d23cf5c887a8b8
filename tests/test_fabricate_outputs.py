"""Fabrication outputs: bending guide mesh, 1:1 SVG template, bend table, `toolstudio fabricate`."""

from __future__ import annotations

import csv
import json
import math
import re
import shutil
import subprocess
import zipfile
from pathlib import Path

import numpy as np
import pytest
import shapely
import trimesh
from fabricate_fixtures import KNOWN, RIG, RULES, inside, write_result
from lxml import etree
from readme_check import assert_self_describing
from shapely.geometry import LineString, Point

from toolstudio.cli import main
from toolstudio.fabricate import OUTPUTS, BendPlan, FabricationError
from toolstudio.fabricate.bend_table import bend_steps, write_bend_table
from toolstudio.fabricate.guide_mesh import GuideConfig, SliceSettings, build_guide, write_guide
from toolstudio.fabricate.template_svg import SCALE_BAR_MM, template_pages
from toolstudio.wire import Wire, rasterize

PLANS = {name: BendPlan(corners, RULES) for name, (corners, _) in KNOWN.items()}


@pytest.mark.parametrize("name", ["L", "hook", "S"])
def test_guide_is_a_printable_solid_with_the_wire_in_its_groove(name: str) -> None:
    plan = PLANS[name]
    cfg = GuideConfig()
    guide = build_guide(plan, cfg)
    mesh = guide.mesh
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
    # Its volume is the plate minus the groove plus the pegs (the regions it was built from).
    pegs = sum(math.pi * r * r * cfg.peg_height for _, _, r in guide.pegs)
    expected = guide.plate.area * guide.thickness - guide.groove.area * guide.groove_depth + pegs
    assert mesh.volume == pytest.approx(expected, rel=0.02)

    line = LineString(guide.centreline)
    z_wire = guide.thickness - guide.groove_depth / 2  # the wire's axis, flush-mounted
    s = np.linspace(0.0, line.length, 60)
    centre = np.array([line.interpolate(v).coords[0] for v in s])
    assert not inside(mesh, np.c_[centre, np.full(len(s), z_wire)]).any()
    # Just beside the groove walls, on both sides, there is material (where no other pass of
    # the groove is near); the groove is the wire's width plus the clearance.
    half = RULES.wire_diameter * 1000 / 2 + cfg.clearance
    tangent = np.gradient(centre, axis=0)
    normal = np.c_[-tangent[:, 1], tangent[:, 0]] / np.linalg.norm(tangent, axis=1)[:, None]
    for side in (-1, 1):
        beside = centre + side * (half + 0.6) * normal
        far = np.array([line.distance(Point(p)) > half + 0.3 for p in beside])
        assert far.sum() > 40
        assert inside(mesh, np.c_[beside[far], np.full(far.sum(), z_wire)]).all()
    # A peg on the inner side of every bend, standing above the plate.
    assert len(guide.pegs) == len(plan.angles)
    for b, (x, y, r) in zip(plan.bends(), guide.pegs, strict=True):
        corner = np.asarray(b.corner) * 1000
        assert np.linalg.norm(np.array([x, y]) - corner) > r  # inside the bend, not on it
        assert inside(mesh, [[x, y, guide.thickness + cfg.peg_height / 2]]).all()
        assert line.distance(Point(x, y)) >= r + half - 1e-6  # the peg leaves room for the wire
    # The mount end is marked by an engraved arrow next to the groove start.
    mark = np.asarray(guide.mount_mark.centroid.coords[0])
    assert not inside(mesh, [[*mark, guide.thickness - cfg.mark_depth / 2]]).any()
    assert inside(mesh, [[*mark, guide.thickness - cfg.mark_depth - 0.5]]).all()


def test_guide_walls_are_never_thinner_than_printable() -> None:
    # The tip comes back alongside the shaft 4.5 mm away: between the two passes of the groove
    # (3.5 mm wide each) only a 1.0 mm wall would stand, thinner than a printer makes well.
    corners = np.array(
        [[0, 0], [0, 0.15], [0.026, 0.15], [0.026, 0.10], [0.0045, 0.10], [0.0045, 0.06]]
    )
    plan = BendPlan(corners, RULES)
    assert plan.violations() == []
    cfg = GuideConfig()
    guide = build_guide(plan, cfg)

    def largest_sliver(groove: shapely.Geometry) -> float:
        top = guide.plate.difference(groove)
        w = cfg.min_wall / 2 * 0.95
        slivers = top.difference(top.buffer(-w).buffer(w))
        return max((p.area for p in getattr(slivers, "geoms", [slivers])), default=0.0)

    half = RULES.wire_diameter * 1000 / 2 + cfg.clearance
    assert largest_sliver(LineString(guide.centreline).buffer(half)) > 20  # the thin wall [mm²]
    assert largest_sliver(guide.groove) < 0.5  # removed: only corner roundings remain
    assert guide.mesh.is_watertight and guide.mesh.volume > 0


def test_template_svg_prints_at_true_size() -> None:
    plan = PLANS["S"]
    pages = [p.getroot() for p in template_pages(plan)]
    assert len(pages) == 2  # the 208 mm shape on one A4 page, the marking strip on the next
    svg = "{http://www.w3.org/2000/svg}"
    for root in pages:
        assert (root.get("width"), root.get("height")) == ("210.000mm", "297.000mm")
        assert [float(v) for v in root.get("viewBox").split()] == [0, 0, 210, 297]
        bar = root.find(f".//{svg}line[@id='scale-bar-line']")
        assert float(bar.get("x2")) - float(bar.get("x1")) == pytest.approx(SCALE_BAR_MM)
        assert SCALE_BAR_MM == 100.0 and bar.get("y1") == bar.get("y2")
    root = pages[0]
    # The wire is drawn 1:1: its extent in the SVG is its extent in millimetres.
    d = root.find(f".//{svg}path[@id='wire-centreline']").get("d")
    xy = np.array([[float(v) for v in p[1:].split(",")] for p in d.split()])
    wire_mm = plan.fillet() * 1000
    np.testing.assert_allclose(np.ptp(xy, axis=0), np.ptp(wire_mm, axis=0), atol=0.01)
    # Seen from above with the mount at the bottom: y flips, x does not.
    assert np.argmin(xy[:, 1]) == np.argmax(wire_mm[:, 1])
    bends = root.findall(f".//{svg}g[@class='bend']")
    assert [b.get("id") for b in bends] == ["bend-1", "bend-2"]
    labels = ["".join(b.itertext()) for b in bends]
    assert labels == ["1+60°", "2-60°"]
    assert root.find(f".//{svg}g[@id='mount']") is not None
    assert "MOUNT END" in "".join(root.itertext())
    assert pages[1].find(f".//{svg}g[@id='marking-strip']") is not None


def test_bend_table_runs_from_the_mount_with_signed_angles(tmp_path: Path) -> None:
    plan = PLANS["S"]
    path = write_bend_table(tmp_path / "bend_table.csv", plan, springback=1.1)
    rows = list(csv.DictReader(path.open()))
    assert [r["step"] for r in rows] == ["1", "2", "cut"]
    assert [float(r["angle_deg"]) for r in rows[:2]] == pytest.approx([60.0, -60.0], abs=0.1)
    assert [r["rotate_deg"] for r in rows] == ["0", "180", ""]  # the S turns the other way
    assert float(rows[1]["bend_to_deg"]) == pytest.approx(-66.0, abs=0.1)
    feeds = sum(float(r["feed_mm"]) for r in rows)
    assert feeds == pytest.approx(plan.developed_length * 1000, abs=0.2)
    assert float(rows[-1]["mark_mm"]) == pytest.approx(plan.developed_length * 1000, abs=0.1)
    # Developed length: shorter than the corner polyline by what each arc cuts off.
    r, a = RULES.centre_radius, np.abs(plan.angles)
    cut = np.sum(2 * r * np.tan(a / 2) - r * a)
    assert plan.developed_length == pytest.approx(plan.segments.sum() - cut)
    assert plan.developed_length == pytest.approx(Wire(plan.fillet()).length, abs=1e-4)
    first = bend_steps(plan)[0]
    assert first.mark_mm == pytest.approx((plan.straights[0] + r * a[0] / 2) * 1000, abs=0.1)
    with pytest.raises(FabricationError, match="springback"):
        bend_steps(plan, springback=0.9)


def make_result(directory: Path, image: np.ndarray, wire_file: str | None = None) -> Path:
    start, target = [0.1, 0.35], [0.0, 0.35]
    return write_result(directory, start, target, [0.5, 0.0], [-0.3, 0.0], image, "both", wire_file)


def test_fabricate_command_writes_every_output(tmp_path: Path, capsys) -> None:
    corners, _ = KNOWN["hook"]
    result = make_result(tmp_path / "res", rasterize(Wire(corners), RIG))
    out = tmp_path / "fab"
    assert main(["fabricate", str(result), "--out", str(out), "--springback", "1.1"]) == 0
    for name in OUTPUTS:
        assert (out / name).stat().st_size > 0, name
    data = json.loads((out / "wire.json").read_text())
    assert data["bends"] == 2 and data["source"] == "traced" and data["accepted"]
    assert data["fidelity_chamfer"] < 30
    assert data["length_m"] == pytest.approx(Wire.load(out / "wire.json").length, abs=1e-4)
    assert trimesh.load(out / "guide.stl").is_watertight
    assert etree.parse(str(out / "template.svg")).getroot().get("width") == "210.000mm"
    assert "verdict" in data and data["schema_version"] == 1
    assert "2 bend(s)" in capsys.readouterr().out
    assert_self_describing(out, f"toolstudio fabricate {result} --out {out} --springback 1.1")
    # The fabricated wire, given back as the result's wire, is used as it is (not re-traced).
    (tmp_path / "res" / "wire.json").write_text((out / "wire.json").read_text())
    make_result(tmp_path / "res", rasterize(Wire(corners), RIG), "wire.json")
    assert main(["fabricate", str(result), "--out", str(tmp_path / "fab2")]) == 0
    again = json.loads((tmp_path / "fab2" / "wire.json").read_text())
    assert again["source"] == "given"
    np.testing.assert_allclose(again["corners"], data["corners"], atol=1e-6)
    assert again["fidelity_chamfer"] == pytest.approx(data["fidelity_chamfer"])


def test_fabricate_command_refuses_bad_input(tmp_path: Path, capsys) -> None:
    assert main(["fabricate", str(tmp_path / "nothing"), "--out", str(tmp_path / "o")]) == 2
    assert "run `toolstudio optimize" in capsys.readouterr().err
    empty = make_result(tmp_path / "empty", np.zeros((64, 64), np.uint8))
    assert main(["fabricate", str(empty), "--out", str(tmp_path / "o")]) == 2
    assert "empty" in capsys.readouterr().err
    good = make_result(tmp_path / "good", rasterize(Wire(KNOWN["L"][0]), RIG))
    assert main(["fabricate", str(good), "--out", str(tmp_path / "o"), "--springback", "3"]) == 2
    assert "springback" in capsys.readouterr().err
    assert not (tmp_path / "o" / "wire.json").exists()  # nothing half-written
    blob = np.zeros((64, 64), np.uint8)
    blob[30:, 20:44] = 1
    plate = make_result(tmp_path / "blob", blob)
    assert main(["fabricate", str(plate), "--out", str(tmp_path / "b"), "--strict"]) == 1
    assert "best effort" in capsys.readouterr().out
    assert json.loads((tmp_path / "b" / "wire.json").read_text())["best_effort"] is True


def test_guide_regions_are_consistent_with_the_rules() -> None:
    guide = build_guide(PLANS["hook"])
    half = RULES.wire_diameter * 1000 / 2 + GuideConfig().clearance
    wire = LineString(guide.centreline)
    # The groove holds the whole wire (its Ø, not just the centreline) and the plate the groove.
    assert guide.groove.buffer(1e-6).contains(wire.buffer(RULES.wire_diameter * 1000 / 2))
    assert guide.plate.contains(guide.groove)
    assert shapely.get_num_interior_rings(guide.plate) == 0
    assert guide.groove.area == pytest.approx(wire.buffer(half).area, rel=0.05)


PRUSA = shutil.which("prusa-slicer")


@pytest.mark.skipif(PRUSA is None, reason="PrusaSlicer is not installed (Debian: prusa-slicer)")
def test_prusaslicer_slices_the_guide_with_the_settings_its_3mf_carries(tmp_path: Path) -> None:
    guide = build_guide(PLANS["L"])
    settings = SliceSettings(layer_height=0.15, fill_density=0.4, perimeters=4)  # not defaults
    _, tmf = write_guide(tmp_path, guide.mesh, settings, bed=(200.0, 180.0))
    with zipfile.ZipFile(tmf) as z:
        assert {"Metadata/Slic3r_PE.config", "Metadata/Slic3r_PE_model.config"} <= set(z.namelist())
    gcode = tmp_path / "guide.gcode"
    run = subprocess.run(
        [PRUSA, "--export-gcode", str(tmf), "--output", str(gcode)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-2000:]
    text = gcode.read_text()
    config = dict(re.findall(r"^; (\w+) = (.*)$", text, re.M))
    assert config["layer_height"] == "0.15" and config["first_layer_height"] == "0.15"
    assert config["fill_density"] == "40%" and config["perimeters"] == "4"
    assert config["support_material"] == "0"
    assert config["bed_shape"] == "0x0,200x0,200x180,0x180"
    # Sliced as laid out (flat, pegs up): the last layer is the guide's height, in 0.15 mm steps.
    heights = [float(z) for z in re.findall(r"^;Z:([\d.]+)$", text, re.M)]
    assert heights[0] == pytest.approx(0.15)
    assert max(heights) == pytest.approx(guide.mesh.bounds[1][2], abs=0.15)
