"""The optimiser's wire geometry as it was written first: one bend, one wire, one task at a time.

Kept as the reference the faster versions (all bends, all candidates and tasks at once; a crop
of the raster) must match bit for bit: the same seeds must give the same wires, rasters, scores
and answers. Used by tests/test_geometry_exact.py only.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
from numpy.typing import NDArray
from shapely.geometry import LineString

from toolstudio.config import RigConfig
from toolstudio.fabricate.rules import BendPlan, BendRules, _Geometry
from toolstudio.geometry import joint_positions, tool_frame
from toolstudio.imaging import clean_and_resize
from toolstudio.optimize.chain import MAX_PIECES, MIN_LENGTH, Chain
from toolstudio.optimize.geometry_checks import SWEEP_POSES, ToolShape
from toolstudio.wire import Wire, WireError, _bspline_basis


def fillet(pts: NDArray, angles: NDArray, t: NDArray, r: float, step: float) -> NDArray:
    """`BendPlan.fillet`'s first loop: a bend at a time, in numpy."""
    out = [pts[0]]
    for i in range(1, len(pts) - 1):
        d = pts[i] - pts[i - 1]
        # √(dx² + dy²) as np.linalg.norm gave it on AVX2 machines; not norm itself, whose BLAS
        # dot fuses the multiply-add on AVX-512 machines (a last bit off there).
        u1 = d / max(float(np.sqrt(np.sum(d * d))), 1e-12)
        a = float(angles[i - 1])
        t1 = pts[i] - t[i] * u1
        normal = np.array([-u1[1], u1[0]]) * math.copysign(1.0, a)
        centre = t1 + r * normal
        start = math.atan2(*(t1 - centre)[::-1])
        n = max(1, math.ceil(abs(a) / step))
        phi = start + np.linspace(0.0, a, n + 1)
        out.extend(centre + r * np.stack([np.cos(phi), np.sin(phi)], axis=1))
    out.append(pts[-1])
    return dedupe(np.asarray(out))


def rasterize(wire: Wire, rig: RigConfig) -> NDArray[np.uint8]:
    """`rasterize` cleaning and resizing the whole supersampled mask."""
    cam = rig.camera
    frame = tool_frame(rig).scaled(cam.supersample)
    thickness = max(1, round(rig.tool.wire_diameter / frame.pixel_size[0]))
    pts = np.round((frame.to_pixel(wire.points) - 0.5) * (1 << 4)).astype(np.int32)
    mask = np.zeros((frame.size, frame.size), np.uint8)
    cv2.polylines(mask, [pts], False, 255, thickness, cv2.LINE_8, 4)
    return clean_and_resize(mask, rig.tool.image_size, cam.tool_coverage, cam.morph_kernel)


def point_segment_distance(p: NDArray, a: NDArray, b: NDArray) -> NDArray:
    p = np.asarray(p, dtype=float)
    ax, ay, bx, by = a[..., 0], a[..., 1], b[..., 0], b[..., 1]
    abx, aby = bx - ax, by - ay
    px, py = p[..., 0], p[..., 1]
    denom = np.maximum(abx * abx + aby * aby, 1e-18)
    t = np.clip(((px - ax) * abx + (py - ay) * aby) / denom, 0.0, 1.0)
    dx, dy = px - (ax + t * abx), py - (ay + t * aby)
    return np.sqrt(dx * dx + dy * dy)


def clearance_poses(rig: RigConfig, wire: Wire | None, thetas: NDArray, xy: NDArray) -> NDArray:
    """`collision.clearance_poses` for one wire."""
    thetas = np.atleast_2d(np.asarray(thetas, dtype=float))
    p = np.asarray(xy, dtype=float)
    joints = joint_positions(rig, thetas)
    d = point_segment_distance(p, joints[:, :-1], joints[:, 1:]) - rig.arm.link_radius
    gap = d.min(axis=1)
    if wire is not None:
        tip, phi = joints[:, -1], thetas.sum(axis=1)
        c, s = np.cos(phi)[:, None], np.sin(phi)[:, None]
        q = wire.points
        wx = tip[:, :1] + c * q[None, :, 0] - s * q[None, :, 1]
        wy = tip[:, 1:] + s * q[None, :, 0] + c * q[None, :, 1]
        pts = np.stack([wx, wy], axis=-1)
        dw = point_segment_distance(p, pts[:, :-1], pts[:, 1:]) - rig.tool.wire_diameter / 2
        gap = np.minimum(gap, dw.min(axis=1))
    return gap - rig.object.radius


