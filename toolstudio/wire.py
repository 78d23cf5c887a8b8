"""Wire tools: one-stroke polylines in the tool frame, their raster, and random tool families.

A tool is a bent steel wire starting at the mount (tool-frame origin, link-2 tip). The polyline is
the source of truth: the simulator collides with it, fabrication bends it, and the tool image is
its raster through the same cleaning and resizing as a camera frame, so a 3 mm wire never
vanishes at 64×64.

Random tools decide what Tool-Net can learn. The paper used smooth cubic B-splines; with
θ₂ ∈ ±45° the tip moves only ≈2 cm radially, so pushing outwards or pulling inwards needs hooks
and angled blades that smooth splines rarely make. `FAMILY_MIX` therefore draws from families
(straight, L, hook, S, zig-zag, free spline); its weights are the documented default mix.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from toolstudio.config import RigConfig
from toolstudio.geometry import mirror_points, mount_pixel, tool_frame
from toolstudio.imaging import Image, clean_and_resize
from toolstudio.inputs import check_input_file, echo, load_json, read_input_bytes

WIRE_SCHEMA_VERSION = 1  # wire.json: the version of its keys (points, family, ...)


class WireError(ValueError):
    """A wire that cannot be a tool (empty, not at the mount, outside the tool frame, ...)."""


@dataclass(frozen=True)
class Wire:
    """A one-stroke wire: points (N, 2) in the tool frame [m], points[0] at the mount."""

    points: NDArray[np.float64]
    family: str = "custom"
    # The bend plan's corner points where the wire was designed as one (`points` is then its
    # bent shape, arcs and all): fabrication bends exactly these, so it never re-reads a shape.
    corners: NDArray[np.float64] | None = field(default=None, compare=False, repr=False)

    def __post_init__(self) -> None:
        pts = np.asarray(self.points, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 2:
            raise WireError(f"a wire needs at least 2 points of (x, y); got shape {pts.shape}")
        if not np.isfinite(pts).all():
            raise WireError("a wire has non-finite coordinates")
        object.__setattr__(self, "points", pts)
        if self.corners is not None:
            corners = np.asarray(self.corners, dtype=float)
            if corners.ndim != 2 or corners.shape[1] != 2 or len(corners) < 2:
                raise WireError("a wire's corners must be at least two [x, y] pairs in metres")
            if not np.isfinite(corners).all():
                raise WireError("a wire's corners hold NaN or infinity; give finite metres")
            object.__setattr__(self, "corners", corners)

    @property
    def length(self) -> float:
        return float(np.linalg.norm(np.diff(self.points, axis=0), axis=1).sum())

    def mirrored(self) -> Wire:
        corners = None if self.corners is None else mirror_points(self.corners)
        return Wire(mirror_points(self.points), self.family, corners)

    def to_json(self) -> dict:
        out = {
            "schema_version": WIRE_SCHEMA_VERSION,
            "points": self.points.round(6).tolist(),
            "length_m": self.length,
            "family": self.family,
        }
        if self.corners is not None:
            out["corners"] = self.corners.round(6).tolist()
        return out

    @classmethod
    def from_json(cls, data: dict) -> Wire:
        if not isinstance(data, dict) or "points" not in data:
            raise WireError("wire JSON has no 'points' (a list of [x, y] in metres, tool frame)")
        version = data.get("schema_version", WIRE_SCHEMA_VERSION)
        if not isinstance(version, int) or isinstance(version, bool) or version < 1:
            raise WireError(
                f"wire JSON schema_version must be a whole number (this toolstudio reads "
                f"{WIRE_SCHEMA_VERSION}), got {echo(version)}"
            )
        if version > WIRE_SCHEMA_VERSION:
            raise WireError(
                f"wire JSON schema_version {version!r} is newer than this toolstudio reads "
                f"({WIRE_SCHEMA_VERSION}): upgrade toolstudio"
            )
        try:
            points = np.asarray(data["points"], dtype=float)
        except (TypeError, ValueError):
            points = np.zeros((0, 0))
        if points.ndim != 2 or points.shape[1] != 2 or len(points) < 2:
            raise WireError(
                "wire JSON 'points' must be a list of at least two [x, y] pairs in metres"
            )
        if not np.isfinite(points).all():
            raise WireError("wire JSON 'points' holds NaN or infinity; give finite metres")
        corners = data.get("corners")
        if corners is not None:
            try:
                corners = np.asarray(corners, dtype=float)
            except (TypeError, ValueError):
                raise WireError(
                    "wire JSON 'corners' must be a list of [x, y] pairs in metres"
                ) from None
        return cls(points, str(data.get("family", "custom")), corners)

    @classmethod
    def load(cls, path: str | Path) -> Wire:
        return cls.from_json(load_json(path, "wire file", WireError, "give a wire .json"))

    def check_fits(self, rig: RigConfig) -> None:
        """Raise WireError unless the wire starts at the mount and stays in the tool frame."""
        tc = rig.tool
        if starts_off_mount(self.points, tc.mount_radius):
            raise WireError(
                f"wire starts {np.linalg.norm(self.points[0]) * 1000:.1f} mm from the mount; "
                f"it must start within {tc.mount_radius * 1000:.0f} mm of the tool-frame origin"
            )
        (x_min, y_min), (x_max, y_max) = self.points.min(axis=0), self.points.max(axis=0)
        if x_min < tc.x_range[0] or x_max > tc.x_range[1] or y_min < tc.y_range[0] - 1e-9:
            raise WireError("wire leaves the tool frame (x_t, y_t ranges of the rig's [tool])")
        if y_max > tc.y_range[1]:
            raise WireError("wire leaves the tool frame beyond y_t max")


def starts_off_mount(points: NDArray[np.float64], radius: float) -> bool:
    """points[0] farther than `radius` from the mount (the tool-frame origin). A start at the
    origin exactly (every random tool's and optimiser's chain's) needs no norm taken."""
    x, y = points[0].tolist()
    if x == 0.0 and y == 0.0:
        return radius < 0.0
    return bool(np.linalg.norm(points[0]) > radius)


def pick(rng: np.random.Generator, options: tuple[float, ...]) -> float:
    """`rng.choice(options)`, the same draw without its ≈12 µs of checks: numpy's
    `Generator.choice` of a sequence, with replacement and no `p`, draws `rng.integers(n)`
    (tests/test_geometry_exact.py compares the two)."""
    return options[int(rng.integers(len(options)))]


def resample_polyline(points: ArrayLike, spacing: float) -> NDArray[np.float64]:
    pts = np.asarray(points, dtype=float)
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-12])
    pts, seg = pts[keep], seg[seg > 1e-12]
    if len(pts) < 2:
        return np.repeat(pts[:1], 2, axis=0)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(1, math.ceil(s[-1] / spacing))
    t = np.linspace(0.0, s[-1], n + 1)
    return np.stack([np.interp(t, s, pts[:, 0]), np.interp(t, s, pts[:, 1])], axis=1)


