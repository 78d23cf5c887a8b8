"""Binary task / tool images: segmentation of camera frames, distances, blur, mirror.

One implementation of each measurement, used by collection, training, optimisation, evaluation
and the studio alike, so a number in a report means the same everywhere.

The paper writes DT in two senses that are the same function: in the chamfer distance DT(s) is
each pixel's distance to the nearest white pixel of s; in the blur, DT(1 − s) is OpenCV's
`distanceTransform` of 1 − s, i.e. again the distance to the nearest white pixel of s (zero on
it). `distance_to_white` is that function; an image with no white pixel has no nearest white
pixel, and is given the image diagonal everywhere (the farthest any pixel can be), so distances
stay finite and grow with how much is missing.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from toolstudio import paper
from toolstudio.config import CameraConfig
from toolstudio.geometry import ImageFrame, apply_homography

Image = NDArray[np.uint8]  # H×W, values 0/1


# --- distances ----------------------------------------------------------------------------------
def distance_to_white(s: NDArray) -> NDArray[np.float32]:
    """Euclidean distance of every pixel to the nearest white (non-zero) pixel of s, in px:
    the exact distance, √ of the integer squared distance rounded once to float32, the same on
    every CPU.

    Why OpenCV's own transform and not the Intel IPP one OpenCV calls by default on x86: IPP's
    result is off in the last float bits, and differently on each of its code paths (SSE4.2,
    AVX2, AVX-512: a seeded collection got three different content hashes on machines that
    differed only in their CPU). OpenCV's own precise transform is exact (it equals
    `scipy.ndimage.distance_transform_edt` rounded to float32) and faster on these 64 × 64
    images (≈ 30 µs against 47). IPP is turned off for this call on the calling thread only
    (OpenCV keeps the switch per thread). The buffers stay 64-byte aligned as before: the
    buffers' alignment once changed the last bits (with IPP on), and it costs nothing to keep.
    """
    s = np.asarray(s)
    if not s.any():
        return np.full(s.shape, float(np.hypot(*s.shape)), dtype=np.float32)
    zero_at_white = _aligned(s.shape, np.uint8)
    np.equal(s, 0, out=zero_at_white, casting="unsafe")
    out = _aligned(s.shape, np.float32)
    ipp = cv2.ipp.useIPP()
    try:
        cv2.ipp.setUseIPP(False)
        return cv2.distanceTransform(zero_at_white, cv2.DIST_L2, cv2.DIST_MASK_PRECISE, dst=out)
    finally:
        cv2.ipp.setUseIPP(ipp)


def _aligned(shape: tuple[int, ...], dtype: type, alignment: int = 64) -> NDArray:
    item = np.dtype(dtype).itemsize
    n = math.prod(shape)  # not np.prod: this runs for every distance transform
    raw = np.empty(n * item + alignment, dtype=np.uint8)
    start = -raw.ctypes.data % alignment
    return raw[start : start + n * item].view(dtype).reshape(shape)


# An executed task succeeds when its final task image lies below this d_chamfer of the target
# (≈ 2 cm of centre error for the Ø 40 mm object): the one threshold that execution, the
# optimiser's checks and the evaluation share.
SUCCESS_CHAMFER = 100.0  # [px]


def chamfer(s1: NDArray, s2: NDArray) -> float:
    """Symmetric chamfer distance Σ(s1·DT(s2) + s2·DT(s1)) in px (paper eq. chamfer-distance).

    Two empty images are 0 apart; an empty against a non-empty one costs the image diagonal for
    each white pixel (see module docstring).
    """
    b1, b2 = np.asarray(s1) > 0, np.asarray(s2) > 0
    if b1.shape != b2.shape:
        raise ValueError(f"chamfer: images differ in shape {b1.shape} vs {b2.shape}")
    return float(
        (b1 * distance_to_white(b2)).sum(dtype=np.float64)
        + (b2 * distance_to_white(b1)).sum(dtype=np.float64)
    )


def chamfer_batch(s1: NDArray, s2: NDArray) -> NDArray[np.float64]:
    """`chamfer` over leading batch dimensions (..., H, W)."""
    a, b = np.asarray(s1), np.asarray(s2)
    a, b = np.broadcast_arrays(a, b)
    flat_a, flat_b = a.reshape(-1, *a.shape[-2:]), b.reshape(-1, *b.shape[-2:])
    out = np.array([chamfer(x, y) for x, y in zip(flat_a, flat_b, strict=True)])
    return out.reshape(a.shape[:-2])


def chamfer_pairs(
    images: NDArray, pairs: NDArray, known: dict[bytes, NDArray[np.float32]] | None = None
) -> NDArray[np.float64]:
    """`chamfer(images[i], images[j])` for every row (i, j) of `pairs`, bit-identical to it.

    Collection scores 1 + C_seq frame pairs of every kept move, and most frames repeat (the
    object rests before and after contact): each distinct image gets one distance transform, and
    identical images are 0 apart without any. Each sum Σ s_a·DT(s_b) is then taken over the
    white pixels of s_a only (a few dozen, not H·W); the sums are exact in float64 (each term
    is a float32 ≥ 2⁻²⁴ below the image diagonal, and the total stays below 2²⁹), so the order
    of summation cannot change a bit of `chamfer`'s result. (No matrix product: BLAS threads
    that spin after each call cost more CPU than the sums.)

    `known` (optional) keeps the distance transforms by image content across calls: collection
    scores s_start against s_end first, then all pairs of the kept move.
    """
    imgs = np.asarray(images) > 0
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    ids: dict[bytes, int] = {}
    keys = [im.tobytes() for im in imgs]
    uid = np.array([ids.setdefault(k, len(ids)) for k in keys], dtype=np.int64)
    out = np.zeros(len(pairs), dtype=np.float64)
    differ = np.flatnonzero(uid[pairs[:, 0]] != uid[pairs[:, 1]])
    if differ.size == 0:
        return out
    h, w = imgs.shape[-2:]
    if h * w * float(np.hypot(h, w)) >= 2.0**29:  # too large for the exactness argument
        return _chamfer_pairs_loop(imgs, pairs, uid, differ, out)
    used = np.unique(uid[pairs[differ]]).tolist()  # distinct images that take part
    first = [int(np.argmax(uid == u)) for u in used]
    slot = {u: k for k, u in enumerate(used)}
    known = {} if known is None else known
    for i in first:
        if keys[i] not in known:
            known[keys[i]] = distance_to_white(imgs[i])
    dts = np.stack([known[keys[i]].ravel() for i in first])
    sums = np.empty((len(used), len(used)))  # sums[a, b] = Σ s_a · DT(s_b)
    for a, i in enumerate(first):
        sums[a] = dts[:, np.flatnonzero(imgs[i])].sum(axis=1, dtype=np.float64)
    for n in differ.tolist():
        a, b = slot[int(uid[pairs[n, 0]])], slot[int(uid[pairs[n, 1]])]
        out[n] = float(sums[a, b] + sums[b, a])
    return out


def _chamfer_pairs_loop(
    imgs: NDArray[np.bool_],
    pairs: NDArray[np.int64],
    uid: NDArray[np.int64],
    differ: NDArray[np.int64],
    out: NDArray[np.float64],
) -> NDArray[np.float64]:
    dts: dict[int, NDArray[np.float32]] = {}

    def dt(k: int) -> NDArray[np.float32]:
        if uid[k] not in dts:
            dts[uid[k]] = distance_to_white(imgs[k])
        return dts[uid[k]]

    for n in differ:
        i, j = pairs[n]
        out[n] = float(
            (imgs[i] * dt(j)).sum(dtype=np.float64) + (imgs[j] * dt(i)).sum(dtype=np.float64)
        )
    return out


def blur(s: NDArray, c_blur: float = paper.C_blur) -> NDArray[np.float32]:
    """Paper eq. (blur): s' = 1 − tanh(C_blur · DT(1 − s)): 1 on the object, decaying away."""
    s = np.asarray(s)
    if not s.any():
        return np.zeros(s.shape, dtype=np.float32)
    return (1.0 - np.tanh(c_blur * distance_to_white(s))).astype(np.float32)


