"""The bending rules of a hand-bent wire, the bend plan that obeys them, and how to repair a plan.

A *bend plan* is the design of a planar wire: corner points from the mount outwards (straight
pieces with a signed bend at each interior corner). The real wire cannot have sharp corners: each
bend is an arc of centreline radius R = min_bend_radius + wire Ø / 2, which shortens the straight
pieces on both sides by the tangent length R·tan(|α|/2). `BendPlan.fillet()` is that real shape,
and it is the polyline the simulator executes and the raster measures, so fidelity and execution
are judged on the wire a person can actually bend.

Rules (decided here: the paper only names them):
- every straight piece *between the arcs* (and from the mount / to the tip) is at least
  `min_straight` long: bender jaws and the mount need something straight to grip;
- |bend| ≤ `max_bend_angle`; bends under `min_bend_angle` are not bent at all (a hand bender
  cannot make them reliably and at 4.7 mm/px the image cannot show them);
- developed (cut) length ≤ `max_length`; the wire stays in the tool frame; it does not cross
  itself (a planar wire that crosses itself is not planar).
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass

import numpy as np
import shapely
from numpy.typing import ArrayLike, NDArray
from shapely.geometry import LineString

from toolstudio.config import RigConfig
from toolstudio.fabricate.errors import FabricationError
from toolstudio.wire import Wire, starts_off_mount

Points = NDArray[np.float64]


@dataclass(frozen=True)
class BendRules:
    """What a bent wire must obey; from the rig's [tool] section plus two fabrication choices."""

    wire_diameter: float
    min_bend_radius: float  # inner radius [m]
    min_straight: float
    max_bend_angle: float  # [rad]
    max_length: float
    mount_radius: float
    x_range: tuple[float, float]
    y_range: tuple[float, float]
    min_bend_angle: float = math.radians(5.0)
    arc_step: float = math.radians(10.0)  # discretisation of an arc in the executed polyline

    @classmethod
    def from_rig(cls, rig: RigConfig, **overrides: float) -> BendRules:
        """The rules of `rig`'s [tool]; the last rig's are kept (rigs are frozen): the
        optimiser asks for them twice per candidate chain, ≈5 µs each time."""
        last = _LAST_RULES[0]
        if last is not None and last[0] is rig and cls is BendRules and not overrides:
            return last[1]
        tc = rig.tool
        rules = cls(
            wire_diameter=tc.wire_diameter,
            min_bend_radius=tc.min_bend_radius,
            min_straight=tc.min_straight,
            max_bend_angle=tc.max_bend_angle,
            max_length=tc.max_length,
            mount_radius=tc.mount_radius,
            x_range=tc.x_range,
            y_range=tc.y_range,
            **overrides,
        )
        if cls is BendRules and not overrides:
            _LAST_RULES[0] = (rig, rules)
        return rules

    @property
    def centre_radius(self) -> float:
        """Radius of the wire's centreline in a bend."""
        return self.min_bend_radius + self.wire_diameter / 2

    def to_json(self) -> dict:
        d = asdict(self)
        for key in ("max_bend_angle", "min_bend_angle", "arc_step"):
            d[key.replace("angle", "angle_deg").replace("step", "step_deg")] = math.degrees(
                d.pop(key)
            )
        return d


_LAST_RULES: list[tuple[RigConfig, BendRules] | None] = [None]  # BendRules.from_rig's last


@dataclass(frozen=True)
class Bend:
    """One bend: corner index in the plan, signed angle (+ = left / CCW seen from above)."""

    index: int
    corner: tuple[float, float]
    angle: float  # [rad]
    centre: tuple[float, float]  # centre of the arc (where a guide peg goes, inner side)
    mark: float  # developed length from the mount end to the middle of the arc [m]

    def to_json(self) -> dict:
        return {
            "index": self.index,
            "angle_deg": round(math.degrees(self.angle), 3),
            "corner": [round(v, 6) for v in self.corner],
            "centre": [round(v, 6) for v in self.centre],
            "mark_mm": round(self.mark * 1000, 2),
        }