SHIFT = 4  # sub-pixel bits of the cv2 drawing's fixed-point points


@dataclass(frozen=True)
class _Raster:
    """A rig's raster constants, worked out once (the optimiser rasterises every new wire)."""

    size: int  # the supersampled mask's side
    block: int  # supersampled pixels per tool-image pixel
    thickness: int  # the wire's stroke [supersampled px]
    origin: NDArray[np.float64]  # (x_min, y_max): `ImageFrame.to_pixel` as one expression
    scale: NDArray[np.float64]  # (px, −py)
    reach: int  # how far the stroke may extend beyond its points, and the morphology's pad


_RASTERS: dict[int, tuple[RigConfig, _Raster]] = {}  # by id: hashing a rig costs more than this


def _raster(rig: RigConfig) -> _Raster:
    known = _RASTERS.get(id(rig))
    if known is None or known[0] is not rig:
        if len(_RASTERS) >= 16:  # rigs of a test session: keep a few
            _RASTERS.clear()
        known = _RASTERS[id(rig)] = rig, _make_raster(rig)
    return known[1]


def _make_raster(rig: RigConfig) -> _Raster:
    cam = rig.camera
    frame = tool_frame(rig).scaled(cam.supersample)
    px, py = frame.pixel_size
    thickness = max(1, round(rig.tool.wire_diameter / px))
    origin = np.array([frame.x_range[0], frame.y_range[1]])
    reach = thickness + 2 + 2 * cam.morph_kernel
    return _Raster(frame.size, cam.supersample, thickness, origin, np.array([px, -py]), reach)