def start_and_contact(shape: ToolShape, u: NDArray, xy: NDArray) -> tuple[NDArray, NDArray]:
    """`geometry_checks.start_and_contact` for one tool, every pose measured."""
    u = np.atleast_2d(u)
    n = u.shape[1] // 2
    s = np.linspace(0.0, 1.0, SWEEP_POSES)[None, :, None]
    poses = (u[:, None, :n] + s * (u[:, None, n:] - u[:, None, :n])).reshape(-1, n)
    xy = np.asarray(xy, dtype=float)
    gap = clearance_poses(shape.rig, shape.wire, poses, xy)
    if shape._pixels is not None and len(shape._pixels):  # a tool image: its white pixels
        tip, phi = joint_positions(shape.rig, poses)[:, -1], poses.sum(axis=1)
        c, s = np.cos(phi)[:, None], np.sin(phi)[:, None]
        q = shape._pixels
        wx = tip[:, :1] + c * q[None, :, 0] - s * q[None, :, 1]
        wy = tip[:, 1:] + s * q[None, :, 0] + c * q[None, :, 1]
        d = np.hypot(wx - xy[0], wy - xy[1]).min(axis=1) - shape._half - shape.rig.object.radius
        gap = np.minimum(gap, d)
    gap = gap.reshape(len(u), -1)
    return gap[:, 0], gap[:, 1:].min(axis=1)


def penalties(
    shape: ToolShape, u: NDArray, start: NDArray, moves: bool, margin: float, penalty: float
) -> tuple[NDArray, NDArray, NDArray]:
    gap0, gap_move = start_and_contact(shape, u, start)
    infeasible = gap0 < margin
    no_contact = (gap_move > 0) if moves else np.zeros(len(gap0), dtype=bool)
    return penalty * (infeasible.astype(float) + no_contact.astype(float)), infeasible, no_contact


def search_penalties(search, population, u_np: NDArray, lost: NDArray) -> tuple[NDArray, int, int]:
    """`_Search._penalties` as first written: a member and a task at a time."""
    starts, cfg = search.starts, search.cfg
    n_infeasible = n_no_contact = 0
    pen = lost.copy()
    for i, m in enumerate(population):
        m.u = u_np[i * starts : (i + 1) * starts]
        for k, task in enumerate(search.problem.tasks):
            pk, inf, noc = penalties(
                m.shape, m.u[:, k], np.asarray(task.start), search.moves[k],
                cfg.start_margin, cfg.penalty,
            )  # fmt: skip
            pen[i * starts : (i + 1) * starts, k] += pk
            n_infeasible += int(inf.sum())
            n_no_contact += int(noc.sum())
    return pen, n_infeasible, n_no_contact


# --- the chain search's wire geometry as first written: numpy for every few-point array ---------
def dedupe(points: NDArray, eps: float = 1e-9) -> NDArray:
    """`rules._dedupe`: a mask of the norms of `np.diff`."""
    keep = np.concatenate([[True], np.linalg.norm(np.diff(points, axis=0), axis=1) > eps])
    return points[keep]


def geometry(points: NDArray, r: float) -> _Geometry:
    """`rules._geometry` from the numpy arrays `BendPlan` first derived."""
    segments = np.linalg.norm(np.diff(points, axis=0), axis=1)
    if len(points) < 3:
        angles = np.zeros(0)
    else:
        d = np.diff(points, axis=0)
        a, b = d[:-1], d[1:]
        angles = np.arctan2(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0], np.sum(a * b, axis=1))
    tangents = np.zeros(len(points))
    tangents[1:-1] = r * np.tan(np.abs(angles) / 2)
    straights = segments - tangents[:-1] - tangents[1:]
    developed = float(straights.sum() + (r * np.abs(angles)).sum())
    xs, ys = points[:, 0].tolist(), points[:, 1].tolist()
    arrays = (segments, angles, tangents, straights)
    return _Geometry(xs, ys, *(v.tolist() for v in arrays), developed)


def inside(points: NDArray, rules: BendRules) -> bool:
    (x0, x1), (y0, y1) = rules.x_range, rules.y_range
    x, y = points[:, 0], points[:, 1]
    return bool(x.min() >= x0 and x.max() <= x1 and y.min() >= y0 - 1e-9 and y.max() <= y1)