def blur_batch(
    s: NDArray, c_blur: float = paper.C_blur, dtype: type[np.floating] = np.float32
) -> NDArray[np.floating]:
    """blur() of every image of a stack, written straight into an array of `dtype`.

    Why not stack and cast: for 470,000 images (the samples of 9,400 executed moves) the list of
    float32 images, their stack and each cast's copy held 7.7 GB apiece, and `toolstudio train
    --experience` was killed for memory on a 24 GB machine. Filled in place, the stack costs
    only its own `dtype` array (float16 for training targets: 8 KB an image).
    """
    s = np.asarray(s)
    flat = s.reshape(-1, *s.shape[-2:])
    out = np.empty(flat.shape, dtype=dtype)
    for i, x in enumerate(flat):
        out[i] = blur(x, c_blur)
    return out.reshape(s.shape)


def mirror(img: NDArray) -> NDArray:
    """Mirror left↔right (x → −x); pair it with θ → −θ (see `toolstudio.geometry`)."""
    return np.ascontiguousarray(np.asarray(img)[..., ::-1])


def centroid_px(s: NDArray) -> tuple[float, float] | None:
    """(col, row) centre of the white pixels in continuous pixel coordinates, None if empty."""
    rows, cols = np.nonzero(np.asarray(s))
    if rows.size == 0:
        return None
    return float(cols.mean() + 0.5), float(rows.mean() + 0.5)


