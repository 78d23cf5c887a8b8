"""Tool image → bendable wire: round trips, bridged gaps, the bending rules, refused inputs."""

from __future__ import annotations

import numpy as np
import pytest
from fabricate_fixtures import KNOWN, RIG, RULES, check_rules, turtle

from toolstudio import paper
from toolstudio.fabricate import (
    FabricationError,
    TraceConfig,
    image_to_wire,
    plan_from_wire,
)
from toolstudio.fabricate.rules import deviation, enforce
from toolstudio.imaging import mirror
from toolstudio.noise import add_noise_to_tool
from toolstudio.wire import FAMILY_MIX, Wire, random_wire, rasterize


@pytest.mark.parametrize("name", list(KNOWN))
def test_rasterised_known_wires_come_back_with_their_bends(name: str) -> None:
    corners, bends = KNOWN[name]
    image = rasterize(Wire(corners), RIG)
    wire, report = image_to_wire(image, RIG)
    plan = report.plan
    assert deviation(plan.points, corners) < 0.005  # within 5 mm (≈ 1 px of 4.7 mm)
    assert report.bends == len(bends)
    np.testing.assert_allclose(np.degrees(plan.angles), bends, atol=8.0)
    assert np.sign(plan.angles).tolist() == np.sign(bends).tolist()
    assert report.fidelity_chamfer < 30 and report.accepted
    assert report.coverage > 0.95
    assert report.source == "traced" and not report.bridges
    check_rules(wire, plan)


def test_a_gap_in_the_pixels_is_bridged_and_the_wire_goes_on() -> None:
    corners, _ = KNOWN["L"]
    image = rasterize(Wire(corners), RIG)
    image[48:50] = 0  # two rows wiped across the shaft: the skeleton breaks in two
    wire, report = image_to_wire(image, RIG)
    assert len(report.bridges) == 1
    assert 0.009 < report.bridges[0] < 0.03  # the wiped 9.4 mm + the skeleton's shrunk ends
    assert report.bends == 1 and report.coverage > 0.95
    assert deviation(report.plan.points, corners) < 0.006
    assert any("bridged 1 gap" in w for w in report.warnings)
    check_rules(wire, report.plan)
    # Without bridges the wire ends at the gap: bridging is what recovers the tool.
    _, unbridged = image_to_wire(image, RIG, TraceConfig(max_gap=0.0))
    assert unbridged.length_m < 0.6 * report.length_m
    assert unbridged.fidelity_chamfer > 5 * report.fidelity_chamfer


@pytest.mark.parametrize("family", list(FAMILY_MIX))
def test_every_output_obeys_the_bending_rules(family: str) -> None:
    rng = np.random.default_rng(sum(map(ord, family)))
    for k in range(3):
        image = rasterize(random_wire(rng, RIG, family), RIG)
        if k == 2:  # the paper's tool noise (Algorithm 1): fragments, stray pixels
            image = add_noise_to_tool(image, rng)
        try:
            wire, report = image_to_wire(image, RIG)
        except FabricationError as exc:  # noise may have deleted the pixels at the mount
            assert k == 2 and "mount" in str(exc)
            continue
        check_rules(wire, report.plan)
        assert report.plan.violations() == []
        if k < 2:  # clean rasters of random tools are followed closely
            assert report.fidelity_chamfer < paper.d_chamfer_same_tool
        assert report.accepted == (report.fidelity_chamfer < paper.d_chamfer_same_tool)


def test_enforce_repairs_a_shape_no_hand_can_bend() -> None:
    # 170° hairpin, a 4 mm jog and 0.4 m of wire: every rule broken at once.
    bad = np.array([[0, 0], [0, 0.12], [0.01, 0.02], [0.014, 0.02], [0.014, 0.3]])
    plan, notes = enforce(bad, RULES)
    kinds = {n.split(":")[0] for n in notes}
    assert {"sharp-bend", "short-straight"} <= kinds
    assert plan.violations() == []
    check_rules(Wire(plan.fillet()), plan)


def test_a_given_bendable_wire_is_kept_and_a_foreign_one_is_repaired() -> None:
    corners, _ = KNOWN["hook"]
    plan, notes = plan_from_wire(Wire(corners), RIG)
    assert notes == [] and np.allclose(plan.points, corners)
    zigzag = turtle([0.05, 0.012, 0.012, 0.05], [120.0, -120.0, 120.0])  # 12 mm pieces
    plan, notes = plan_from_wire(Wire(zigzag), RIG)
    assert notes and plan.violations() == []
    check_rules(Wire(plan.fillet()), plan)


def test_refused_images_say_why() -> None:
    size = RIG.tool.image_size
    with pytest.raises(FabricationError, match="empty"):
        image_to_wire(np.zeros((size, size), np.uint8), RIG)
    far = rasterize(Wire(KNOWN["L"][0]), RIG)
    far = np.roll(far, -20, axis=0)  # the same tool 94 mm away from the mount
    far[-20:] = 0
    with pytest.raises(FabricationError, match="does not touch the mount"):
        image_to_wire(far, RIG)
    with pytest.raises(FabricationError, match="64×64"):
        image_to_wire(np.ones((32, 32), np.uint8), RIG)
    dot = np.zeros((size, size), np.uint8)
    dot[63, 32] = 1
    with pytest.raises(FabricationError, match="no wire can follow"):
        image_to_wire(dot, RIG)


def test_a_shape_no_wire_can_follow_is_a_flagged_best_effort() -> None:
    blob = np.zeros((64, 64), np.uint8)
    blob[30:64, 20:44] = 1  # a filled plate, not a one-stroke wire
    wire, report = image_to_wire(blob, RIG)
    assert not report.accepted and report.fidelity_chamfer >= paper.d_chamfer_same_tool
    assert report.to_json()["best_effort"] is True
    assert any("best effort" in w for w in report.warnings)
    check_rules(wire, report.plan)


def test_the_mirrored_image_gives_the_mirrored_wire() -> None:
    image = rasterize(Wire(KNOWN["S"][0]), RIG)
    _, right = image_to_wire(image, RIG)
    _, left = image_to_wire(mirror(image), RIG)
    assert deviation(left.plan.points, right.plan.points * [-1, 1]) < 0.002
    np.testing.assert_allclose(left.plan.angles, -right.plan.angles, atol=np.radians(2.0))
    assert left.fidelity_chamfer == pytest.approx(right.fidelity_chamfer, abs=3.0)
