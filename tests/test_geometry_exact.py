"""The optimiser's faster wire geometry gives the very same bits as the first, plainer one.

The same seeds must give the same chains, wires, rasters, scores and answer: an argmin or a rule
check that flips on a last-bit difference changes the answer. So each faster function is
compared with its reference (tests/geometry_reference.py) on many random inputs for exact
equality, and one small optimisation is run both ways.
"""

from __future__ import annotations

import hashlib
import pickle

import geometry_reference as ref
import numpy as np
import pytest
from toolnet_fixtures import TWO

from toolstudio.collision import clearance_groups, clearance_poses
from toolstudio.config import DEFAULT_RIG
from toolstudio.fabricate import rules
from toolstudio.fabricate.rules import BendPlan, BendRules
from toolstudio.layout import Layout
from toolstudio.optimize import toolstudio_variant
from toolstudio.optimize.chain import Chain, random_chain
from toolstudio.optimize.geometry_checks import ToolShape, penalties, start_and_contact
from toolstudio.optimize.optimizer import OptimizeConfig, Problem, optimize
from toolstudio.optimize.trajectory import random_trajectories
from toolstudio.wire import Wire, random_wire, rasterize

RIG = DEFAULT_RIG
RULES = BendRules.from_rig(RIG)


def same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    """Equal shapes and equal bytes (so −0.0 ≠ 0.0 too)."""
    a, b = np.ascontiguousarray(a), np.ascontiguousarray(b)
    return a.shape == b.shape and a.dtype == b.dtype and a.tobytes() == b.tobytes()