@dataclass(frozen=True)
class _Geometry:
    """A plan's derived geometry in Python floats (the arrays of `BendPlan` are made of it).

    A plan has a few corners, so numpy's per-call cost would dominate, and the optimiser
    derives a plan for every candidate chain. The arithmetic is the numpy expressions' own, the
    same IEEE operations in the same order (`np.sum` of fewer than 8 values adds from 0.0 left
    to right; tests/test_geometry_exact.py compares with the numpy version kept in
    tests/geometry_reference.py bit for bit); `arctan2` and `tan` stay numpy's, whose last bit
    may differ from libm's on some CPUs.
    """

    xs: list[float]
    ys: list[float]
    segments: list[float]  # corner to corner
    angles: list[float]  # signed bend at each interior corner [rad]
    tangents: list[float]  # of each corner's arc; 0 at the two ends
    straights: list[float]  # of each piece once the arcs are bent
    developed_length: float


def _geometry(points: Points, r: float) -> _Geometry:
    xs, ys = points[:, 0].tolist(), points[:, 1].tolist()
    dx = [b - a for a, b in itertools.pairwise(xs)]  # np.diff
    dy = [b - a for a, b in itertools.pairwise(ys)]
    segments = [math.sqrt(x * x + y * y) for x, y in zip(dx, dy, strict=True)]  # linalg.norm
    pairs = list(zip(dx, dy, dx[1:], dy[1:], strict=False))  # piece k and piece k + 1
    cross = [ax * by - ay * bx for ax, ay, bx, by in pairs]
    dot = [0.0 + ax * bx + ay * by for ax, ay, bx, by in pairs]  # np.sum(a * b, axis=1)
    angles: list[float] = np.arctan2(cross, dot).tolist()
    arc_tangents = np.tan([abs(a) / 2 for a in angles]).tolist()
    tangents = [0.0, *(r * v for v in arc_tangents), 0.0]
    straights = [s - t0 - t1 for s, t0, t1 in zip(segments, tangents, tangents[1:], strict=False)]
    arcs = _np_sum([r * abs(a) for a in angles])
    return _Geometry(xs, ys, segments, angles, tangents, straights, _np_sum(straights) + arcs)


def _np_sum(values: list[float]) -> float:
    """`np.sum(values)`: numpy adds fewer than 8 values from 0.0 left to right, as `sum` does
    (its pairwise summation starts at 8)."""
    return sum(values, 0.0) if len(values) < 8 else float(np.sum(values))


