"""Calibration of a real camera: where the table is in its image, and which colours are which.

A `Calibration` holds the homography `camera_from_world` (table metres → camera pixels, found by
`cv2.findHomography` from ≥ 4 point correspondences) and the `ColorThresholds` of the red object
and the silver wire, for the frames of one image size. The shared segmentation
(`toolstudio.imaging.segment`) uses both, exactly as it uses the simulator's ideal homography, so
a calibrated real camera and the simulator produce comparable 64×64 images.

Pixel convention: OpenCV's, integer coordinates are pixel centres (what `imaging.crop` assumes and
what `cv2.connectedComponentsWithStats` centroids are). Correspondences are refused when they
cannot define a camera: fewer than four, repeated or collinear points, a mirrored view or points
listed in an inconsistent order (the map would fold the table over itself).

Files are JSON (`.json`) or TOML (`.toml`), chosen by suffix; both hold the same keys and are
validated on load so a hand-edited or truncated file is refused with the key that is wrong.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import itertools
import json
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from toolstudio.config import RigConfig
from toolstudio.geometry import (
    ImageFrame,
    apply_homography,
    task_frame,
    tool_frame_in_world_at_zero,
)
from toolstudio.imaging import DEFAULT_THRESHOLDS, ColorThresholds, centroid_px, segment

FORMAT = "toolstudio-calibration"
VERSION = 1


class CalibrationError(ValueError):
    """Correspondences, frames or a calibration file that cannot calibrate; says what to fix."""


# --- homography ---------------------------------------------------------------------------------
def _as_points(points: ArrayLike, what: str) -> NDArray[np.float64]:
    try:
        pts = np.asarray(points, dtype=float)
    except (TypeError, ValueError) as exc:
        raise CalibrationError(f"{what} must be a list of (x, y) pairs: {exc}") from exc
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise CalibrationError(f"{what} must be a list of (x, y) pairs, got shape {pts.shape}")
    if not np.all(np.isfinite(pts)):
        raise CalibrationError(f"{what} contain a non-finite value: {pts.tolist()}")
    return pts


def _check_general_position(pts: NDArray[np.float64], what: str) -> None:
    """Refuse repeated points and point sets that are (nearly) on one line."""
    scale = float(np.max(np.ptp(pts, axis=0))) or 1.0
    for i, j in itertools.combinations(range(len(pts)), 2):
        if np.linalg.norm(pts[i] - pts[j]) < 1e-3 * scale:
            raise CalibrationError(
                f"{what} {i + 1} and {j + 1} are the same point {pts[i].tolist()}; "
                "use four distinct points spread over the workspace"
            )
    centred = (pts - pts.mean(axis=0)) / scale
    spread = np.linalg.svd(centred, compute_uv=False)
    if spread[-1] < 0.05 * spread[0]:
        raise CalibrationError(
            f"the {what} lie (nearly) on one line; spread them over the workspace, "
            "e.g. its four corners"
        )
    if len(pts) == 4:
        for tri in itertools.combinations(range(4), 3):
            a, b, c = pts[list(tri)] / scale
            area = abs((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])) / 2
            if area < 0.01:
                names = ", ".join(str(k + 1) for k in tri)
                raise CalibrationError(
                    f"{what} {names} are (nearly) on one line, so four points do not fix a "
                    "homography; move one of them off that line (e.g. use the workspace corners)"
                )


def homography_from_points(
    world_xy: ArrayLike,
    pixel_uv: ArrayLike,
    image_size: tuple[int, int] | None = None,
    max_rms_px: float = 2.0,
) -> NDArray[np.float64]:
    """`camera_from_world` from ≥ 4 correspondences (table metres → camera pixels).

    All points count (no RANSAC): a person gives them, so a bad one is a mistake to report, not
    an outlier to drop. With more than four points, an RMS reprojection error over `max_rms_px`
    is refused with the worst point named.
    """
    world = _as_points(world_xy, "world points")
    pixel = _as_points(pixel_uv, "pixel points")
    if len(world) != len(pixel):
        raise CalibrationError(
            f"{len(world)} world points but {len(pixel)} pixel points: give one pixel per point"
        )
    if len(world) < 4:
        raise CalibrationError(
            f"a homography needs at least 4 point correspondences, got {len(world)}; give four "
            "marked table points (e.g. the workspace corners) and their pixels"
        )
    if image_size is not None:
        w, h = image_size
        for k, (u, v) in enumerate(pixel):
            if not (-0.5 <= u <= w - 0.5 and -0.5 <= v <= h - 0.5):
                raise CalibrationError(
                    f"pixel point {k + 1} ({u:g}, {v:g}) is outside the {w}×{h} image"
                )
    _check_general_position(world, "world points")
    _check_general_position(pixel, "pixel points")
    H, _ = cv2.findHomography(world, pixel, 0)
    if H is None or not np.all(np.isfinite(H)) or abs(np.linalg.det(H)) < 1e-12:
        raise CalibrationError("the correspondences do not define a homography (degenerate points)")
    H = H / H[2, 2]
    _check_orientation(H, world)
    rms = _rms(H, world, pixel)
    if rms > max_rms_px:
        raise CalibrationError(
            f"the correspondences disagree: RMS reprojection error {rms:.1f} px > {max_rms_px} px; "
            + _suspect(world, pixel, max_rms_px)
        )
    return H


def _rms(H: NDArray, world: NDArray, pixel: NDArray) -> float:
    residuals = np.linalg.norm(apply_homography(H, world) - pixel, axis=1)
    return float(np.sqrt(np.mean(residuals**2)))


def _suspect(world: NDArray, pixel: NDArray, max_rms_px: float) -> str:
    """Name the point without which the others agree (least-squares residuals spread a single
    error over all points, so the largest residual is not a reliable culprit)."""
    if len(world) < 6:
        return "check every point (with 6 or more points the wrong one can be named)"
    without = []
    for i in range(len(world)):
        keep = np.arange(len(world)) != i
        H, _ = cv2.findHomography(world[keep], pixel[keep], 0)
        without.append(np.inf if H is None else _rms(H, world[keep], pixel[keep]))
    best = int(np.argmin(without))
    if without[best] > max_rms_px:
        return "more than one point is off; check them all"
    return f"point {best + 1} is off (without it the others agree to {without[best]:.2f} px)"


def _check_orientation(H: NDArray[np.float64], world: NDArray[np.float64]) -> None:
    """Refuse maps no downward-looking camera makes: folded (order mixed up) or mirrored."""
    w = (np.c_[world, np.ones(len(world))] @ H.T)[:, 2]
    if not (np.all(w > 0) or np.all(w < 0)):
        raise CalibrationError(
            "the correspondences fold the table over itself: the points are listed in an "
            "inconsistent order (two of them swapped?); list each pixel in the order of its point"
        )
    # Jacobian at the centroid: table x right / y forward vs image u right / v down.
    centre = world.mean(axis=0)
    eps = 1e-4
    p0, px, py = apply_homography(H, centre + np.array([[0.0, 0.0], [eps, 0.0], [0.0, eps]]))
    jac = np.c_[px - p0, py - p0]
    if np.linalg.det(jac) > 0:
        raise CalibrationError(
            "the correspondences describe a mirrored view of the table (a camera looking down "
            "sees +y as up when +x is right); check that x and y of the points are not swapped"
        )


# --- colour thresholds --------------------------------------------------------------------------
@dataclass(frozen=True)
class ThresholdEstimate:
    """Thresholds estimated from a frame, with how well they separate the two colours there."""

    thresholds: ColorThresholds
    object_pixels: int
    wire_pixels: int
    object_recall: float  # fraction of the red blob's core the object mask keeps
    wire_recall: float  # fraction of the wire's core the wire mask keeps (nan: no wire seen)
    cross_talk: float  # fraction of object core seen as wire plus wire core seen as object
    notes: tuple[str, ...] = ()


def _hsv(frame_rgb: NDArray[np.uint8]) -> NDArray[np.uint8]:
    frame_rgb = np.asarray(frame_rgb)
    if frame_rgb.ndim != 3 or frame_rgb.shape[2] != 3 or frame_rgb.dtype != np.uint8:
        raise CalibrationError(f"expected an H×W×3 uint8 RGB frame, got {frame_rgb.shape}")
    return cv2.cvtColor(frame_rgb, cv2.COLOR_RGB2HSV)  # frames are RGB (rgb8), not OpenCV's BGR


def red_blobs(
    frame_rgb: NDArray[np.uint8], min_area: int = 30
) -> list[tuple[NDArray[np.float64], NDArray[np.bool_]]]:
    """Reddish blobs (loose hue band around 0, saturated), largest first: (centroid (u, v), mask).

    Loose on purpose: used before any threshold is known, to find the object or the markers.
    """
    hsv = _hsv(frame_rgb)
    h, s, v = (hsv[..., k].astype(int) for k in range(3))
    reddish = ((h <= 20) | (h >= 160)) & (s >= 70) & (v >= 35)
    mask = reddish.astype(np.uint8)
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3))
    mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, k)
    n, labels, stats, centroids = cv2.connectedComponentsWithStats(mask, connectivity=8)
    blobs = [
        (stats[i, cv2.CC_STAT_AREA], centroids[i], labels == i)
        for i in range(1, n)
        if stats[i, cv2.CC_STAT_AREA] >= min_area
    ]
    blobs.sort(key=lambda b: -b[0])
    return [(np.asarray(c, dtype=float), m) for _, c, m in blobs]


def _erode(mask: NDArray[np.bool_], px: int) -> NDArray[np.bool_]:
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * px + 1, 2 * px + 1))
    return cv2.erode(mask.astype(np.uint8), k).astype(bool)


def _dilate(mask: NDArray[np.bool_], px: int) -> NDArray[np.bool_]:
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * px + 1, 2 * px + 1))
    return cv2.dilate(mask.astype(np.uint8), k).astype(bool)


def _red_bands(
    hue: NDArray, margin: int = 5, min_half_width: int = 8
) -> dict[str, tuple[int, int]]:
    """Two OpenCV hue bands covering `hue` (which may straddle 0 = 180: red wraps around).

    At least ±`min_half_width` around 0: one frame under one light sees less hue spread than
    the object shows over a day.
    """
    shifted = (hue.astype(int) + 90) % 180  # red now sits near 90, contiguous
    lo = int(np.clip(np.percentile(shifted, 1) - margin, 60, 90 - min_half_width))
    hi = int(np.clip(np.percentile(shifted, 99) + margin, 90 + min_half_width, 120))
    # shifted 90 is hue 0: [lo, 90] → hue [lo + 90, 179], [90, hi] → hue [0, hi − 90].
    return {"h1": (0, hi - 90), "h2": (min(lo + 90, 179), 179)}


def estimate_thresholds(
    frame_rgb: NDArray[np.uint8],
    wire_region: NDArray[np.bool_] | None = None,
    base: ColorThresholds = DEFAULT_THRESHOLDS,
) -> ThresholdEstimate:
    """Thresholds for the red object and the silver wire from one frame that shows both.

    The object is the reddish blobs (all of them: several markers count); its hue band, lowest
    saturation and lowest value come from their cores with a margin. The wire is what is bright
    and unsaturated in `wire_region` (where the tool is, e.g. its rectangle at θ = 0; default the
    whole frame) apart from the red: its lowest value is the Otsu split between the dark sheet and
    the bright wire, its highest saturation that of the wire with a margin. With no wire in view,
    `base`'s wire thresholds are kept and a note says so.
    """
    hsv = _hsv(frame_rgb)
    blobs = red_blobs(frame_rgb)
    if not blobs:
        raise CalibrationError(
            "no red object in the frame: place the red object (or the red markers) on the sheet "
            "in view of the camera"
        )
    red = np.any([m for _, m in blobs], axis=0)
    core = _erode(red, 2)
    if core.sum() < 10:
        core = red
    h, s, v = (hsv[..., k][core] for k in range(3))
    bands = _red_bands(h)
    # Half the core's lowest saturation / value: the anti-aliased rim (mixed with the black
    # sheet) keeps its hue and saturation but loses value, and must still count as object.
    s_low = int(np.clip(0.6 * np.percentile(s, 1), 50, 160))
    v_low = int(np.clip(0.5 * np.percentile(v, 1), 25, 120))
    notes: list[str] = []

    region = np.ones(red.shape, bool) if wire_region is None else np.asarray(wire_region, bool)
    if region.shape != red.shape:
        raise CalibrationError(f"wire_region has shape {region.shape}, the frame {red.shape}")
    candidates = region & ~_dilate(red, 3)
    vals = hsv[..., 2][candidates]
    wire_max_s, wire_min_v = base.wire_max_saturation, base.wire_min_value
    wire_core = np.zeros(red.shape, bool)
    if vals.size >= 20:
        otsu, _ = cv2.threshold(vals.reshape(1, -1), 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
        bright = candidates & (hsv[..., 2] > otsu) & (hsv[..., 1] < 110)
        dark_v = vals[vals <= otsu]
        bright_v = hsv[..., 2][bright]
        if bright.sum() >= 10 and np.median(bright_v) - np.median(dark_v) >= 40:
            wire_core = _erode(bright, 1) if _erode(bright, 1).sum() >= 10 else bright
            wire_min_v = int(np.clip(max(otsu, np.percentile(dark_v, 99.5) + 10), 20, 250))
            wire_max_s = int(np.clip(np.percentile(hsv[..., 1][wire_core], 99) + 25, 40, 140))
        else:
            notes.append("no bright unsaturated wire in view: wire thresholds kept")
    else:
        notes.append("no wire region to look at: wire thresholds kept")

    thresholds = dataclasses.replace(
        base,
        red_low_1=(bands["h1"][0], s_low, v_low),
        red_high_1=(bands["h1"][1], 255, 255),
        red_low_2=(bands["h2"][0], s_low, v_low),
        red_high_2=(bands["h2"][1], 255, 255),
        wire_max_saturation=wire_max_s,
        wire_min_value=wire_min_v,
    )
    obj_mask = thresholds.object_mask(hsv) > 0
    wire_mask = thresholds.wire_mask(hsv) > 0
    object_recall = float(obj_mask[core].mean())
    wire_recall = float(wire_mask[wire_core].mean()) if wire_core.any() else math.nan
    cross = float(wire_mask[core].mean()) + (
        float(obj_mask[wire_core].mean()) if wire_core.any() else 0.0
    )
    if object_recall < 0.95 or (wire_core.any() and wire_recall < 0.9) or cross > 0.02:
        notes.append(
            f"weak separation (object {object_recall:.0%}, wire {wire_recall:.0%}, "
            f"cross-talk {cross:.1%}): check the lighting and the preview"
        )
    return ThresholdEstimate(
        thresholds,
        int(core.sum()),
        int(wire_core.sum()),
        object_recall,
        wire_recall,
        cross,
        tuple(notes),
    )


def region_mask(
    camera_from_world: ArrayLike, region: ImageFrame, image_size: tuple[int, int]
) -> NDArray[np.bool_]:
    """Camera pixels inside a metric table rectangle (e.g. the tool's rectangle at θ = 0)."""
    (x0, x1), (y0, y1) = region.x_range, region.y_range
    corners = apply_homography(
        camera_from_world, np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
    )
    mask = np.zeros((image_size[1], image_size[0]), np.uint8)
    cv2.fillConvexPoly(mask, np.round(corners).astype(np.int32), 1)
    return mask.astype(bool)


# --- markers ------------------------------------------------------------------------------------
def default_marker_positions(rig: RigConfig, inset: float = 0.05) -> NDArray[np.float64]:
    """Where the markers go by default: the task crop's corners, `inset` metres inside."""
    (x0, x1), (y0, y1) = rig.workspace.x_range, rig.workspace.y_range
    return np.array(
        [
            [x0 + inset, y1 - inset],
            [x1 - inset, y1 - inset],
            [x1 - inset, y0 + inset],
            [x0 + inset, y0 + inset],
        ]
    )


def detect_markers(frame_rgb: NDArray[np.uint8], n: int) -> NDArray[np.float64]:
    """Pixel centres (u, v) of the n largest red blobs, largest first; refused if fewer."""
    blobs = red_blobs(frame_rgb)
    if len(blobs) < n:
        raise CalibrationError(
            f"found {len(blobs)} red marker(s), expected {n}: put one red marker at each "
            "position, fully in view and not touching each other"
        )
    return np.array([c for c, _ in blobs[:n]])


def match_markers(world_xy: ArrayLike, pixel_uv: ArrayLike) -> NDArray[np.float64]:
    """Reorder detected marker pixels to the world points they show.

    Assumes the camera's usual mounting (far edge of the table at the top of the image, +x to the
    right, rotated less than ~45°): both point sets are normalised and paired by the assignment
    with the least squared distance.
    """
    from scipy.optimize import linear_sum_assignment

    world = _as_points(world_xy, "marker positions") * [1.0, -1.0]  # y forward = image up
    pixel = _as_points(pixel_uv, "marker pixels")

    def normalise(p: NDArray) -> NDArray:
        c = p - p.mean(axis=0)
        return c / np.sqrt((c**2).sum(axis=1).mean())

    cost = ((normalise(world)[:, None, :] - normalise(pixel)[None, :, :]) ** 2).sum(axis=2)
    rows, cols = linear_sum_assignment(cost)
    return pixel[cols[np.argsort(rows)]]


# --- the calibration ----------------------------------------------------------------------------
def _thresholds_to_dict(t: ColorThresholds) -> dict[str, Any]:
    return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(t).items()}