def violations(points: NDArray, rules: BendRules) -> list[tuple[str, int, str]]:
    """`BendPlan.violations` as (kind, index, message), each rule tested on numpy arrays."""
    g = geometry(points, rules.centre_radius)
    angles, straights = np.abs(np.array(g.angles, dtype=float)), np.array(g.straights)
    out = []
    if np.linalg.norm(points[0]) > rules.mount_radius:
        out.append(("mount", 0, "the wire does not start at the mount"))
    for i in np.flatnonzero(angles < rules.min_bend_angle):
        out.append(("tiny-bend", int(i) + 1, f"bend of {math.degrees(angles[i]):.1f}°"))
    top = math.degrees(rules.max_bend_angle)
    for i in np.flatnonzero(angles > rules.max_bend_angle + 1e-9):
        out.append(
            ("sharp-bend", int(i) + 1, f"bend of {math.degrees(angles[i]):.0f}° > {top:.0f}°")
        )
    for k in np.argsort(straights):
        if straights[k] < rules.min_straight - 1e-9:
            mm = f"{straights[k] * 1000:.1f} mm < {rules.min_straight * 1000:.0f} mm"
            out.append(("short-straight", int(k), f"straight {k + 1} is {mm}"))
    end = len(points) - 1
    if g.developed_length > rules.max_length + 1e-9:
        mm = f"{g.developed_length * 1000:.0f} mm > {rules.max_length * 1000:.0f} mm"
        out.append(("too-long", end, f"wire of {mm}"))
    wire = bent(points, rules)
    if not (inside(wire, rules) and inside(points, rules)):
        out.append(("outside", end, "leaves the tool frame"))
    if not LineString(wire).is_simple:
        out.append(("crossing", end, "crosses itself"))
    return out


def bent(points: NDArray, rules: BendRules) -> NDArray:
    """`BendPlan.fillet` of the numpy geometry."""
    g = geometry(points, rules.centre_radius)
    tangents = np.array(g.tangents)
    return fillet(
        points, np.array(g.angles, dtype=float), tangents, rules.centre_radius, rules.arc_step
    )


def check_fits(wire: Wire, rig: RigConfig) -> None:
    """`Wire.check_fits`: the norm of the start, each coordinate's min and max."""
    tc = rig.tool
    if np.linalg.norm(wire.points[0]) > tc.mount_radius:
        raise WireError(
            f"wire starts {np.linalg.norm(wire.points[0]) * 1000:.1f} mm from the mount; "
            f"it must start within {tc.mount_radius * 1000:.0f} mm of the tool-frame origin"
        )
    x, y = wire.points[:, 0], wire.points[:, 1]
    if x.min() < tc.x_range[0] or x.max() > tc.x_range[1] or y.min() < tc.y_range[0] - 1e-9:
        raise WireError("wire leaves the tool frame (x_t, y_t ranges of the rig's [tool])")
    if y.max() > tc.y_range[1]:
        raise WireError("wire leaves the tool frame beyond y_t max")


def chain_points(chain: Chain) -> NDArray:
    """`Chain.points`: a numpy pair per corner."""
    pts = [np.zeros(2)]
    h = chain.heading
    for i, seg in enumerate(chain.lengths):
        if i > 0:
            h += chain.turns[i - 1]
        pts.append(pts[-1] + seg * np.array([-math.sin(h), math.cos(h)]))
    return np.round(np.array(pts, dtype=np.float64), 6).astype(np.float64)


def turtle(lengths, turns, heading: float) -> NDArray:
    """`wire.turtle`: a numpy pair per corner."""
    pts = [np.zeros(2)]
    h = heading
    for i, seg in enumerate(np.asarray(lengths, dtype=float)):
        if i > 0:
            h += float(np.asarray(turns)[i - 1])
        pts.append(pts[-1] + seg * np.array([-math.sin(h), math.cos(h)]))
    return np.array(pts)


def pick(rng: np.random.Generator, options: tuple[float, ...]) -> float:
    return rng.choice(list(options))


def spline_curve(ctrl: NDArray) -> NDArray:
    """`wire._spline_curve`: the basis worked out for every curve, summed a term at a time."""
    k, degree = len(ctrl), 3
    knots = np.concatenate([np.zeros(degree), np.linspace(0, 1, k - degree + 1), np.ones(degree)])
    ell, h = _bspline_basis(knots, degree, np.linspace(0, 1, 200))
    out = np.zeros((len(ell), 2))
    for a in range(degree + 1):
        out += ctrl[ell - degree + a] * h[:, a : a + 1]
    return out


def fits(chain: Chain, rig: RigConfig) -> bool:
    """`chain.fits`: the bent wire made a `Wire` and checked, then every rule listed."""
    rules = BendRules.from_rig(rig)
    try:
        pts = BendPlan(chain_points(chain), rules).points
        check_fits(Wire(bent(pts, rules), "chain", pts), rig)
    except (WireError, ValueError):
        return False
    return not violations(pts, rules)