@dataclass(frozen=True)
class BendPlan:
    """Corner points from the mount (points[0]) to the tip; bends at interior corners."""

    points: Points
    rules: BendRules

    def __post_init__(self) -> None:
        pts = np.asarray(self.points, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 2:
            raise ValueError(f"a bend plan needs at least 2 corner points, got shape {pts.shape}")
        object.__setattr__(self, "points", pts)

    # -- geometry --------------------------------------------------------------------------------
    def _floats(self) -> _Geometry:
        """The plan's geometry, derived once (the optimiser judges, bends and rasterises it)."""
        cached = self.__dict__.get("_geometry")
        if cached is None:
            cached = self.__dict__["_geometry"] = _geometry(self.points, self.rules.centre_radius)
        return cached

    def _cached(self, key: str, make: Callable[[], NDArray[np.float64]]) -> NDArray[np.float64]:
        """A derived array computed once per plan (read-only): the optimiser asks a plan for
        its angles, tangents and bent shape several times per candidate wire."""
        cache = self.__dict__.setdefault("_derived", {})
        if key not in cache:
            value = make()
            value.flags.writeable = False
            cache[key] = value
        return cache[key]

    @property
    def segments(self) -> NDArray[np.float64]:
        return self._cached("segments", lambda: np.array(self._floats().segments))

    @property
    def angles(self) -> NDArray[np.float64]:
        """Signed bend angle at each interior corner [rad]."""
        return self._cached("angles", lambda: np.array(self._floats().angles, dtype=float))

    @property
    def tangents(self) -> NDArray[np.float64]:
        """Tangent length of each bend's arc; 0 for the two ends (n_points,)."""
        return self._cached("tangents", lambda: np.array(self._floats().tangents))

    @property
    def straights(self) -> NDArray[np.float64]:
        """Length of straight wire of each piece once the arcs are bent."""
        return self._cached("straights", lambda: np.array(self._floats().straights))

    @property
    def developed_length(self) -> float:
        """The cut length: straights plus arcs."""
        return self._floats().developed_length

    def bends(self) -> list[Bend]:
        r = self.rules.centre_radius
        angles, straights, t = self.angles, self.straights, self.tangents
        arcs = r * np.abs(angles)
        out: list[Bend] = []
        for i, angle in enumerate(angles, start=1):
            mark = straights[:i].sum() + arcs[: i - 1].sum() + arcs[i - 1] / 2
            u = self.points[i] - self.points[i - 1]
            u = u / max(np.linalg.norm(u), 1e-12)
            normal = np.array([-u[1], u[0]]) * math.copysign(1.0, angle)
            centre = self.points[i] - t[i] * u + r * normal
            out.append(
                Bend(
                    i,
                    (float(self.points[i][0]), float(self.points[i][1])),
                    float(angle),
                    (float(centre[0]), float(centre[1])),
                    float(mark),
                )
            )
        return out

    def fillet(self) -> Points:
        """The bent wire: straights joined by arcs of the centreline radius (the real shape)."""
        return self._bent().copy()

    def _bent(self) -> Points:
        r, step = self.rules.centre_radius, self.rules.arc_step
        g = self._floats()
        return self._cached("fillet", lambda: _fillet(self.points, g.angles, g.tangents, r, step))

    def wire(self, family: str = "fabricated") -> Wire:
        """The bent wire as the simulator executes it, carrying its corners (so fabrication
        bends this plan again, not a re-reading of its shape)."""
        return Wire(self.fillet(), family, self.points)

    @property
    def sha256(self) -> str:
        """One fingerprint of the bent wire's geometry: corners (to the µm wire.json keeps),
        bend radius and wire diameter. result.json, wire.json and the template carry it, so a
        person can see that the wire they bend is the wire that was checked."""
        return geometry_sha256(self.points, self.rules)

    def to_json(self) -> dict:
        return {
            "sha256": self.sha256,
            "corners": self.points.round(6).tolist(),
            "straights_mm": (self.straights * 1000).round(2).tolist(),
            "bend_list": [b.to_json() for b in self.bends()],
        }

    # -- rules -----------------------------------------------------------------------------------
    def violations(self) -> list[Violation]:
        """Every broken rule, the most fundamental first (the order repairs go in)."""
        rules, g, tip = self.rules, self._floats(), len(self.points) - 1
        out = []
        if _off_mount(self.points, rules):
            out.append(Violation("mount", 0, "the wire does not start at the mount"))
        bends = [abs(a) for a in g.angles]
        out += [
            Violation("tiny-bend", i + 1, f"bend of {math.degrees(a):.1f}°")
            for i, a in enumerate(bends)
            if _tiny(a, rules)
        ]
        limit = f"{math.degrees(rules.max_bend_angle):.0f}°"
        out += [
            Violation("sharp-bend", i + 1, f"bend of {math.degrees(a):.0f}° > {limit}")
            for i, a in enumerate(bends)
            if _sharp(a, rules)
        ]
        out += [
            Violation(
                "short-straight",
                k,
                f"straight {k + 1} is {g.straights[k] * 1000:.1f} mm "
                f"< {rules.min_straight * 1000:.0f} mm",
            )
            for k in np.argsort(self.straights).tolist()
            if _short(g.straights[k], rules)
        ]
        if _too_long(g.developed_length, rules):
            out.append(
                Violation(
                    "too-long",
                    tip,
                    f"wire of {g.developed_length * 1000:.0f} mm "
                    f"> {rules.max_length * 1000:.0f} mm",
                )
            )
        wire = self._bent()
        # Corners too: with overlapping arcs (negative straights) the fillet alone can look fine.
        if not (_inside(wire, rules) and _inside(self.points, rules)):
            out.append(Violation("outside", tip, "leaves the tool frame"))
        if _crosses(wire):
            out.append(Violation("crossing", tip, "crosses itself"))
        return out

    def obeys(self) -> bool:
        """The bent wire is a wire (two points or more) and `violations()` is empty; told
        without their messages, the cheapest rule first, stopping at the first one broken (the
        optimiser judges every candidate chain, and shapely's crossing test costs the most)."""
        rules, g = self.rules, self._floats()
        if any(_tiny(abs(a), rules) or _sharp(abs(a), rules) for a in g.angles):
            return False
        if any(_short(s, rules) for s in g.straights) or _too_long(g.developed_length, rules):
            return False
        if _off_mount(self.points, rules) or not _inside(self.points, rules):
            return False
        wire = self._bent()
        return len(wire) >= 2 and _inside(wire, rules) and not _crosses(wire)


def geometry_sha256(corners: ArrayLike, rules: BendRules) -> str:
    """`BendPlan.sha256` of a corner list (rounded to the µm, as every file stores it)."""
    body = {
        "corners": np.round(np.asarray(corners, dtype=float), 6).tolist(),
        "centre_radius_mm": round(rules.centre_radius * 1000, 6),
        "wire_diameter_mm": round(rules.wire_diameter * 1000, 6),
    }
    text = json.dumps(body, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


@dataclass(frozen=True)
class Violation:
    kind: str
    index: int  # corner (bends) or piece (straights) it concerns
    message: str


def _fillet(
    pts: Points, angles: Sequence[float], t: Sequence[float], r: float, step: float
) -> Points:
    """`BendPlan.fillet`: each arc from its tangent point t1 on the incoming piece around the
    centre, `ceil(|α| / step)` chords. In Python floats, a bend at a time (a wire has a few
    bends: numpy's per-call cost would dominate), with the same IEEE operations in the same
    order as the numpy loop it replaced, `np.linspace` spelled out (tests/test_fabricate.py
    compares the two bit for bit): the bent wire decides rasters and clearances downstream."""
    xs, ys = pts[:, 0].tolist(), pts[:, 1].tolist()
    out = [(xs[0], ys[0])]
    for i in range(1, len(xs) - 1):
        dx, dy = xs[i] - xs[i - 1], ys[i] - ys[i - 1]
        norm = max(math.sqrt(dx * dx + dy * dy), 1e-12)
        ux, uy = dx / norm, dy / norm
        a, ti = float(angles[i - 1]), float(t[i])
        t1x, t1y = xs[i] - ti * ux, ys[i] - ti * uy
        sign = math.copysign(1.0, a)
        cx, cy = t1x + r * (-uy * sign), t1y + r * (ux * sign)
        start = math.atan2(t1y - cy, t1x - cx)
        n = max(1, math.ceil(abs(a) / step))
        lin_step = a / n
        for k in range(n + 1):  # start + np.linspace(0.0, a, n + 1)
            lin = a if k == n else (k / n * a if lin_step == 0 else k * lin_step) + 0.0
            phi = start + lin
            out.append((cx + r * math.cos(phi), cy + r * math.sin(phi)))
    out.append((xs[-1], ys[-1]))
    return np.array([out[i] for i in _kept(out)])


def _dedupe(points: Points, eps: float = 1e-9) -> Points:
    return points[_kept(points.tolist(), eps)]


def _kept(points: Sequence[Sequence[float]], eps: float = 1e-9) -> list[int]:
    """Indices of the points farther than `eps` from the point before them (the first always)."""
    steps = [(b[0] - a[0], b[1] - a[1]) for a, b in itertools.pairwise(points)]  # np.diff
    far = [math.sqrt(dx * dx + dy * dy) > eps for dx, dy in steps]  # np.linalg.norm > eps
    return [0, *itertools.compress(range(1, len(points)), far)]


# --- the rules, each once: `violations()` lists what breaks them, `obeys()` stops at the first --
def _off_mount(points: Points, rules: BendRules) -> bool:
    return starts_off_mount(points, rules.mount_radius)


def _tiny(bend: float, rules: BendRules) -> bool:
    """`bend` = |angle|: too small for a hand bender (and for the image) to make."""
    return bend < rules.min_bend_angle


def _sharp(bend: float, rules: BendRules) -> bool:
    return bend > rules.max_bend_angle + 1e-9


def _short(straight: float, rules: BendRules) -> bool:
    return straight < rules.min_straight - 1e-9


def _too_long(developed_length: float, rules: BendRules) -> bool:
    return developed_length > rules.max_length + 1e-9


def _inside(points: Points, rules: BendRules) -> bool:
    """Every point in the tool frame (not where one is NaN, as its numpy min and max said)."""
    (x0, x1), (y0, y1) = rules.x_range, rules.y_range
    y_lo = y0 - 1e-9
    return all(x0 <= x <= x1 and y_lo <= y <= y1 for x, y in points.tolist())


def _crosses(wire: Points) -> bool:
    """A planar wire that crosses (or touches) itself; the costliest rule to check.

    A wire whose x (or y) only ever increases (or only decreases) cannot: its non-adjacent
    pieces have x ranges apart, and adjacent ones meet at their corner alone, which is what
    GEOS's exact predicates find too (tests/test_geometry_exact.py compares). Nine wires in ten
    the optimiser makes are such, and this test is ≈1 µs against GEOS's ≈8 µs.
    """
    xs, ys = wire[:, 0].tolist(), wire[:, 1].tolist()
    if _monotone(xs) or _monotone(ys):
        return False
    return not shapely.is_simple(shapely.linestrings(wire))


def _monotone(values: list[float]) -> bool:
    """Strictly increasing or strictly decreasing, two values or more (False where a NaN is:
    GEOS is then asked, and it refuses a one-point wire as it did)."""
    steps = list(itertools.pairwise(values))
    return bool(steps) and (all(a < b for a, b in steps) or all(a > b for a, b in steps))


# --- repairs ------------------------------------------------------------------------------------
def _delete(points: Points, i: int) -> Points:
    return np.delete(points, i, axis=0)


def _rotate_tail(points: Points, i: int, delta: float) -> Points:
    """Rotate the corners after i about corner i by delta [rad]."""
    c, s = math.cos(delta), math.sin(delta)
    rot = np.array([[c, -s], [s, c]])
    out = points.copy()
    out[i + 1 :] = (points[i + 1 :] - points[i]) @ rot.T + points[i]
    return out


def _shift_tail(points: Points, k: int, amount: float) -> Points:
    """Lengthen piece k (corners k → k+1) by `amount`, moving everything after it rigidly."""
    u = points[k + 1] - points[k]
    u = u / max(np.linalg.norm(u), 1e-12)
    out = points.copy()
    out[k + 1 :] += amount * u
    return out


def _line_intersection(p1: Points, p2: Points, q1: Points, q2: Points) -> Points | None:
    d1, d2 = p2 - p1, q2 - q1
    den = d1[0] * d2[1] - d1[1] * d2[0]
    if abs(den) < 1e-12:
        return None
    s = ((q1[0] - p1[0]) * d2[1] - (q1[1] - p1[1]) * d2[0]) / den
    return p1 + s * d1


def _cut_at(points: Points, length: float) -> Points:
    """The polyline truncated at arc length `length` along its corners."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if length >= s[-1]:
        return points
    length = max(length, 1e-6)  # a wire keeps at least its first millimetre's worth of points
    k = min(int(np.searchsorted(s, length, side="right")) - 1, len(seg) - 1)
    frac = (length - s[k]) / max(seg[k], 1e-12)
    end = points[k] + frac * (points[k + 1] - points[k])
    return _dedupe(np.vstack([points[: k + 1], end]))


def _repairs(plan: BendPlan, v: Violation) -> list[Points]:
    """Candidate corner lists that remove the violation (the caller keeps the least deviating)."""
    pts, rules, n = plan.points, plan.rules, len(plan.points)
    if v.kind == "mount":
        return [np.vstack([np.zeros(2), pts])]
    if v.kind == "tiny-bend":
        return [_delete(pts, v.index)]
    if v.kind == "sharp-bend":
        i = v.index
        a = float(plan.angles[i - 1])
        return [_rotate_tail(pts, i, math.copysign(rules.max_bend_angle, a) - a)]
    if v.kind == "short-straight":
        k = v.index
        deficit = rules.min_straight - float(plan.straights[k])
        options: list[Points] = []
        if k > 0 and k + 1 < n - 1:  # between two bends: merge them or drop one
            q = _line_intersection(pts[k - 1], pts[k], pts[k + 1], pts[k + 2])
            if q is not None and np.linalg.norm(q - (pts[k] + pts[k + 1]) / 2) < 2 * (
                float(plan.segments[k]) + rules.min_straight
            ):
                options.append(np.vstack([pts[:k], q, pts[k + 2 :]]))
            options.append(np.vstack([pts[:k], (pts[k] + pts[k + 1]) / 2, pts[k + 2 :]]))
            options += [_delete(pts, k), _delete(pts, k + 1)]
        elif k == 0 and n > 2:  # from the mount to the first bend
            options.append(_delete(pts, 1))
        elif k == n - 2 and n > 2:  # from the last bend to the tip
            options += [_delete(pts, n - 1), _delete(pts, n - 2)]
        options.append(_shift_tail(pts, k, deficit + 1e-6))  # or lengthen the piece
        return options
    if v.kind == "too-long":
        over = plan.developed_length - rules.max_length
        total = float(plan.segments.sum())
        return [_cut_at(pts, total - over - 1e-6)]
    if v.kind in ("outside", "crossing"):
        return [_cut_at(pts, _first_bad_length(plan, v.kind))]
    raise ValueError(f"unknown violation kind {v.kind!r}")


def _first_bad_length(plan: BendPlan, kind: str) -> float:
    """Arc length along the corners just before the wire first leaves the frame / crosses itself."""
    pts = plan.points
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    total = float(seg.sum())
    lo, hi = 0.0, total
    ok: Callable[[Points], bool]
    if kind == "outside":

        def ok(p: Points) -> bool:
            return _inside(BendPlan(p, plan.rules).fillet(), plan.rules) and _inside(p, plan.rules)
    else:

        def ok(p: Points) -> bool:
            return not _crosses(BendPlan(p, plan.rules).fillet())

    for _ in range(30):  # bisection: fillets change with the cut, so no closed form
        mid = (lo + hi) / 2
        if ok(_cut_at(pts, mid)):
            lo = mid
        else:
            hi = mid
    return lo


def deviation(a: ArrayLike, b: ArrayLike) -> float:
    """Symmetric Hausdorff distance between two polylines [m]."""
    return float(shapely.hausdorff_distance(LineString(a), LineString(b), densify=0.1))


class RulesError(FabricationError):
    """No rule-abiding wire was found near the requested shape."""


_HARD = {"too-long", "outside", "crossing"}


def enforce(
    points: ArrayLike, rules: BendRules, max_steps: int = 300
) -> tuple[BendPlan, list[str]]:
    """The rule-abiding plan closest to `points` (corner list), and what was changed and why.

    One violation is repaired at a time, choosing among its candidate repairs the one whose bent
    wire deviates least from the requested shape. Every repair either removes a corner, shortens
    the wire, or lengthens one piece without touching any angle, so the loop ends.
    """
    ref = np.asarray(points, dtype=float)
    plan = BendPlan(_dedupe(ref), rules)
    notes: list[str] = []
    seen: set[bytes] = set()
    for _ in range(max_steps):
        found = plan.violations()
        if not found:
            return plan, notes
        key = plan.points.round(9).tobytes()
        if key in seen:  # repairs going round in circles: no nearby shape obeys every rule
            break
        seen.add(key)
        v = found[0]
        hard = {f.kind for f in found} & _HARD
        best: tuple[tuple[int, float], BendPlan] | None = None
        for cand in _repairs(plan, v):
            cand = _dedupe(cand)
            if len(cand) < 2:
                continue
            c_plan = BendPlan(cand, rules)
            # A repair that makes the wire too long, leave the frame or cross itself only moves
            # the problem (and could undo the cut that fixed it): rank it last.
            new_hard = {f.kind for f in c_plan.violations()} & _HARD
            score = (len(new_hard - hard), deviation(c_plan.fillet(), ref))
            if best is None or score < best[0]:
                best = (score, c_plan)
        if best is None:
            break
        notes.append(f"{v.kind}: {v.message}")
        plan = best[1]
    raise RulesError(
        "could not make the wire obey the bending rules "
        f"(last problem: {plan.violations()[0].message if plan.violations() else 'none'})"
    )