def _plans(rng: np.random.Generator, n: int) -> list[BendPlan]:
    """Random corner lists: tiny to long pieces, µm-rounded ones, straight runs, repeated
    corners, and the optimiser's own chains."""
    plans = [random_chain(rng, RIG).plan(RIG) for _ in range(n // 4)]
    while len(plans) < n:
        k = int(rng.integers(2, 9))
        pts = np.cumsum(rng.normal(size=(k, 2)) * rng.uniform(0.001, 0.1), axis=0)
        kind = len(plans) % 4
        if kind == 1:
            pts = np.round(pts, 6)
        elif kind == 2 and k > 2:
            pts[2] = pts[1] + (pts[1] - pts[0])  # no bend at corner 1
        elif kind == 3:
            pts[-1] = pts[-2]
        plans.append(BendPlan(pts, RULES))
    return plans


def test_the_bent_wire_is_the_reference_fillet_bit_for_bit() -> None:
    for plan in _plans(np.random.default_rng(0), 1000):
        r, step = plan.rules.centre_radius, plan.rules.arc_step
        expected = ref.fillet(plan.points, plan.angles, plan.tangents, r, step)
        assert same_bits(plan.fillet(), expected)


def test_a_plans_derived_arrays_cannot_be_changed_behind_its_cache() -> None:
    plan = BendPlan(np.array([[0.0, 0.0], [0.0, 0.05], [0.03, 0.09]]), RULES)
    with pytest.raises(ValueError):
        plan.angles[0] = 0.0
    bent = plan.fillet()
    bent[:] = 0.0  # a copy: the plan's own bent shape is untouched
    assert not np.array_equal(plan.fillet(), bent)


def test_a_chain_bends_its_plan_once_and_pickles_without_it() -> None:
    c = random_chain(np.random.default_rng(1), RIG)
    assert c.plan(RIG) is c.plan(RIG)
    copy = pickle.loads(pickle.dumps(c))
    assert copy == c and hash(copy) == hash(c) and "_plan" not in copy.__dict__
    assert same_bits(copy.wire(RIG).points, c.wire(RIG).points)


def test_the_cropped_raster_is_the_whole_masks_raster() -> None:
    rng = np.random.default_rng(2)
    wires = [random_wire(rng, RIG) for _ in range(150)]
    wires += [random_chain(rng, RIG).wire(RIG) for _ in range(150)]
    for _ in range(150):  # anywhere, to and past the frame's edges
        k = int(rng.integers(2, 12))
        wires.append(
            Wire(np.cumsum(rng.normal(size=(k, 2)) * 0.06, axis=0) + rng.uniform(-0.2, 0.3, 2))
        )
    for w in wires:
        assert same_bits(rasterize(w, RIG), ref.rasterize(w, RIG))


def _shapes(rng: np.random.Generator) -> list[ToolShape]:
    shapes = [ToolShape(RIG, wire=random_chain(rng, RIG).wire(RIG)) for _ in range(12)]
    shapes += [ToolShape(RIG, wire=random_wire(rng, RIG)) for _ in range(6)]
    image = ref.rasterize(random_wire(rng, RIG), RIG)
    return [*shapes, ToolShape(RIG), ToolShape(RIG, image=image)]


def test_clearances_of_many_wires_at_once_are_each_wires_own() -> None:
    rng = np.random.default_rng(3)
    shapes = [s for s in _shapes(rng) if s._pixels is None]
    thetas = random_trajectories(rng, RIG, (len(shapes), 40))[..., :2]
    xy = rng.uniform([-0.2, 0.2], [0.2, 0.5], size=(len(shapes), 2))
    together = clearance_groups(RIG, [s.wire for s in shapes], thetas, xy)
    for k, s in enumerate(shapes):
        expected = ref.clearance_poses(RIG, s.wire, thetas[k], xy[k])
        assert same_bits(together[k], expected)
        assert same_bits(clearance_poses(RIG, s.wire, thetas[k], xy[k]), expected)


def test_penalties_decide_as_the_reference_with_only_the_near_wires_measured() -> None:
    rng = np.random.default_rng(4)
    shapes = _shapes(rng)
    tested = 0
    for shape in shapes:
        for _ in range(6):
            u = random_trajectories(rng, RIG, (48,))
            xy = rng.uniform([-0.15, 0.25], [0.15, 0.45])
            g0, gm = start_and_contact(shape, u, xy)  # every pose measured: the same bits
            r0, rm = ref.start_and_contact(shape, u, xy)
            assert same_bits(g0, r0) and same_bits(gm, rm)
            for moves in (True, False):
                got = penalties(shape, u, xy, moves, 0.003, 2.0)
                want = ref.penalties(shape, u, xy, moves, 0.003, 2.0)
                assert all(same_bits(a, b) for a, b in zip(got, want, strict=True))
                tested += int(want[1].sum() + want[2].sum())
    assert tested > 100  # the decisions were not all "feasible, touches"


def test_a_small_optimisation_gives_the_reference_answer(untrained_toolnet, monkeypatch) -> None:
    """Every iteration's wires, moves, losses and predictions, and the answer, with the
    reference geometry swapped in and without."""
    model = untrained_toolnet()
    problem = Problem.from_layout(Layout.from_dict(TWO))

    def run() -> tuple[str, tuple]:
        h = hashlib.sha256()

        def trace(state) -> bool:
            for a in (state.tools, state.u, state.losses, state.predictions):
                h.update(np.ascontiguousarray(a).tobytes())
            return False

        cfg = OptimizeConfig(mode="both", batch=8, iters=4, verify=0, rounds=1, seed=3)
        sol = optimize(model, problem, cfg, callback=trace)
        return h.hexdigest(), (sol.tool, sol.u, np.float64(sol.loss), sol.wire.points)

    fast = run()
    with monkeypatch.context() as m:
        m.setattr(rules, "_fillet", ref.fillet)
        m.setattr(BendPlan, "_cached", lambda self, key, make: make())
        m.setattr(Chain, "plan", lambda self, rig: BendPlan(self.points(), BendRules.from_rig(rig)))
        m.setattr(toolstudio_variant, "rasterize", ref.rasterize)
        m.setattr(toolstudio_variant, "penalties", ref.penalties)
        m.setattr(toolstudio_variant._Search, "_penalties", ref.search_penalties)
        slow = run()
    assert fast[0] == slow[0]
    assert all(same_bits(a, b) for a, b in zip(fast[1], slow[1], strict=True))
