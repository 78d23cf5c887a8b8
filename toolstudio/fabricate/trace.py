"""Tool image → one-stroke wire design: skeleton, graph, path from the mount, bridges, fit.

The optimised pixels are a drawing, not a wire: they may branch, break into pieces or carry
stray blobs (the paper's variant fragments badly)). So:
1. skeletonise the white pixels (scikit-image) and make the skeleton an 8-connected graph
   (networkx) with edge lengths in metres;
2. bridge pieces that broke apart: between every two skeleton pieces the shortest bridge, when it
   is shorter than `max_gap`, becomes an edge (the bridge is real wire, so it costs its length);
3. every path of the shortest-path tree from the mount is a candidate one-stroke wire (a wire
   cannot branch); the few that cover most white pixels within `max_length` are fitted;
4. fitting: Douglas–Peucker (shapely) gives corners, a least-squares fit of the corners to the
   white pixels (scipy) undoes the half-pixel bias of the skeleton, then the bending rules are
   enforced (`rules.enforce`);
5. the candidate whose bent wire, rasterised like a camera image, has the lowest d_chamfer to the
   tool image wins: the paper's own acceptance measure decides.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import networkx as nx
import numpy as np
from numpy.typing import NDArray
from scipy import ndimage, optimize
from scipy.spatial.distance import cdist
from shapely.geometry import LineString
from skimage.morphology import skeletonize

from toolstudio.config import RigConfig
from toolstudio.fabricate.errors import FabricationError
from toolstudio.fabricate.rules import BendPlan, BendRules, RulesError, enforce
from toolstudio.geometry import ImageFrame, tool_frame
from toolstudio.imaging import Image, chamfer, distance_to_white
from toolstudio.wire import Wire, rasterize

Node = tuple[int, int]  # (row, col) of a skeleton pixel


@dataclass(frozen=True)
class TraceConfig:
    """Choices of the tracer; the defaults suit the 64×64, 4.7 mm/px tool image."""

    mount_reach: float = 0.015  # a white pixel centre must lie this close to the mount [m]
    max_gap: float = 0.04  # longest bridge between two broken skeleton pieces [m]
    simplify_px: float = 1.0  # Douglas–Peucker tolerance [px]
    candidates: int = 4  # paths fitted in full and compared by d_chamfer
    cover_px: float = 1.5  # a white pixel this close to a path counts as covered [px]
    refine: bool = True  # least-squares fit of the corners to the white pixels
    prune_tol: float = 0.03  # a corner whose removal costs less fit than this [px²] is dropped


@dataclass
class Trace:
    """The chosen design and how it was found (for the report)."""

    plan: BendPlan
    chamfer: float
    path: NDArray[np.float64]  # the skeleton path it came from (tool frame, m), mount first
    bridges: list[float] = field(default_factory=list)  # length of each bridge on the path [m]
    adjustments: list[str] = field(default_factory=list)  # rule repairs


def binarize(tool_image: NDArray, rig: RigConfig) -> Image:
    """A 0/1 tool image of the rig's size from a bool, 0/1 or 0..255 array; refuse anything else."""
    img = np.asarray(tool_image)
    size = rig.tool.image_size
    if img.ndim == 3 and img.shape[2] in (1, 3, 4):
        img = img[..., 0]
    if img.shape != (size, size):
        raise FabricationError(
            f"tool image has shape {img.shape}; expected {size}×{size} (the rig's tool image "
            "size): pass the optimizer's tool image, not a camera frame"
        )
    if not np.all(np.isfinite(img)):
        raise FabricationError("tool image has non-finite values")
    threshold = 127 if img.max(initial=0) > 1 else 0.5
    return (img > threshold).astype(np.uint8)


def _skeleton_graph(img: Image, frame: ImageFrame) -> nx.Graph:
    skel = skeletonize(img.astype(bool))
    rows, cols = np.nonzero(skel)
    g = nx.Graph()
    for r, c in zip(rows.tolist(), cols.tolist(), strict=True):
        g.add_node((r, c), xy=frame.to_metres(np.array([c + 0.5, r + 0.5])))
    px = frame.pixel_size[0]
    for r, c in list(g.nodes):
        for dr, dc in ((0, 1), (1, 0), (1, 1), (1, -1)):
            other = (r + dr, c + dc)
            if other in g:
                g.add_edge((r, c), other, weight=px * float(np.hypot(dr, dc)), bridge=False)
    return g