def _piece_minimum(turns: list[float], k: int, rules: BendRules) -> float:
    r = rules.centre_radius
    ends = [turns[j] for j in (k - 1, k) if 0 <= j < len(turns)]
    return rules.min_straight + sum(r * math.tan(abs(a) / 2) for a in ends) + 2e-6


def repair(chain: Chain, rig: RigConfig) -> Chain:
    """`chain.repair` with numpy's clip and angle, each piece's minimum from its bends."""
    tc, rules = rig.tool, BendRules.from_rig(rig)
    lengths = list(chain.lengths)
    turns = [float(np.clip(a, -tc.max_bend_angle, tc.max_bend_angle)) for a in chain.turns]
    for k in range(len(turns) - 1, -1, -1):
        if abs(turns[k]) < rules.min_bend_angle:
            lengths[k] += lengths.pop(k + 1)
            turns.pop(k)
    while len(lengths) > MAX_PIECES:
        k = int(np.argmin(np.abs(turns)))
        lengths[k] += lengths.pop(k + 1)
        turns.pop(k)
    i = 0
    while len(lengths) > 1 and i < len(lengths):
        if not lengths[i] < _piece_minimum(turns, i, rules):
            i += 1
            continue
        into = i - 1 if i > 0 else 1  # the neighbour that takes piece i
        lengths[into] += lengths[i]
        lengths.pop(i)
        turns.pop(i - 1 if i > 0 else i)
        i = max(i - 1, 0)
    lengths = [max(v, _piece_minimum(turns, k, rules)) for k, v in enumerate(lengths)]
    total = sum(lengths)
    if total > tc.max_length or total < MIN_LENGTH:
        s = min(max(total, MIN_LENGTH), tc.max_length) / total
        lengths = [max(v * s, _piece_minimum(turns, k, rules)) for k, v in enumerate(lengths)]
    heading = float(np.angle(np.exp(1j * chain.heading)))
    return Chain(heading, tuple(float(v) for v in lengths), tuple(turns))


def chain_from_wire(wire: Wire, rig: RigConfig, tolerance: float = 0.002) -> Chain:
    """`chain.chain_from_wire` on numpy arrays."""
    pts = np.asarray(wire.points, dtype=np.float64)
    approx = cv2.approxPolyDP(pts.astype(np.float32).reshape(-1, 1, 2), tolerance, False)
    v = approx.reshape(-1, 2).astype(np.float64)
    v[0] = 0.0
    seg = np.diff(v, axis=0)
    lengths = np.linalg.norm(seg, axis=1)
    seg, lengths = seg[lengths > 1e-6], lengths[lengths > 1e-6]
    if len(lengths) == 0:
        raise WireError("cannot make a chain of a wire with no length")
    headings = np.arctan2(-seg[:, 0], seg[:, 1])
    turns = np.angle(np.exp(1j * np.diff(headings)))
    return repair(Chain(float(headings[0]), tuple(lengths), tuple(turns)), rig)


def jitter(rng, heading: float, turns: list[float], lengths: list[float]):
    """`chain._jitter`: a draw a number."""
    scale = rng.choice([0.3, 1.0])
    heading += float(rng.normal(0.0, 0.15 * scale))
    turns = [t + float(rng.normal(0.0, 0.3 * scale)) for t in turns]
    lengths = [v * float(np.exp(rng.normal(0.0, 0.15 * scale))) for v in lengths]
    return heading, turns, lengths


def old_search(m) -> None:
    """Swap the chain search's first implementation in (`m`: a pytest monkeypatch)."""
    from toolstudio import wire as wire_module
    from toolstudio.fabricate import rules
    from toolstudio.optimize import chain

    for name, value in (("fits", fits), ("repair", repair), ("chain_from_wire", chain_from_wire)):
        m.setattr(chain, name, value)
    m.setattr(chain, "_jitter", jitter)
    m.setattr(Chain, "points", chain_points)
    m.setattr(Chain, "plan", lambda self, rig: BendPlan(self.points(), BendRules.from_rig(rig)))
    m.setattr(rules, "_geometry", geometry)
    m.setattr(rules, "_fillet", fillet)
    m.setattr(BendPlan, "_cached", lambda self, key, make: make())
    for name, value in (("turtle", turtle), ("pick", pick), ("_spline_curve", spline_curve)):
        m.setattr(wire_module, name, value)
    m.setattr(Wire, "check_fits", check_fits)
