"""One wire, end to end: the wire the check executes is the wire fabrication makes and a person
bends, corner for corner, with one sha256 in result.json, wire.json and the template.

Real components: the optimiser's chains, fabrication's bending rules and writers, the run
service with the shipped model and the pymunk simulator, and the template read back as SVG.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from lxml import etree

from toolstudio.config import RigConfig
from toolstudio.execution_record import execute_result
from toolstudio.fabricate.pipeline import wire_for_result, wire_for_tool
from toolstudio.layout import Layout
from toolstudio.optimize.chain import Chain, fits, mutate, random_chain
from toolstudio.results import OptimizeResult
from toolstudio.run import RunSettings, run_layout
from toolstudio.run.confirm import Fabrication, fabricate_solution, made_problem
from toolstudio.wire import Wire, rasterize

RIG = RigConfig()
ROOT = Path(__file__).resolve().parents[1]
LATERAL = ROOT / "layouts" / "push-lateral.toml"


def made(wire: Wire):
    """The wire as `toolstudio fabricate` makes it from a result's wire.json."""
    stored = Wire.from_json(json.loads(json.dumps(wire.to_json())))
    return wire_for_tool(rasterize(wire, RIG), RIG, stored)


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), mutations=st.integers(0, 6))
def test_every_candidate_is_the_wire_fabrication_makes(seed: int, mutations: int) -> None:
    rng = np.random.default_rng(seed)
    chain = random_chain(rng, RIG)
    for _ in range(mutations):
        chain = mutate(chain, rng, RIG)
    assert fits(chain, RIG)
    checked = chain.wire(RIG)
    report = made(checked)
    assert report.source == "given" and report.adjustments == []
    assert report.plan.sha256 == chain.plan(RIG).sha256
    np.testing.assert_array_equal(report.wire.points, checked.points)  # the same floats


def test_a_chain_is_bent_with_arcs_not_sharp_corners() -> None:
    chain = Chain(0.0, (0.08, 0.08), (np.radians(90),))
    assert fits(chain, RIG)
    wire = chain.wire(RIG)
    assert len(wire.points) > 3  # the bend is an arc of the bend radius
    np.testing.assert_array_equal(wire.corners, chain.points())
    # A bend a hand cannot make (under min_bend_angle) is no candidate, and neither is a piece
    # too short for its straight between two arcs.
    assert not fits(Chain(0.0, (0.08, 0.08), (np.radians(2),)), RIG)
    assert not fits(Chain(0.0, (0.08, 0.012, 0.08), (np.radians(120), np.radians(-120))), RIG)


def test_a_changed_designed_wire_is_an_optimizer_bug_and_fails() -> None:
    """Should fabrication ever change a designed wire, it says so loudly (and the run's
    verdict is failed_check: `run.confirm` passes this problem to result.json)."""

    @dataclasses.dataclass
    class Answer:
        wire: Wire

    good = Chain(0.0, (0.08, 0.08), (np.radians(90),)).wire(RIG)
    fab = made(good)
    assert made_problem(Answer(good), Fabrication(fab.wire, fab)) is None  # type: ignore[arg-type]
    corners = np.array([[0.0, 0.0], [0.0, 0.1], [0.002, 0.1005]])  # a 2 mm last piece
    broken = Wire(corners, "chain", corners)
    fab = made(broken)
    assert fab.adjustments  # fabrication had to repair it
    problem = made_problem(Answer(broken), Fabrication(fab.wire, fab))  # type: ignore[arg-type]
    assert problem is not None and problem.startswith("OPTIMIZER BUG")
    # a wire a person gave (not designed here) is made and confirmed as made, no bug
    given = Wire(corners, "custom", corners)
    assert made_problem(Answer(given), Fabrication(fab.wire, fab)) is None  # type: ignore[arg-type]


def test_one_sha256_from_the_check_to_the_template(tmp_path: Path) -> None:
    layout = Layout.load(LATERAL)
    settings_ = RunSettings(batch=4, iters=3, seed=1, rounds=1)
    out = tmp_path / "run"
    outcome = run_layout(layout, settings_, out, fabricate=True)
    result = OptimizeResult.load(out)
    checked = outcome.solution.wire
    assert checked is not None and result.wire_sha256 is not None
    again = fabricate_solution(outcome.solution, layout)
    assert again.report.source == "given" and again.sha256 == result.wire_sha256
    wire_json = json.loads((out / "fabrication" / "wire.json").read_text())
    assert wire_json["sha256"] == result.wire_sha256
    footer = etree.parse(str(out / "fabrication" / "template.svg")).getroot()
    text = footer.find(".//{*}text[@id='wire-sha256']")
    assert text is not None and text.text == f"wire sha256 {result.wire_sha256}"
    # `fabricate DIR` and `execute DIR` make the same wire the check executed, unrepaired
    report = wire_for_result(out)[0]
    np.testing.assert_array_equal(report.wire.points, checked.points)
    executed = execute_result(out, trials=1)
    assert executed["wire"]["source"] == "given"
    assert executed["wire"]["sha256"] == result.wire_sha256
    np.testing.assert_allclose(executed["wire"]["points"], checked.points.round(6))