def _bridge(g: nx.Graph, max_gap: float) -> None:
    """Join skeleton pieces: the shortest link between every two pieces closer than max_gap."""
    pieces = [list(c) for c in nx.connected_components(g)]
    xy = [np.array([g.nodes[n]["xy"] for n in p]) for p in pieces]
    for i, j in itertools.combinations(range(len(pieces)), 2):
        d = cdist(xy[i], xy[j])
        k = int(np.argmin(d))
        a, b = divmod(k, d.shape[1])
        if d[a, b] <= max_gap:
            g.add_edge(pieces[i][a], pieces[j][b], weight=float(d[a, b]), bridge=True)


def _start_node(g: nx.Graph, img: Image, frame: ImageFrame, cfg: TraceConfig) -> Node:
    if not img.any():
        raise FabricationError(
            "the tool image is empty: there is no tool to fabricate (did the optimization "
            "delete every pixel? rerun it, or give a tool with --tool)"
        )
    rows, cols = np.nonzero(img)
    centres = frame.to_metres(np.stack([cols + 0.5, rows + 0.5], axis=1))
    dist = np.linalg.norm(centres, axis=1)
    if dist.min() > cfg.mount_reach:
        k = int(np.argmin(dist))
        raise FabricationError(
            f"the tool image does not touch the mount: its nearest white pixel (row {rows[k]}, "
            f"col {cols[k]}) is {dist[k] * 1000:.0f} mm from the mount at the bottom centre, "
            f"more than {cfg.mount_reach * 1000:.0f} mm; a wire must start at the mount, so "
            "re-optimize with the tool connected to it"
        )
    nodes = list(g.nodes)
    xy = np.array([g.nodes[n]["xy"] for n in nodes])
    return nodes[int(np.argmin(np.linalg.norm(xy, axis=1)))]


def _truncate(points: NDArray, length: float) -> NDArray:
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    return points[s <= length + 1e-12]


def _candidates(
    g: nx.Graph, start: Node, img: Image, frame: ImageFrame, rules: BendRules, cfg: TraceConfig
) -> list[tuple[NDArray, list[float]]]:
    """Paths of the shortest-path tree from the start, the best covering first."""
    _, paths = nx.single_source_dijkstra(g, start, weight="weight")
    parents = {p[-2] for p in paths.values() if len(p) > 1}
    leaves = [n for n in paths if n not in parents]
    rows, cols = np.nonzero(img)
    white = frame.to_metres(np.stack([cols + 0.5, rows + 0.5], axis=1))
    reach = cfg.cover_px * frame.pixel_size[0]
    scored = []
    for leaf in leaves:
        nodes = paths[leaf]
        xy = np.vstack([np.zeros(2), [g.nodes[n]["xy"] for n in nodes]])
        xy = _truncate(xy, rules.max_length)
        if len(xy) < 2:
            continue
        covered = int((cdist(white, xy).min(axis=1) <= reach).sum())
        bridges = [
            g.edges[a, b]["weight"] for a, b in itertools.pairwise(nodes) if g.edges[a, b]["bridge"]
        ]
        scored.append((covered, -sum(bridges), xy, bridges))
    scored.sort(key=lambda s: (s[0], s[1]), reverse=True)
    return [(xy, br) for _, _, xy, br in scored[: cfg.candidates]]


def _simplify(points: NDArray, tol: float) -> NDArray:
    return np.asarray(LineString(points).simplify(tol, preserve_topology=False).coords)