def _thresholds_from_dict(data: Any, where: str) -> ColorThresholds:
    if not isinstance(data, dict):
        raise CalibrationError(f"{where}: thresholds must be a table")
    known = {f.name for f in dataclasses.fields(ColorThresholds)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise CalibrationError(f"{where}: unknown threshold key(s) {', '.join(unknown)}")
    kwargs: dict[str, Any] = {}
    for name, value in data.items():
        if name.startswith("red_"):
            if (
                not isinstance(value, list)
                or len(value) != 3
                or not all(isinstance(x, int) for x in value)
            ):
                raise CalibrationError(f"{where}: thresholds.{name} must be 3 integers (H, S, V)")
            hmax = 179
            if not (0 <= value[0] <= hmax and 0 <= value[1] <= 255 and 0 <= value[2] <= 255):
                raise CalibrationError(
                    f"{where}: thresholds.{name} = {value} is out of range (H 0..179, S/V 0..255)"
                )
            kwargs[name] = tuple(value)
        else:
            if not isinstance(value, int) or not 0 <= value <= 255:
                raise CalibrationError(f"{where}: thresholds.{name} must be an integer 0..255")
            kwargs[name] = value
    t = ColorThresholds(**kwargs)
    for band in ("1", "2"):
        lo, hi = getattr(t, f"red_low_{band}"), getattr(t, f"red_high_{band}")
        if any(a > b for a, b in zip(lo, hi, strict=True)):
            raise CalibrationError(
                f"{where}: thresholds.red_low_{band} {lo} exceeds red_high_{band} {hi}"
            )
    return t


@dataclass(frozen=True)
class Calibration:
    """A camera's table homography and colour thresholds, for frames of `image_size` (w, h)."""

    camera_from_world: NDArray[np.float64] = field(compare=False)
    thresholds: ColorThresholds = DEFAULT_THRESHOLDS
    image_size: tuple[int, int] = (640, 480)
    world_points: tuple[tuple[float, float], ...] = ()
    pixel_points: tuple[tuple[float, float], ...] = ()
    serial: str = ""
    created: str = ""

    def __post_init__(self) -> None:
        h = np.asarray(self.camera_from_world, dtype=float)
        if h.shape != (3, 3) or not np.all(np.isfinite(h)) or abs(np.linalg.det(h)) < 1e-12:
            raise CalibrationError(
                "camera_from_world must be a finite, invertible 3×3 matrix; re-run "
                "`toolstudio calibrate`"
            )
        object.__setattr__(self, "camera_from_world", h)
        w, hgt = self.image_size
        if not (isinstance(w, int) and isinstance(hgt, int) and w > 0 and hgt > 0):
            raise CalibrationError(
                f"image_size must be two positive integers, not {self.image_size}"
            )
        if len(self.world_points) != len(self.pixel_points):
            raise CalibrationError("world_points and pixel_points must pair up one to one")

    @classmethod
    def from_points(
        cls,
        world_xy: ArrayLike,
        pixel_uv: ArrayLike,
        image_size: tuple[int, int],
        thresholds: ColorThresholds = DEFAULT_THRESHOLDS,
        serial: str = "",
        max_rms_px: float = 2.0,
    ) -> Calibration:
        world, pixel = np.asarray(world_xy, float), np.asarray(pixel_uv, float)
        H = homography_from_points(world, pixel, image_size, max_rms_px)
        return cls(
            H,
            thresholds,
            (int(image_size[0]), int(image_size[1])),
            tuple(map(tuple, world.tolist())),
            tuple(map(tuple, pixel.tolist())),
            serial,
            _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        )

    def residuals_px(self) -> NDArray[np.float64]:
        """How far each measured pixel is from where the homography maps its point."""
        if not self.world_points:
            return np.zeros(0)
        mapped = apply_homography(self.camera_from_world, np.array(self.world_points))
        return np.linalg.norm(mapped - np.array(self.pixel_points), axis=1)

    @property
    def rms_px(self) -> float:
        r = self.residuals_px()
        return float(np.sqrt(np.mean(r**2))) if r.size else 0.0

    def check_image_size(self, width: int, height: int) -> None:
        if (width, height) != tuple(self.image_size):
            raise CalibrationError(
                f"this calibration is for {self.image_size[0]}×{self.image_size[1]} frames, the "
                f"camera gives {width}×{height}; calibrate at this size or change the stream"
            )

    # -- files -----------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "version": VERSION,
            "image_size": list(self.image_size),
            "camera_from_world": self.camera_from_world.tolist(),
            "thresholds": _thresholds_to_dict(self.thresholds),
            "world_points": [list(p) for p in self.world_points],
            "pixel_points": [list(p) for p in self.pixel_points],
            "serial": self.serial,
            "created": self.created,
        }

    @classmethod
    def from_dict(cls, data: Any, where: str = "calibration") -> Calibration:
        if not isinstance(data, dict) or data.get("format") != FORMAT:
            raise CalibrationError(
                f"{where} is not a toolstudio calibration (no format = {FORMAT!r})"
            )
        if data.get("version") != VERSION:
            raise CalibrationError(f"{where}: version {data.get('version')!r} is not {VERSION}")
        required = ("image_size", "camera_from_world", "thresholds")
        missing = [k for k in required if k not in data]
        if missing:
            raise CalibrationError(
                f"{where}: missing key(s) {', '.join(missing)}; re-run `toolstudio calibrate`"
            )
        known = {
            *required,
            "format",
            "version",
            "world_points",
            "pixel_points",
            "serial",
            "created",
        }
        unknown = sorted(set(data) - known)
        if unknown:
            raise CalibrationError(f"{where}: unknown key(s) {', '.join(unknown)}")
        try:
            size = tuple(data["image_size"])
            h = np.array(data["camera_from_world"], dtype=float)
            world = tuple(tuple(float(x) for x in p) for p in data.get("world_points", []))
            pixel = tuple(tuple(float(x) for x in p) for p in data.get("pixel_points", []))
        except (TypeError, ValueError) as exc:
            raise CalibrationError(f"{where}: malformed numbers ({exc})") from exc
        if len(size) != 2:
            raise CalibrationError(f"{where}: image_size must be [width, height]")
        if any(len(p) != 2 for p in world + pixel):
            raise CalibrationError(f"{where}: world_points / pixel_points must be [x, y] pairs")
        try:
            return cls(
                h,
                _thresholds_from_dict(data["thresholds"], where),
                size,  # type: ignore[arg-type]
                world,
                pixel,
                str(data.get("serial", "")),
                str(data.get("created", "")),
            )
        except CalibrationError as exc:
            raise CalibrationError(f"{where}: {exc}") from exc

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        if path.suffix not in (".json", ".toml"):
            raise CalibrationError(f"calibration files are .json or .toml, not {path.name}")
        path.parent.mkdir(parents=True, exist_ok=True)
        text = (
            _to_toml(self.to_dict())
            if path.suffix == ".toml"
            else json.dumps(self.to_dict(), indent=2)
        )
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(text + "\n")
        tmp.replace(path)  # never leave a half-written calibration behind
        return path

    @classmethod
    def load(cls, path: str | Path) -> Calibration:
        path = Path(path)
        try:
            text = path.read_text()
        except OSError as exc:
            raise CalibrationError(
                f"cannot read calibration {path}: {exc.strerror or exc}; run `toolstudio calibrate`"
            ) from exc
        try:
            data = tomllib.loads(text) if path.suffix == ".toml" else json.loads(text)
        except (tomllib.TOMLDecodeError, json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise CalibrationError(
                f"calibration {path} is corrupt ({exc}); re-run `toolstudio calibrate`"
            ) from exc
        return cls.from_dict(data, f"calibration {path}")


def _toml_value(v: Any) -> str:
    if isinstance(v, str):
        return json.dumps(v)  # a JSON string is a valid TOML basic string
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)
    return "[" + ", ".join(_toml_value(x) for x in v) + "]"