# --- segmentation -------------------------------------------------------------------------------
@dataclass(frozen=True)
class ColorThresholds:
    """HSV thresholds (OpenCV ranges: H 0..179) of the colour extraction; calibrated on a real rig.

    Red wraps around hue 0, hence two hue bands. The wire is silver: low saturation, high value.
    """

    red_low_1: tuple[int, int, int] = (0, 100, 60)
    red_high_1: tuple[int, int, int] = (10, 255, 255)
    red_low_2: tuple[int, int, int] = (170, 100, 60)
    red_high_2: tuple[int, int, int] = (179, 255, 255)
    wire_max_saturation: int = 60
    wire_min_value: int = 140

    def object_mask(self, hsv: NDArray[np.uint8]) -> NDArray[np.uint8]:
        a = cv2.inRange(hsv, self.red_low_1, self.red_high_1)
        b = cv2.inRange(hsv, self.red_low_2, self.red_high_2)
        return cv2.bitwise_or(a, b)

    def wire_mask(self, hsv: NDArray[np.uint8]) -> NDArray[np.uint8]:
        low = (0, 0, self.wire_min_value)
        high = (179, self.wire_max_saturation, 255)
        return cv2.bitwise_and(cv2.inRange(hsv, low, high), cv2.bitwise_not(self.object_mask(hsv)))


DEFAULT_THRESHOLDS = ColorThresholds()


def crop_transform(camera_from_world: NDArray, region: ImageFrame) -> NDArray[np.float64]:
    """Homography taking a camera pixel to a pixel of `region` (OpenCV: integer = pixel centre)."""
    (x0, x1), (y0, y1) = region.x_range, region.y_range
    px, py = (x1 - x0) / region.size, (y1 - y0) / region.size
    world_from_crop = np.array([[px, 0, x0 + px / 2], [0, -py, y1 - py / 2], [0, 0, 1.0]])
    camera_from_crop = np.asarray(camera_from_world) @ world_from_crop
    return np.linalg.inv(camera_from_crop)


Window = tuple[int, int, int, int]  # (row0, col0, row1, col1) of an image, end exclusive


def crop(
    frame_rgb: NDArray[np.uint8],
    camera_from_world: NDArray,
    region: ImageFrame,
    window: Window | None = None,
) -> NDArray:
    """Step "Crop": the metric `region` of the table, rectified, at region.size² pixels.

    With `window`, only those pixels of the crop are computed (the same values as in the full
    crop, which only its offset changes).
    """
    m = _crop_matrix(np.asarray(camera_from_world, dtype=np.float64).tobytes(), region, window)
    if window is None:
        shape = (region.size, region.size)
    else:
        r0, c0, r1, c1 = window
        shape = (c1 - c0, r1 - r0)
    return cv2.warpPerspective(frame_rgb, m, shape, flags=cv2.INTER_LINEAR, borderValue=(0, 0, 0))