Clean = Callable[[NDArray[np.uint8], tuple[int, int], float, int, NDArray[np.uint8]], object]


def rasterize(wire: Wire, rig: RigConfig, clean: Clean = clean_and_resize) -> Image:
    """The tool image t of a wire: drawn supersampled, then cleaned and resized as a camera crop.

    Drawn straight into the block-aligned window around the wire (`_window`), not into the
    whole mask: the same pixels (tests/test_geometry_exact.py compares it with the whole
    mask's raster), at a fraction of the cost, since the optimiser rasterises every new wire.
    `clean`: `clean_and_resize`, or one that gives its pixels (the optimiser's compiled one)
    into its `out`.
    """
    r = _raster(rig)
    # (y_max − y)/py as −(y − y_max)/py, and (col, row) − ½ in 1/16 px: `to_pixel`'s bits
    xy = wire.points - r.origin
    xy /= r.scale
    xy -= 0.5
    xy *= 1 << SHIFT
    pts = np.rint(xy, out=xy).astype(np.int32)  # np.round's halves to even
    if r.thickness == 1 or r.block * rig.tool.image_size != r.size:  # the plain way
        mask = np.zeros((r.size, r.size), np.uint8)
        cv2.polylines(mask, [pts], False, 255, r.thickness, cv2.LINE_8, SHIFT)
        return _clean_around(mask, rig)
    return _window(pts, r, rig, clean)