class _PixelFit:
    """How well corner lists fit the white pixels, and a local least-squares fit of the corners.

    The skeleton of a 2-px-wide line sits half a pixel off its centre and stops short of its
    ends; pulling the wire towards every white pixel near it (squared distance, capped at 1.5 px
    so other branches do not pull) and pushing it off black pixels recentres it and restores the
    tip. Units are pixels; the mount (first corner) never moves.
    """

    cap = 1.5  # [px]
    reach = 2.0  # trust region of each corner [px]

    def __init__(self, img: Image, frame: ImageFrame, rules: BendRules) -> None:
        self.frame = frame
        self.px = frame.pixel_size[0]
        rows, cols = np.nonzero(img)
        self.white = frame.to_metres(np.stack([cols + 0.5, rows + 0.5], axis=1)) / self.px
        self.dt = distance_to_white(img).astype(float)
        self.lo = np.array([rules.x_range[0], rules.y_range[0]]) / self.px
        self.hi = np.array([rules.x_range[1], rules.y_range[1]]) / self.px
        self.s = np.linspace(0.0, 1.0, 12)[None, None, :, None]

    def _fit(self, corners: NDArray) -> tuple[NDArray, NDArray]:
        """Pixel term of K corner lists (K, m, 2) and its gradient (K, m, 2).

        Mean over white pixels of min(d², cap²), d the distance to the nearest segment; by the
        envelope theorem its gradient moves only the two ends of that nearest segment.
        """
        a, b = corners[:, :-1], corners[:, 1:]  # (K, S, 2)
        w = self.white[None, :, None, :]  # (1, N, 1, 2)
        ab = (b - a)[:, None]  # (K, 1, S, 2)
        t = np.sum((w - a[:, None]) * ab, axis=-1) / np.maximum(np.sum(ab * ab, axis=-1), 1e-18)
        t = np.clip(t, 0.0, 1.0)  # (K, N, S)
        diff = w - (a[:, None] + t[..., None] * ab)  # (K, N, S, 2)
        d2 = np.sum(diff * diff, axis=-1)
        j = np.argmin(d2, axis=2)  # nearest segment of each white pixel (K, N)
        k_idx, n_idx = np.indices(j.shape)
        d2min = d2[k_idx, n_idx, j]
        n = self.white.shape[0]
        active = (d2min < self.cap**2)[..., None]
        g = -2.0 * diff[k_idx, n_idx, j] * active / n  # ∂/∂(closest point) (K, N, 2)
        tj = t[k_idx, n_idx, j][..., None]
        grad = np.zeros_like(corners)
        np.add.at(grad, (k_idx, j), g * (1.0 - tj))
        np.add.at(grad, (k_idx, j + 1), g * tj)
        return np.minimum(d2min, self.cap**2).mean(axis=1), grad

    def _off(self, corners: NDArray) -> NDArray:
        """Black-pixel term of K corner lists: mean squared distance-to-white along the wire."""
        a, b = corners[:, :-1], corners[:, 1:]
        samples = a[:, :, None, :] + self.s * (b - a)[:, :, None, :]
        colrow = self.frame.to_pixel(samples.reshape(-1, 2) * self.px)
        off = ndimage.map_coordinates(
            self.dt, [colrow[:, 1] - 0.5, colrow[:, 0] - 0.5], order=1, mode="nearest"
        ).reshape(samples.shape[:3])
        seg = np.linalg.norm(b - a, axis=2)
        weights = seg / np.maximum(seg.sum(axis=1, keepdims=True), 1e-9)
        return (weights * (off * off).mean(axis=2)).sum(axis=1)

    def costs(self, corners: NDArray) -> NDArray:
        """Cost of K corner lists (K, m, 2) in px."""
        return self._fit(corners)[0] + self._off(corners)

    def cost(self, points: NDArray) -> float:
        return float(self.costs(points[None] / self.px)[0])

    def refine(self, points: NDArray, maxiter: int = 60) -> tuple[NDArray, float]:
        """Corners (m, 2) [m] moved to fit the pixels, and their cost."""
        mount = points[:1] / self.px
        x0 = (points[1:] / self.px).ravel()
        n, h = len(x0), 1e-4

        def cost_and_grad(x: NDArray) -> tuple[float, NDArray]:
            pts = np.vstack([mount, x.reshape(-1, 2)])[None]
            fit, g_fit = self._fit(pts)
            # The black-pixel term samples a bilinear image: central differences, all at once.
            flat = np.vstack([x + np.eye(n) * h, x - np.eye(n) * h])
            batch = np.concatenate(
                [np.broadcast_to(mount, (2 * n, 1, 2)), flat.reshape(2 * n, -1, 2)], axis=1
            )
            off = self._off(batch)
            g = g_fit[0, 1:].ravel() + (off[:n] - off[n:]) / (2 * h)
            return float(fit[0] + self._off(pts)[0]), g

        # Left free, a corner can fold the wire back over itself where that covers pixels more
        # cheaply: the fit only recentres, within `reach` of where the skeleton put it.
        lo, hi, r = self.lo, self.hi, self.reach
        bounds = [(max(lo[k % 2], v - r), min(hi[k % 2], v + r)) for k, v in enumerate(x0.tolist())]
        res = optimize.minimize(
            cost_and_grad,
            x0,
            jac=True,
            method="TNC",
            bounds=bounds,
            options={"maxfun": maxiter, "ftol": 1e-6},
        )
        return np.vstack([points[:1], res.x.reshape(-1, 2) * self.px]), float(res.fun)

    def prune(self, points: NDArray, tol: float) -> NDArray:
        """Drop corners the pixels do not need (skeleton hooks at tips, wobbles at corners).

        Every needless bend is work for the person bending and a chance to get it wrong. The
        corner whose removal costs least (without refitting, all candidates in one call) is
        removed and the rest refitted; it stays removed if the cost rose by less than `tol` px².
        """
        points, cost = self.refine(points)
        while len(points) > 2:
            drops = np.stack([np.delete(points, i, axis=0) for i in range(1, len(points) - 1)])
            order = np.argsort(self.costs(drops / self.px))
            for i in order[:2]:
                cand, c = self.refine(drops[i])
                if c <= cost + tol:
                    points, cost = cand, min(cost, c)
                    break
            else:
                return points
        return points