@functools.lru_cache(maxsize=4096)
def _crop_matrix(
    camera_from_world: bytes, region: ImageFrame, window: Window | None
) -> NDArray[np.float64]:
    """`crop`'s warp matrix, remembered: a camera's homography is fixed, and the simulator's
    object windows repeat, so the 3×3 inverse is not recomputed for every frame."""
    m = crop_transform(np.frombuffer(camera_from_world, dtype=np.float64).reshape(3, 3), region)
    if window is not None:
        r0, c0, _, _ = window
        m = np.array([[1.0, 0, -c0], [0, 1.0, -r0], [0, 0, 1.0]]) @ m
    m.flags.writeable = False
    return m


@functools.lru_cache(maxsize=16)
def _ellipse(kernel: int) -> NDArray[np.uint8]:
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (kernel, kernel))
    k.flags.writeable = False
    return k


def crop_footprint(camera_from_crop: NDArray, window: Window, margin: int = 3) -> Window:
    """(v0, u0, v1, u1): the camera pixels that `crop(..., window)` reads (bilinear + margin).

    `camera_from_crop` is `inv(crop_transform(camera_from_world, region))`, computed once.
    """
    r0, c0, r1, c1 = window
    corners = np.array([[c0, r0], [c1, r0], [c0, r1], [c1, r1]], dtype=float)
    uv = apply_homography(camera_from_crop, corners)
    u0, v0 = np.floor(uv.min(axis=0)).astype(int) - margin
    u1, v1 = np.ceil(uv.max(axis=0)).astype(int) + margin
    return int(v0), int(u0), int(v1), int(u1)


def clean_and_resize(
    mask: NDArray[np.uint8],
    size: int | tuple[int, int],
    coverage: float,
    kernel: int,
    out: NDArray[np.uint8] | None = None,
) -> Image:
    """Steps "Closing", "Opening" and "Resize": a supersampled 0/255 mask → size² 0/1 image.

    INTER_AREA averages, then a coverage threshold decides: thin wires survive where
    nearest-neighbour resizing would drop them. `size` may be (width, height) for a window.
    `out` (optional, of the output's shape): written there instead (a window of a larger image,
    as the wire raster pastes its crop), with the same pixels.
    """
    k = _ellipse(kernel)
    mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, k)
    cv2.morphologyEx(mask, cv2.MORPH_OPEN, k, dst=mask)
    dsize = (size, size) if isinstance(size, int) else size
    small = cv2.resize(mask, dsize, interpolation=cv2.INTER_AREA)
    if out is None:
        return (small >= coverage * 255).astype(np.uint8)
    np.greater_equal(small, coverage * 255, out=out, casting="unsafe")
    return out


def segment(
    frame_rgb: NDArray[np.uint8],
    camera_from_world: NDArray,
    region: ImageFrame,
    kind: str,
    cam: CameraConfig,
    thresholds: ColorThresholds = DEFAULT_THRESHOLDS,
    window: Window | None = None,
) -> Image:
    """Crop → colour extraction → closing → opening → resize (paper, "Detailed Implementation").

    `kind` is "object" (the task image s) or "wire" (the tool image t). The simulated and the
    real camera both end here; only where the frame comes from differs.

    `window` (row0, col0, row1, col1 of the output image) segments only those pixels and leaves
    the rest 0: the same image whenever nothing of `kind` lies within 2 output pixels of the
    window's edge (the simulator uses it around the object, where it is ~10× cheaper).
    """
    if frame_rgb.ndim != 3 or frame_rgb.shape[2] != 3 or frame_rgb.dtype != np.uint8:
        raise ValueError(f"segment: expected an H×W×3 uint8 RGB frame, got {frame_rgb.shape}")
    big = region.scaled(cam.supersample)
    ss = cam.supersample
    big_window = None if window is None else tuple(v * ss for v in window)
    rgb = crop(frame_rgb, camera_from_world, big, big_window)  # type: ignore[arg-type]
    hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)
    if kind == "object":
        mask, coverage = thresholds.object_mask(hsv), cam.task_coverage
    elif kind == "wire":
        mask, coverage = thresholds.wire_mask(hsv), cam.tool_coverage
    else:
        raise ValueError(f"segment: kind must be 'object' or 'wire', not {kind!r}")
    if window is None:
        return clean_and_resize(mask, region.size, coverage, cam.morph_kernel)
    r0, c0, r1, c1 = window
    out = np.zeros((region.size, region.size), np.uint8)
    out[r0:r1, c0:c1] = clean_and_resize(mask, (c1 - c0, r1 - r0), coverage, cam.morph_kernel)
    return out
