"""Colour thresholds of the red object and the silver wire, estimated from frames of the table."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from toolstudio.geometry import (
    ImageFrame,
    apply_homography,
)
from toolstudio.imaging import DEFAULT_THRESHOLDS, ColorThresholds
from toolstudio.rig.calibration.errors import CalibrationError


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


def to_hsv(frame_rgb: NDArray[np.uint8]) -> NDArray[np.uint8]:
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
    hsv = to_hsv(frame_rgb)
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
    hsv = to_hsv(frame_rgb)
    core, red, red_thresholds = _object_thresholds(frame_rgb, hsv)
    region = np.ones(red.shape, bool) if wire_region is None else np.asarray(wire_region, bool)
    if region.shape != red.shape:
        raise CalibrationError(f"wire_region has shape {region.shape}, the frame {red.shape}")
    wire_core, wire_max_s, wire_min_v, notes = _wire_thresholds(
        hsv, region & ~_dilate(red, 3), base
    )
    thresholds = dataclasses.replace(
        base, **red_thresholds, wire_max_saturation=wire_max_s, wire_min_value=wire_min_v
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


def _object_thresholds(
    frame_rgb: NDArray[np.uint8], hsv: NDArray[np.uint8]
) -> tuple[NDArray[np.bool_], NDArray[np.bool_], dict[str, tuple[int, int, int]]]:
    """The red object's core, its whole mask, and its two hue bands' thresholds."""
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
    return (
        core,
        red,
        {
            "red_low_1": (bands["h1"][0], s_low, v_low),
            "red_high_1": (bands["h1"][1], 255, 255),
            "red_low_2": (bands["h2"][0], s_low, v_low),
            "red_high_2": (bands["h2"][1], 255, 255),
        },
    )


def _wire_thresholds(
    hsv: NDArray[np.uint8], candidates: NDArray[np.bool_], base: ColorThresholds
) -> tuple[NDArray[np.bool_], int, int, list[str]]:
    """The wire's core among `candidates` and its highest saturation and lowest value (the Otsu
    split between the dark sheet and the bright wire); `base`'s, with a note, when none shows."""
    vals = hsv[..., 2][candidates]
    wire_max_s, wire_min_v = base.wire_max_saturation, base.wire_min_value
    wire_core = np.zeros(candidates.shape, bool)
    if vals.size < 20:
        return (
            wire_core,
            wire_max_s,
            wire_min_v,
            ["no wire region to look at: wire thresholds kept"],
        )
    otsu, _ = cv2.threshold(vals.reshape(1, -1), 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    bright = candidates & (hsv[..., 2] > otsu) & (hsv[..., 1] < 110)
    dark_v = vals[vals <= otsu]
    bright_v = hsv[..., 2][bright]
    if not (bright.sum() >= 10 and np.median(bright_v) - np.median(dark_v) >= 40):
        note = "no bright unsaturated wire in view: wire thresholds kept"
        return wire_core, wire_max_s, wire_min_v, [note]
    wire_core = _erode(bright, 1) if _erode(bright, 1).sum() >= 10 else bright
    wire_min_v = int(np.clip(max(otsu, np.percentile(dark_v, 99.5) + 10), 20, 250))
    wire_max_s = int(np.clip(np.percentile(hsv[..., 1][wire_core], 99) + 25, 40, 140))
    return wire_core, wire_max_s, wire_min_v, []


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