def fit_plan(
    path: NDArray, img: Image, rig: RigConfig, rules: BendRules, cfg: TraceConfig, prune: bool
) -> tuple[BendPlan, float, list[str]]:
    """One candidate path → the rule-abiding plan, its d_chamfer to the image, the repairs made."""
    frame = tool_frame(rig)
    corners = _simplify(path, cfg.simplify_px * frame.pixel_size[0])
    fit = _PixelFit(img, frame, rules)
    if cfg.refine and prune:
        corners = fit.prune(corners, cfg.prune_tol)
    elif cfg.refine:
        corners = fit.refine(corners)[0]
    plan, notes = enforce(corners, rules)
    d = chamfer(rasterize(Wire(plan.fillet()), rig), img)
    return plan, d, notes


def trace(
    tool_image: NDArray, rig: RigConfig, rules: BendRules, cfg: TraceConfig | None = None
) -> Trace:
    """The best rule-abiding one-stroke design for a tool image (see the module docstring)."""
    cfg = cfg or TraceConfig()
    img = binarize(tool_image, rig)
    frame = tool_frame(rig)
    g = _skeleton_graph(img, frame)
    start = _start_node(g, img, frame, cfg)
    _bridge(g, cfg.max_gap)
    fitted: list[tuple[float, NDArray, list[float]]] = []
    unbendable = 0
    for path, bridges in _candidates(g, start, img, frame, rules, cfg):
        if np.linalg.norm(np.diff(path, axis=0), axis=1).sum() < rules.min_straight:
            continue
        try:
            _, d, _ = fit_plan(path, img, rig, rules, cfg, prune=False)
        except RulesError:
            unbendable += 1  # no bendable wire near this path; another candidate may do
            continue
        fitted.append((d, path, bridges))
    # Only the winner is pruned of needless corners (pruning is the slow part); should its
    # pruned shape have no bendable neighbour, the runner-up is tried.
    for _, path, bridges in sorted(fitted, key=lambda f: f[0]):
        try:
            plan, d, notes = fit_plan(path, img, rig, rules, cfg, prune=True)
        except RulesError:
            continue
        return Trace(plan, d, path, bridges, notes)
    if fitted or unbendable:
        raise FabricationError(
            "no wire that obeys the bending rules follows this tool image (every path from the "
            "mount needs bends the rules forbid); re-optimize with the connected variant"
        )
    raise FabricationError(
        "the white pixels connected to the mount are shorter than the shortest straight a "
        f"wire can have ({rules.min_straight * 1000:.0f} mm): no wire can follow this tool"
    )
