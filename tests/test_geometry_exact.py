"""The optimiser's faster wire geometry gives the very same bits as the first, plainer one.

The same seeds must give the same chains, wires, rasters, scores and answer: an argmin or a rule
check that flips on a last-bit difference changes the answer. So each faster function is
compared with its reference (tests/geometry_reference.py) on many random inputs for exact
equality, and one small optimisation is run both ways.
"""

from __future__ import annotations

import hashlib
import math
import pickle
from collections.abc import Callable
from typing import Any

import cv2
import geometry_reference as ref
import numpy as np
import pytest
from shapely.geometry import LineString
from toolnet_fixtures import TWO

from toolstudio.collision import clearance_groups, clearance_poses
from toolstudio.config import DEFAULT_RIG
from toolstudio.fabricate import rules
from toolstudio.fabricate.rules import BendPlan, BendRules
from toolstudio.geometry import tool_to_world
from toolstudio.imaging import clean_and_resize
from toolstudio.layout import Layout
from toolstudio.optimize import chain as chain_module
from toolstudio.optimize import geometry_checks, toolstudio_variant, wire_geometry
from toolstudio.optimize.chain import Chain, random_chain
from toolstudio.optimize.geometry_checks import ToolShape, penalties, start_and_contact
from toolstudio.optimize.optimizer import OptimizeConfig, Problem, optimize
from toolstudio.optimize.trajectory import random_trajectories
from toolstudio.wire import FAMILY_MIX, Wire, WireError, _clean_around, random_wire, rasterize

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


