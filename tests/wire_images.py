"""Hand-drawn one-pixel tool images, as the optimiser's tool images draw a wire: a bent wire,
the same wire one pixel over, and two other wires (for `optimize.shown`'s tests)."""

from __future__ import annotations

import cv2
import numpy as np

from toolstudio.imaging import chamfer


def wire(*points: tuple[int, int]) -> np.ndarray:
    """A one-pixel polyline through (col, row) points, as the tool images draw a wire."""
    img = np.zeros((64, 64), np.uint8)
    cv2.polylines(img, [np.array(points, np.int32)], False, 1, 1)
    return img


BENT = wire((32, 63), (26, 40), (34, 20))
MOVED = np.roll(BENT, 1, axis=1)  # the same wire one pixel to the right: IoU 0, 1 px apart
OTHER = wire((32, 63), (50, 30))
THIRD = wire((32, 63), (10, 50), (8, 30))


def mean_chamfer(a: np.ndarray, b: np.ndarray) -> float:
    return chamfer(a, b) / (np.count_nonzero(a) + np.count_nonzero(b))