def _to_toml(data: dict[str, Any]) -> str:
    """The calibration's flat structure as TOML (one sub-table, numbers, strings, arrays)."""
    tables = {k: v for k, v in data.items() if isinstance(v, dict)}
    lines = [f"{k} = {_toml_value(v)}" for k, v in data.items() if k not in tables]
    for name, table in tables.items():
        lines += ["", f"[{name}]", *(f"{k} = {_toml_value(v)}" for k, v in table.items())]
    return "\n".join(lines)


# --- using a calibration ------------------------------------------------------------------------
def locate_object(
    frame_rgb: NDArray[np.uint8],
    camera_from_world: ArrayLike,
    rig: RigConfig,
    thresholds: ColorThresholds = DEFAULT_THRESHOLDS,
) -> NDArray[np.float64] | None:
    """Table position of the object: the centre of its task image s (the shared segmentation)."""
    frame = task_frame(rig)
    s = segment(frame_rgb, camera_from_world, frame, "object", rig.camera, thresholds)
    c = centroid_px(s)
    return None if c is None else frame.to_metres(np.array(c))


def preview_image(
    frame_rgb: NDArray[np.uint8], calibration: Calibration, rig: RigConfig
) -> NDArray[np.uint8]:
    """The frame with the masks and the crop drawn on it, beside the task and tool images.

    Red tint: what counts as the object; cyan: what counts as the wire; green: the task crop;
    yellow: the tool's rectangle at θ = 0; white circles: where the homography puts the
    calibration points, crosses: where they were measured.
    """
    hsv = _hsv(frame_rgb)
    t = calibration.thresholds
    H = calibration.camera_from_world
    out = (np.asarray(frame_rgb).astype(np.float32) * 0.6).astype(np.uint8)
    out[t.object_mask(hsv) > 0] = (255, 40, 40)
    out[t.wire_mask(hsv) > 0] = (0, 230, 230)
    for region, colour in (
        (task_frame(rig), (40, 220, 40)),
        (tool_frame_in_world_at_zero(rig), (240, 220, 0)),
    ):
        (x0, x1), (y0, y1) = region.x_range, region.y_range
        poly = apply_homography(H, np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]]))
        cv2.polylines(out, [np.round(poly * 16).astype(np.int32)], True, colour, 1, cv2.LINE_AA, 4)
    if calibration.world_points:
        mapped = apply_homography(H, np.array(calibration.world_points))
        for (u, v), (mu, mv) in zip(calibration.pixel_points, mapped, strict=True):
            cv2.drawMarker(out, (round(u), round(v)), (255, 255, 255), cv2.MARKER_CROSS, 12, 1)
            cv2.circle(out, (round(mu), round(mv)), 6, (255, 255, 255), 1, cv2.LINE_AA)
    side = out.shape[0] // 2
    panels = []
    for region, kind, label in (
        (task_frame(rig), "object", "task image s"),
        (tool_frame_in_world_at_zero(rig), "wire", "tool image t (theta = 0)"),
    ):
        img = segment(np.asarray(frame_rgb), H, region, kind, rig.camera, t) * 255
        panel = cv2.cvtColor(
            cv2.resize(img, (side, side), interpolation=cv2.INTER_NEAREST), cv2.COLOR_GRAY2RGB
        )
        cv2.putText(
            panel, label, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 120, 0), 1, cv2.LINE_AA
        )
        cv2.rectangle(panel, (0, 0), (side - 1, side - 1), (90, 90, 90), 1)
        panels.append(panel)
    column = np.vstack(panels)
    column = np.pad(column, ((0, out.shape[0] - column.shape[0]), (0, 0), (0, 0)))
    return np.hstack([out, column])


def save_preview(path: str | Path, image_rgb: NDArray[np.uint8]) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR)):  # imwrite wants BGR
        raise CalibrationError(f"cannot write the preview image {path}")
    return path