def _broken_plans(rng: np.random.Generator, n: int) -> list[BendPlan]:
    """The optimiser's chains bent out of shape: moved off the mount, a corner pushed (tiny and
    sharp bends, short straights, crossings), stretched (too long, outside the frame), more
    than 8 pieces (numpy's pairwise sums), a NaN corner."""
    plans = []
    for i in range(n):
        pts = random_chain(rng, RIG).points()
        kind = i % 6
        if kind == 0:
            pts = pts + rng.normal(0.0, 0.01, 2)
        elif kind == 1 and len(pts) > 2:
            k = int(rng.integers(1, len(pts) - 1))
            pts[k] += rng.normal(0.0, rng.choice([0.0005, 0.005, 0.05]), 2)
        elif kind == 2:
            pts = pts * rng.uniform(0.5, 3.0)
        elif kind == 3:
            pts = np.vstack([pts, pts[-1] + np.cumsum(rng.normal(0.0, 0.02, (8, 2)), axis=0)])
        elif kind == 4:
            pts[int(rng.integers(len(pts)))] = np.nan
        else:  # back across itself
            pts = np.vstack([pts, pts[len(pts) // 2] + rng.normal(0.0, 0.003, 2), [0.0, 0.01]])
        plans.append(BendPlan(pts, RULES))
    return plans


def _outcome(f: Callable[[], Any]) -> Any:
    """What `f` returns, or the type of what it raises."""
    try:
        return f()
    except Exception as e:
        return type(e)


def test_a_plans_geometry_and_rules_are_the_references_bit_for_bit() -> None:
    """Python floats and `obeys()`'s early exits: the same arrays, the same violations in the
    same order with the same messages (or the same error, for a NaN corner or a one-point bent
    wire), and `obeys()` true exactly where none is broken."""
    rng = np.random.default_rng(5)
    plans = _plans(rng, 240) + _broken_plans(rng, 360)
    kinds: dict[str, int] = {}
    obeyed = failed = 0
    with np.errstate(invalid="ignore"):
        for plan in plans:
            want = ref.geometry(plan.points, RULES.centre_radius)
            for name in ("segments", "angles", "tangents", "straights"):
                assert same_bits(getattr(plan, name), np.array(getattr(want, name), dtype=float))
            assert same_bits(np.float64(plan.developed_length), np.float64(want.developed_length))
            bent = _outcome(lambda p=plan: ref.bent(p.points, RULES))
            assert isinstance(bent, type) or same_bits(plan.fillet(), bent)
            broken = _outcome(lambda p=plan: ref.violations(p.points, RULES))
            got = _outcome(lambda p=plan: [(v.kind, v.index, v.message) for v in p.violations()])
            assert got == broken
            assert plan.obeys() == (broken == [])
            obeyed += plan.obeys()
            failed += isinstance(broken, type)
            for kind, _, _ in [] if isinstance(broken, type) else broken:
                kinds[kind] = kinds.get(kind, 0) + 1
    every = {
        "mount",
        "tiny-bend",
        "sharp-bend",
        "short-straight",
        "too-long",
        "outside",
        "crossing",
    }
    assert set(kinds) == every and min(kinds.values()) >= 20, kinds
    assert obeyed >= 60 and failed >= 20


def test_the_crossing_test_is_geoss_on_wires_monotone_or_not() -> None:
    """The monotone shortcut: wires whose x (or y) only grows, collinear runs, a corner
    repeated, a step back by one ulp, x that stands still, and wires that turn back."""
    rng = np.random.default_rng(6)
    wires = [random_chain(rng, RIG).wire(RIG).points for _ in range(100)]
    for _ in range(600):
        k = int(rng.integers(2, 30))
        pts = rng.normal(size=(k, 2))
        kind = int(rng.integers(6))
        if kind in (0, 1):  # one coordinate monotone, the other anything
            pts[:, kind] = np.sort(pts[:, kind]) * rng.choice([-1.0, 1.0])
        elif kind == 2:  # collinear, forwards and sometimes back
            pts = np.outer(np.cumsum(rng.choice([1.0, 1.0, -0.5], k)), rng.normal(size=2))
        elif kind == 3 and k > 2:
            j = int(rng.integers(1, k))
            pts[:, 0] = np.sort(pts[:, 0])
            pts[j] = pts[j - 1] if rng.random() < 0.5 else np.nextafter(pts[j - 1], -np.inf)
        elif kind == 4:  # x never falls but stands still: up and down a vertical line
            pts[:, 0] = np.sort(np.round(pts[:, 0]))
        wires.append(pts)
    simple = 0
    for w in wires:
        assert rules._crosses(w) == (not LineString(w).is_simple)
        simple += not rules._crosses(w)
    assert 100 < simple < len(wires) - 100


def _chain_bits(c: Chain) -> bytes:
    return np.array([len(c.lengths), c.heading, *c.lengths, *c.turns], dtype=float).tobytes()


def _odd_chains(rng: np.random.Generator, n: int) -> list[Chain]:
    """Chains no repair has seen: any heading, 1 to 9 pieces of 0.1 mm to 20 cm, any bends,
    bends of exactly 0 and ± the limit, a NaN now and then."""
    out = []
    limit = RIG.tool.max_bend_angle
    for i in range(n):
        k = int(rng.integers(1, 10))
        turns = rng.uniform(-3.5, 3.5, k - 1)
        if k > 1 and i % 5 == 0:
            turns[int(rng.integers(k - 1))] = rng.choice([0.0, -0.0, limit, -limit])
        lengths = np.exp(rng.uniform(math.log(1e-4), math.log(0.2), k))
        heading = float(rng.uniform(-7.0, 7.0)) if i % 37 else math.nan
        out.append(Chain(heading, tuple(lengths.tolist()), tuple(turns.tolist())))
    return out


def _search(rng_seed: int, parents: list[Chain], wires: list[Wire]) -> list[bytes]:
    """Everything the chain search makes, as bytes, and the draws' state after each."""
    rng = np.random.default_rng(rng_seed)
    out = []
    for c in parents:
        out.append(chain_module.repair(c, RIG) and _chain_bits(chain_module.repair(c, RIG)))
        out.append(bytes([chain_module.fits(Chain(c.heading, c.lengths, c.turns), RIG)]))
        out.append(Chain(c.heading, c.lengths, c.turns).points().tobytes())
        out.append(_chain_bits(chain_module.mutate(c, rng, RIG)))
    for w in wires:
        try:
            out.append(_chain_bits(chain_module.chain_from_wire(w, RIG)))
        except WireError as e:
            out.append(str(e).encode())
        try:
            w.check_fits(RIG)
            out.append(b"fits")
        except WireError as e:
            out.append(str(e).encode())
    for family in (*FAMILY_MIX, None):
        for _ in range(20):
            w = random_wire(rng, RIG, family)
            out.append(w.family.encode() + w.points.tobytes())
    for _ in range(40):
        out.append(_chain_bits(chain_module.random_chain(rng, RIG)))
    out.append(str(rng.bit_generator.state).encode())
    return out


def test_the_chain_search_draws_and_makes_the_references_chains(monkeypatch) -> None:
    """`mutate`, `repair`, `fits`, `Chain.points`, `chain_from_wire`, `random_wire` (every
    family), `check_fits` and `random_chain`, against the first implementation: the same
    chains and wires to the bit, the same verdicts and messages, the same draws."""
    rng = np.random.default_rng(8)
    parents = [random_chain(rng, RIG) for _ in range(80)] + _odd_chains(rng, 140)
    wires = [random_wire(rng, RIG) for _ in range(60)]
    for _ in range(60):  # anywhere, off the mount, past the frame, a single point twice
        k = int(rng.integers(2, 12))
        pts = np.cumsum(rng.normal(size=(k, 2)) * 0.05, axis=0) * rng.choice([0.0, 1.0])
        wires.append(Wire(pts + rng.choice([0.0, 0.02]) * rng.normal(size=2)))
    with np.errstate(invalid="ignore"):
        fast = _search(9, parents, wires)
        with monkeypatch.context() as m:
            ref.old_search(m)
            slow = _search(9, parents, wires)
    assert fast == slow
    verdicts = [fast[i] for i in range(1, 4 * len(parents), 4)]
    assert 50 < verdicts.count(b"\x01") < len(parents) - 50  # fits said both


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
    wires += _border_wires(rng)
    for w in wires:
        expected = ref.rasterize(w, RIG)
        assert same_bits(rasterize(w, RIG), expected)
        assert same_bits(wire_geometry.rasterize(w, RIG), expected)
        assert same_bits(_cropped_raster(w), expected)


def _cropped_raster(wire: Wire) -> np.ndarray:
    """The raster as the optimiser drew it before its window: the whole mask, then the crop
    around its drawn pixels (`wire._clean_around`)."""
    cam = RIG.camera
    frame = ref.tool_frame(RIG).scaled(cam.supersample)
    thickness = max(1, round(RIG.tool.wire_diameter / frame.pixel_size[0]))
    pts = np.round((frame.to_pixel(wire.points) - 0.5) * (1 << 4)).astype(np.int32)
    mask = np.zeros((frame.size, frame.size), np.uint8)
    cv2.polylines(mask, [pts], False, 255, thickness, cv2.LINE_8, 4)
    return _clean_around(mask, RIG)


def _border_wires(rng: np.random.Generator) -> list[Wire]:
    """Wires along, across and just beyond each edge of the tool frame, and wholly outside it."""
    (x0, x1), (y0, y1) = RIG.tool.x_range, RIG.tool.y_range
    px = (x1 - x0) / (RIG.tool.image_size * RIG.camera.supersample)
    out = []
    for off in (-3 * px, -px, -px / 3, 0.0, px / 3, px, 2.5 * px, 6 * px, 0.02):
        out.append(Wire(np.array([[x0 + off, y0 + 0.01], [x0 + off, y1 - 0.01]])))  # left
        out.append(Wire(np.array([[x1 - off, y0 + 0.01], [x1 - off, y1 - 0.01]])))  # right
        out.append(Wire(np.array([[x0 + 0.01, y0 + off], [x1 - 0.01, y0 + off]])))  # bottom
        out.append(Wire(np.array([[x0 + 0.01, y1 - off], [x1 - 0.01, y1 - off]])))  # top
    out.append(Wire(np.array([[x0 - 0.05, y0 - 0.05], [x1 + 0.05, y1 + 0.05]])))  # corner to corner
    out.append(Wire(np.array([[x1 + 0.01, y0], [x1 + 0.04, y1]])))  # wholly outside
    out.append(Wire(np.array([[x0, y1], [x0 + 1e-4, y1]])))  # a stub at a corner
    for _ in range(40):  # polylines ending at random points around the frame's edge
        k = int(rng.integers(2, 6))
        edge = rng.uniform([x0 - 4 * px, y0 - 4 * px], [x1 + 4 * px, y1 + 4 * px], size=(k, 2))
        side = rng.integers(0, 4, size=k)
        edge[side == 0, 0] = x0 + rng.uniform(-4, 4, (side == 0).sum()) * px
        edge[side == 1, 0] = x1 + rng.uniform(-4, 4, (side == 1).sum()) * px
        edge[side == 2, 1] = y0 + rng.uniform(-4, 4, (side == 2).sum()) * px
        edge[side == 3, 1] = y1 + rng.uniform(-4, 4, (side == 3).sum()) * px
        out.append(Wire(edge))
    return out


def _compiled() -> None:
    if wire_geometry.status() != "wire_geometry":
        pytest.skip(f"the compiled wire geometry does not build here: {wire_geometry.status()}")


def test_the_compiled_cleaning_is_opencvs_on_any_drawing() -> None:
    """Closing, opening and the coverage threshold of INTER_AREA: every 4 × 4 pattern of one
    block, and random 0/255 masks (noise and strokes, one block to the frame's full size)."""
    _compiled()
    block, cam = RIG.camera.supersample, RIG.camera
    patterns = (np.arange(1 << 16)[:, None] >> np.arange(16) & 1).astype(np.uint8) * 255
    tiles = patterns.reshape(256, 256, block, block).transpose(0, 2, 1, 3)
    mask = np.ascontiguousarray(tiles.reshape(256 * block, 256 * block))
    small = cv2.resize(mask, (256, 256), interpolation=cv2.INTER_AREA)
    keep = wire_geometry.keep_table(block, cam.tool_coverage)
    counts = (patterns > 0).sum(axis=1).reshape(256, 256)
    assert same_bits((small >= cam.tool_coverage * 255).astype(np.uint8), keep[counts])
    rng = np.random.default_rng(7)
    for n in range(300):
        h, w = (int(v) for v in rng.integers(1, 65, size=2)) if n % 3 else (64, 64)
        m = ((rng.random((h * block, w * block)) < rng.uniform(0.05, 0.9)) * 255).astype(np.uint8)
        if n % 2:  # strokes: what the closing and opening are for
            m[:] = 0
            pts = rng.integers(-8, max(h, w) * block + 8, size=(6, 2)).astype(np.int32)
            cv2.polylines(m, [pts], False, 255, int(rng.integers(1, 5)))
        args = (w, h), cam.tool_coverage, cam.morph_kernel
        got = np.full((h + 2, w + 3), 7, np.uint8)  # a window of a larger image
        wire_geometry._clean(m, *args, got[1:-1, 2:-1])
        assert same_bits(got[1:-1, 2:-1], clean_and_resize(m, *args))
        assert (got[0] == 7).all() and (got[-1] == 7).all() and (got[:, :2] == 7).all()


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


def _touching(rng: np.random.Generator, shape: ToolShape, u: np.ndarray, margin: float) -> list:
    """Objects where the wire is at the start pose: on a wire point, and the object's radius +
    the wire's + `margin` beside it (a start at the margin, to rounding)."""
    if shape.wire is None:
        return []
    n = RIG.arm.n_joints
    out = []
    for row in u[rng.choice(len(u), size=3, replace=False)]:
        pts = tool_to_world(RIG, row[:n], shape.wire.points)
        k = int(rng.integers(0, len(pts)))
        side = rng.normal(size=2)
        side /= np.linalg.norm(side)
        gap = RIG.object.radius + RIG.tool.wire_diameter / 2 + margin
        out += [pts[k], pts[k] + side * gap, pts[k] + side * RIG.object.radius * 0.5]
    return out


def test_the_compiled_clearances_are_numpys_bit_for_bit() -> None:
    """Every gap, with and without floors, of many wires, tool images and no tool, at random
    starts and at objects on the wire, at the margin from it, and far from it: the compiled loop
    against numpy's `clearance_groups`, and the penalties against the reference's."""
    _compiled()
    rng = np.random.default_rng(8)
    shapes = [*_shapes(rng), ToolShape(RIG, wire=Wire(np.array([[0.0, 0.0], [0.0, 0.0]])))]
    margin, tested = 0.003, 0
    for shape in shapes:
        u = random_trajectories(rng, RIG, (48,))
        objects = [rng.uniform([-0.15, 0.25], [0.15, 0.45]) for _ in range(3)]
        for xy in objects + _touching(rng, shape, u, margin):
            xy = np.asarray(xy, dtype=float)
            g0, gm = start_and_contact(shape, u, xy)
            r0, rm = ref.start_and_contact(shape, u, xy)
            assert same_bits(g0, r0) and same_bits(gm, rm)
            for moves in (True, False):
                floors = np.array([margin]), np.array([0.0 if moves else -np.inf])
                got = geometry_checks.sweep_groups([shape], u[None], xy[None], floors=floors)
                poses = geometry_checks.sweep(u[None]).reshape(1, -1, 2)
                fl = np.empty((48, 16))
                fl[:, 0], fl[:, 1:] = floors[0][0], floors[1][0]
                want = clearance_groups(RIG, [shape.wire], poses, xy[None], fl.reshape(1, -1))
                want = shape.with_pixels(poses[0], xy, want[0]).reshape(48, 16)
                assert same_bits(got[0][0], want[:, 0])
                assert same_bits(got[1][0], want[:, 1:].min(axis=1))
                pen = penalties(shape, u, xy, moves, margin, 2.0)
                expected = ref.penalties(shape, u, xy, moves, margin, 2.0)
                assert all(same_bits(a, b) for a, b in zip(pen, expected, strict=True))
                tested += int(expected[1].sum())
    assert tested > 50  # infeasible starts were among them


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
    with monkeypatch.context() as m:  # numpy's and OpenCV's geometry, not the compiled loops
        m.setattr(wire_geometry, "_library", lambda: None)
        plain = run()
    assert fast[0] == plain[0]
    assert all(same_bits(a, b) for a, b in zip(fast[1], plain[1], strict=True))
    with monkeypatch.context() as m:
        m.setattr(rules, "_fillet", ref.fillet)
        m.setattr(BendPlan, "_cached", lambda self, key, make: make())
        m.setattr(Chain, "plan", lambda self, rig: BendPlan(self.points(), BendRules.from_rig(rig)))
        m.setattr(toolstudio_variant, "rasterize", ref.rasterize)
        m.setattr(toolstudio_variant, "penalties", ref.penalties)
        m.setattr(toolstudio_variant._Search, "_penalties", ref.search_penalties)
        ref.old_search(m)
        slow = run()
    assert fast[0] == slow[0]
    assert all(same_bits(a, b) for a, b in zip(fast[1], slow[1], strict=True))


def test_without_a_compiler_numpy_screens_with_the_same_answers(tmp_path, monkeypatch) -> None:
    """No compiler for the library: the status says why, and the screens and rasters are
    numpy's and OpenCV's, with the compiled ones' bits."""
    rng = np.random.default_rng(9)
    shape = ToolShape(RIG, wire=random_chain(rng, RIG).wire(RIG))
    u, xy = random_trajectories(rng, RIG, (48,)), np.array([0.0, 0.38])
    compiled = penalties(shape, u, xy, True, 0.003, 1.0), rasterize(shape.wire, RIG)
    monkeypatch.setenv("CXX", str(tmp_path / "no-such-compiler"))
    monkeypatch.setenv("TOOLSTUDIO_KERNEL_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(wire_geometry, "_state", wire_geometry._State())
    assert wire_geometry.status().startswith("numpy (") and "no-such-compiler" in (
        wire_geometry.status()
    )
    plain = penalties(shape, u, xy, True, 0.003, 1.0), wire_geometry.rasterize(shape.wire, RIG)
    assert all(same_bits(a, b) for a, b in zip(compiled[0], plain[0], strict=True))
    assert same_bits(compiled[1], plain[1])


def test_a_screen_of_one_shape_is_its_rows_of_a_screen_of_many() -> None:
    """One shape's screen (its own kept table, a new wire's starts) gives the bits of its rows
    in a screen of many shapes (their wires in one table), the shape's table screened twice."""
    rng = np.random.default_rng(11)
    shapes = [*_shapes(rng), ToolShape(RIG)]  # wires, tool images and no tool at all
    u = random_trajectories(rng, RIG, (len(shapes), 12))
    xy = rng.uniform([-0.15, 0.25], [0.15, 0.45], size=(len(shapes), 2))
    floors = np.full(len(shapes), 0.003), np.where(rng.random(len(shapes)) < 0.5, 0.0, -np.inf)
    for fl in (floors, None):
        many = geometry_checks.sweep_groups(shapes, u, xy, floors=fl)
        for _ in range(2):
            for k, s in enumerate(shapes):
                one_fl = None if fl is None else (fl[0][k : k + 1], fl[1][k : k + 1])
                one = geometry_checks.sweep_groups([s], u[k : k + 1], xy[k : k + 1], floors=one_fl)
                assert same_bits(one[0][0], many[0][k]) and same_bits(one[1][0], many[1][k])


def test_drawn_trajectories_are_the_limits_uniform_draws_per_rig() -> None:
    """`random_trajectories` draws what `rng.uniform` of the tiled limits draws, for each rig
    its own limits (kept per rig, read-only), and `clip_to_limits` clips to them."""
    from dataclasses import replace

    from toolstudio.optimize.trajectory import clip_to_limits

    narrow = replace(RIG, arm=replace(RIG.arm, theta_min=(-0.5, -0.25), theta_max=(0.5, 0.25)))
    for rig in (RIG, narrow, RIG, narrow):
        lo, hi = np.tile(rig.arm.theta_min, 2), np.tile(rig.arm.theta_max, 2)
        want = np.random.default_rng(5).uniform(lo, hi, size=(3, 7, 4))
        got = random_trajectories(np.random.default_rng(5), rig, (3, 7))
        assert same_bits(got, want)
        wide = np.random.default_rng(6).uniform(-4.0, 4.0, size=(9, 4))
        assert same_bits(clip_to_limits(rig, wide), np.clip(wide, lo, hi))
    from toolstudio.optimize import trajectory

    with pytest.raises(ValueError):
        trajectory._bounds(RIG)[0][0] = 0.0