def _window(pts: NDArray[np.int32], r: _Raster, rig: RigConfig, clean: Clean) -> Image:
    """`_clean_around` of the whole mask's drawing, drawn in its window only.

    A stroke of thickness > 1 is filled polygons and discs, scan line by scan line in integer
    fixed point: shifted by whole pixels it is the same pixels shifted, and an image's edge
    only drops what lies beyond it. So a window reaching `reach` past the points' box (the
    stroke, then twice the morphology kernel), cut to the frame and to whole blocks, holds every
    pixel the whole mask would, its edges either the frame's or where the mask is only zeros."""
    cam, size, block = rig.camera, rig.tool.image_size, r.block
    x, y, w, h = cv2.boundingRect(pts)  # in 1/16 px
    lo_x, lo_y = (x >> SHIFT) - r.reach, (y >> SHIFT) - r.reach
    hi_x, hi_y = ((x + w) >> SHIFT) + 1 + r.reach, ((y + h) >> SHIFT) + 1 + r.reach
    c0, r0 = max(lo_x, 0) // block, max(lo_y, 0) // block
    c1, r1 = min(-(-hi_x // block), size), min(-(-hi_y // block), size)
    out = np.zeros((size, size), np.uint8)
    if c1 <= c0 or r1 <= r0:  # the whole wire lies beyond the frame
        return out
    crop = np.zeros(((r1 - r0) * block, (c1 - c0) * block), np.uint8)
    shift = np.array([c0 * block, r0 * block], np.int32) << SHIFT
    cv2.polylines(crop, [pts - shift], False, 255, r.thickness, cv2.LINE_8, SHIFT)
    clean(crop, (c1 - c0, r1 - r0), cam.tool_coverage, cam.morph_kernel, out[r0:r1, c0:c1])
    return out


def _clean_around(mask: NDArray[np.uint8], rig: RigConfig) -> Image:
    """`clean_and_resize` of the whole mask, done on the drawn wire's neighbourhood only.

    A wire covers about a tenth of its frame. Outside its bounding box, widened by twice the
    morphology kernel, closing and opening only ever see zeros, and INTER_AREA averages each
    `supersample`² block on its own, so a block-aligned crop cleaned and resized, pasted into
    zeros, is the same image (tests/test_geometry_and_wires.py compares the two), for a
    fraction of the morphology's cost: the optimiser rasterises every new candidate.
    """
    cam, size = rig.camera, rig.tool.image_size
    block = mask.shape[0] // size
    x, y, w, h = cv2.boundingRect(mask)
    if w == 0 or block * size != mask.shape[0]:
        return clean_and_resize(mask, size, cam.tool_coverage, cam.morph_kernel)
    pad = 2 * cam.morph_kernel
    c0, r0 = max(x - pad, 0) // block, max(y - pad, 0) // block
    c1, r1 = min(-(-(x + w + pad) // block), size), min(-(-(y + h + pad) // block), size)
    crop = mask[r0 * block : r1 * block, c0 * block : c1 * block]
    out = np.zeros((size, size), np.uint8)
    out[r0:r1, c0:c1] = clean_and_resize(
        crop, (c1 - c0, r1 - r0), cam.tool_coverage, cam.morph_kernel
    )
    return out


# --- random tool families -----------------------------------------------------------------------
FAMILY_MIX: dict[str, float] = {
    "spline": 0.30,  # the paper's: cubic B-spline through random control points
    "straight": 0.10,
    "L": 0.15,
    "hook": 0.20,
    "S": 0.15,
    "zigzag": 0.10,
}


def turtle(lengths: ArrayLike, turns: ArrayLike, heading: float) -> NDArray[np.float64]:
    """Polyline from the mount: straight pieces with signed turns (rad, CCW) between them.

    In Python floats, a piece at a time (a tool has a few: numpy's per-call cost would
    dominate), the same IEEE operations in the same order as the numpy loop it replaced
    (tests/test_geometry_exact.py compares the two bit for bit)."""
    x, y, h = 0.0, 0.0, heading
    pts = [(x, y)]
    bends = np.asarray(turns, dtype=float).tolist()
    for i, seg in enumerate(np.asarray(lengths, dtype=float).tolist()):
        if i > 0:
            h += bends[i - 1]
        x, y = x + seg * -math.sin(h), y + seg * math.cos(h)
        pts.append((x, y))
    return np.array(pts)


def _split(rng: np.random.Generator, total: float, n: int, min_piece: float) -> NDArray:
    w = rng.dirichlet(np.full(n, 2.0))
    pieces = min_piece + w * max(total - n * min_piece, 0.0)
    return pieces * total / pieces.sum()


def _family_points(family: str, rng: np.random.Generator, length: float, rig: RigConfig) -> NDArray:
    tc = rig.tool
    max_turn = tc.max_bend_angle
    sign = pick(rng, (-1.0, 1.0))
    heading = rng.uniform(-0.6, 0.6)
    if family == "straight":
        return turtle([length], [], rng.uniform(-0.5, 0.5))
    if family == "L":
        lengths = _split(rng, length, 2, tc.min_straight)
        return turtle(lengths, [sign * rng.uniform(math.radians(50), math.radians(110))], heading)
    if family == "hook":
        shaft = rng.uniform(0.5, 0.8) * length
        rest = length - shaft
        if rng.random() < 0.5:  # J hook: one sharp bend back
            return turtle([shaft, rest], [sign * rng.uniform(math.radians(100), max_turn)], heading)
        a, b = _split(rng, rest, 2, tc.min_straight)  # square hook: two bends of ≈ 90°
        turns = sign * rng.uniform(math.radians(70), math.radians(100), size=2)
        return turtle([shaft, a, b], turns, heading)
    if family == "S":
        lengths = _split(rng, length, 3, tc.min_straight)
        t1 = rng.uniform(math.radians(40), math.radians(110))
        return turtle(lengths, [sign * t1, -sign * rng.uniform(0.7, 1.3) * t1], heading)
    if family == "zigzag":
        n = int(rng.integers(3, 6))
        lengths = _split(rng, length, n, tc.min_straight)
        bends = [
            sign * (-1) ** i * rng.uniform(math.radians(40), math.radians(110))
            for i in range(n - 1)
        ]
        return turtle(lengths, bends, heading)
    if family == "spline":
        k = int(rng.integers(4, 7))
        ctrl = np.zeros((k, 2))
        ctrl[1:, 0] = rng.uniform(tc.x_range[0], tc.x_range[1], k - 1) * 0.6
        ctrl[1:, 1] = rng.uniform(tc.y_range[0] + 0.02, tc.y_range[1], k - 1)
        curve = _spline_curve(ctrl)
        curve -= curve[0]
        seglen = np.linalg.norm(np.diff(curve, axis=0), axis=1).sum()
        return curve * (length / max(seglen, 1e-9))
    raise WireError(f"unknown tool family {family!r}; known: {', '.join(FAMILY_MIX)}")


SPLINE_DEGREE = 3  # the spline family's: cubic, as the paper's


@functools.cache
def _spline_basis(k: int) -> tuple[NDArray[np.intp], NDArray[np.float64]]:
    """The spline family's B-spline basis at its 200 samples, for k control points: it depends
    on k alone, not on the random control points, so it is worked out once per k (read-only)."""
    degree = SPLINE_DEGREE
    knots = np.concatenate([np.zeros(degree), np.linspace(0, 1, k - degree + 1), np.ones(degree)])
    ell, h = _bspline_basis(knots, degree, np.linspace(0, 1, 200))
    ell.flags.writeable = h.flags.writeable = False
    return ell, h


def _spline_curve(ctrl: NDArray[np.float64]) -> NDArray[np.float64]:
    """The spline family's cubic B-spline of `ctrl` (clamped, uniform knots) at 200 samples."""
    return _bspline_sum(ctrl, *_spline_basis(len(ctrl)), SPLINE_DEGREE)


def _bspline(
    knots: NDArray[np.float64], ctrl: NDArray[np.float64], degree: int, x: NDArray[np.float64]
) -> NDArray[np.float64]:
    """`scipy.interpolate.BSpline(knots, ctrl, degree)(x)`, bit for bit, for x within the knots.

    The same de Boor recursion and summation order as SciPy's C++ evaluator, vectorised over x:
    importing scipy.interpolate costs ≈0.4 s of CPU in every collection worker (a tenth of a
    paper-sized collection). tests/test_geometry_and_wires.py compares the two.
    """
    ell, h = _bspline_basis(np.asarray(knots, dtype=float), degree, np.asarray(x, dtype=float))
    return _bspline_sum(np.asarray(ctrl, dtype=float), ell, h, degree)


def _bspline_basis(
    t: NDArray[np.float64], k: int, x: NDArray[np.float64]
) -> tuple[NDArray[np.intp], NDArray[np.float64]]:
    """Each x's knot span ℓ and the k + 1 basis functions not zero there (de Boor)."""
    ell = np.clip(np.searchsorted(t, x, side="right") - 1, k, len(t) - k - 2)  # t[ℓ] ≤ x < t[ℓ+1]
    h = np.zeros((len(x), k + 1))
    h[:, 0] = 1.0
    with np.errstate(divide="ignore", invalid="ignore"):
        for j in range(1, k + 1):
            hh = h[:, :j].copy()
            h[:, 0] = 0.0
            for m in range(1, j + 1):
                xb, xa = t[ell + m], t[ell + m - j]
                same = xb == xa
                w = hh[:, m - 1] / (xb - xa)
                h[:, m - 1] = np.where(same, h[:, m - 1], h[:, m - 1] + w * (xb - x))
                h[:, m] = np.where(same, 0.0, w * (x - xa))
    return ell, h


def _bspline_sum(
    c: NDArray[np.float64], ell: NDArray[np.intp], h: NDArray[np.float64], k: int
) -> NDArray[np.float64]:
    """The curve at the x of `_bspline_basis`: its basis functions times their control points."""
    terms = c[ell[:, None] + np.arange(-k, 1)] * h[:, :, None]  # control point ℓ − k + a
    out = np.zeros((len(ell), c.shape[1]))
    for a in range(k + 1):  # summed from 0 in SciPy's order
        out += terms[:, a]
    return out


def random_wire(
    rng: np.random.Generator,
    rig: RigConfig,
    family: str | None = None,
    mix: dict[str, float] | None = None,
    max_tries: int = 200,
) -> Wire:
    """A random tool of `family` (or drawn from `mix`), rescaled to a length in random_length.

    Draws again until the wire fits the tool frame and stays ahead of the mount (y_t ≥ 0).
    """
    mix = mix or FAMILY_MIX
    names = list(mix)
    probs = np.array([mix[n] for n in names], dtype=float)
    fam = family or str(rng.choice(names, p=probs / probs.sum()))
    lo, hi = rig.tool.random_length
    for _ in range(max_tries):
        length = rng.uniform(lo, hi)
        pts = _family_points(fam, rng, length, rig)
        if fam == "spline":  # 4 mm chords, then back to the exact length
            pts = resample_polyline(pts, 0.004)
            pts = pts * (length / np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())
        wire = Wire(pts, fam)
        try:
            wire.check_fits(rig)
        except WireError:
            continue
        return wire
    raise WireError(f"could not draw a {fam!r} tool that fits the tool frame in {max_tries} tries")


def load_tool_file(path: str | Path, rig: RigConfig) -> Wire | Image:
    """A fixed tool from a file: a wire JSON, or a tool image PNG (white = wire) of the rig's size.

    One reader for `optimize --tool`, the studio and scripts, so all refuse the same files with
    the same reasons (WireError).
    """
    path = check_input_file(path, "tool file", WireError, "give a wire .json or a tool .png")
    if path.suffix.lower() == ".json":
        wire = Wire.load(path)
        wire.check_fits(rig)
        return wire
    return read_tool_image(path, rig)


TOOL_THRESHOLD = 128  # brightness (0..255) from which a tool-image pixel is wire


def read_tool_image(path: str | Path, rig: RigConfig) -> Image:
    """A tool image file as 0/1 pixels, by the one rule of what a tool image is.

    The rule (docs/fabricate.md, "What a tool image is"): the rig's tool-image size, tool frame,
    mount at the bottom centre. Brightness is grey as stored (16-bit scaled to 8), for colour the
    brightest channel (so a red stroke is as much wire as a white one), and a pixel more than
    half transparent is background. Wire = brightness ≥ TOOL_THRESHOLD. Refused: a solid image
    (no wire, or nothing but wire) and one whose wire has no stroke from the mount, since every
    wire is bent from the mount and the optimiser's images start there.
    """
    data = read_input_bytes(path, "tool image", WireError, "give a PNG or a wire .json")
    raw = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED) if data else None
    if raw is None:
        raise WireError(f"{path} is not a readable image (give a PNG or a wire .json)")
    size = rig.tool.image_size
    if raw.shape[:2] != (size, size):
        raise WireError(
            f"{path}: the tool image must be {size}×{size}, not {raw.shape[1]}×{raw.shape[0]}"
        )
    img = raw.astype(np.float64) / (257.0 if raw.dtype == np.uint16 else 1.0)
    if img.ndim == 3:
        opaque = img[..., 3] >= 128 if img.shape[2] in (2, 4) else np.ones(img.shape[:2], bool)
        colour = img[..., :3] if img.shape[2] >= 3 else img[..., :1]
        img = np.where(opaque, colour.max(axis=2), 0.0)
    tool = (img >= TOOL_THRESHOLD).astype(np.uint8)
    if not tool.any():
        raise WireError(
            f"{path}: the tool image is all black (no pixel ≥ {TOOL_THRESHOLD}); draw the wire "
            "bright on black"
        )
    if tool.all():
        raise WireError(
            f"{path}: the tool image is solid (every pixel is wire); draw the wire bright on a "
            "black background"
        )
    if not _touches_mount(tool, rig):
        row, col = mount_pixel(rig)
        raise WireError(
            f"{path}: no stroke of the tool starts at the mount (bottom centre, row {row}, "
            f"column {col}); the wire must be drawn from there"
        )
    return tool


def _touches_mount(tool: Image, rig: RigConfig) -> bool:
    """Some wire pixel of `tool` lies within the mount radius (+1 px) of the mount pixel."""
    row, col = mount_pixel(rig)
    px = min(tool_frame(rig).pixel_size)
    reach = rig.tool.mount_radius / px + 1.0
    rows, cols = np.nonzero(tool)
    return bool(np.any(np.hypot(rows - row, cols - col) <= reach))
