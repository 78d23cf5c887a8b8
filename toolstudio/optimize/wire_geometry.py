"""The optimiser's wire geometry in compiled loops (`wire_geometry.cpp`), bit for bit numpy's.

The start screens' clearances (`clearance_rows`) and the cleaning of a wire's raster
(`rasterize`); where the library cannot build (no compiler, `TOOLSTUDIO_KERNELS=0`), numpy's and
OpenCV's run: the same answers, slower.

Clearances. `collision.clearance_groups` is the definition: per pose, the arm's links and (where
the wire may be near) the wire's segments, each a `_distance_xy`, then exact minima. In numpy
that is ≈ 20 passes over (poses × segments) temporaries, several ns an element and ≈ 1 µs a
call: most of the toolstudio variant's geometry time (48 starts × 16 poses of every new wire,
and every wire's starts of every generation). The compiled loop does the same float operations
in the same order, without fused multiply-adds or reassociation, on numpy's own sines and
cosines, so it gives the same bits (tests/test_geometry_exact.py compares the two).

Rasters. `imaging.clean_and_resize` of a drawn wire is four OpenCV morphology passes and a
resize, ≈ 35 µs on a window of ≈ 9000 pixels, for every new wire. On a 0/255 drawing all of it
is integer: a max / min over the structuring element's taps, then a count of set pixels per
block, looked up in what OpenCV's resize and threshold make of that count (`keep_table`;
tests/test_geometry_exact.py checks it on every 4 × 4 pattern, and the rasters).
"""

from __future__ import annotations

import ctypes
import dataclasses
import functools
import subprocess
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from toolstudio.collision import SURE
from toolstudio.config import RigConfig
from toolstudio.imaging import Image, _ellipse, clean_and_resize
from toolstudio.optimize import kernels
from toolstudio.wire import Wire
from toolstudio.wire import rasterize as _rasterize

SOURCE = Path(__file__).with_name("wire_geometry.cpp")
# No -mavx2: plain x86-64 (or any) code; -ffp-contract=off: every product rounded, as numpy's.
FLAGS = ("-O3", "-ffp-contract=off", "-fno-math-errno", "-std=c++17", "-shared", "-fPIC")


@dataclass
class _State:
    tried: bool = False
    lib: ctypes.CDLL | None = None
    reason: str = "not built yet"


_state = _State()
_lock = threading.Lock()


def status() -> str:
    """ "wire_geometry" when the compiled loops run, else "numpy (reason)"."""
    return "wire_geometry" if _library() is not None else f"numpy ({_state.reason})"


def _library() -> ctypes.CDLL | None:
    """The library, built on first use; threads asking meanwhile wait for that one build (the
    answers are the same either way, but a build per thread would be wasted)."""
    if _state.tried:
        return _state.lib
    with _lock:
        if not _state.tried:
            _state.lib, reason = None, ""
            if not kernels._wanted():
                reason = f"{kernels.ENV}=0"
            else:
                try:
                    _state.lib = _load(kernels.build(SOURCE, FLAGS))
                except (OSError, subprocess.SubprocessError, RuntimeError) as e:
                    reason = f"{type(e).__name__}: {str(e)[:200]}"
            _state.reason, _state.tried = reason, True
    return _state.lib


def _load(path: Path) -> ctypes.CDLL:
    lib = ctypes.CDLL(str(path))
    p, i, d = ctypes.c_void_p, ctypes.c_int, ctypes.c_double
    lib.ts_clearance.argtypes = [i, i, p, d, d, *([p] * 5), i, *([p] * 7)]
    lib.ts_clearance.restype = None
    lib.ts_clean.argtypes = [p, i, i, p, i, i, i, p, p, i]
    lib.ts_clean.restype = None
    return lib


@dataclass(frozen=True)
class Clouds:
    """Distinct wires as one table: points (K, 2) concatenated, where each starts (W + 1,), and
    each one's farthest point from the mount (W,), as `collision._maybe_near` measures it."""

    points: NDArray[np.float64]
    offsets: NDArray[np.int32]
    reach: NDArray[np.float64]
    # the three arrays' addresses, read once: `ndarray.ctypes.data` costs ≈ 3 µs a read, and a
    # wire's table is screened every generation it survives
    at: tuple[int, int, int] = dataclasses.field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        at = (self.points.ctypes.data, self.offsets.ctypes.data, self.reach.ctypes.data)
        object.__setattr__(self, "at", at)


def clouds(points: Sequence[NDArray[np.float64]], reach: Sequence[float]) -> Clouds:
    sizes = np.fromiter((len(q) for q in points), dtype=np.int32, count=len(points))
    offsets = np.zeros(len(points) + 1, dtype=np.int32)
    np.cumsum(sizes, out=offsets[1:])
    flat = np.ascontiguousarray(np.concatenate(points) if len(points) else np.zeros((0, 2)))
    return Clouds(flat, offsets, np.asarray(reach, dtype=np.float64))


@dataclass(frozen=True)
class _Arm:
    """A rig's constants for `ts_clearance`, with their addresses (kept alive here)."""

    rig: RigConfig
    lengths: NDArray[np.float64]
    radii: NDArray[np.float64]  # link, wire, object, SURE
    base: tuple[float, float]
    lengths_at: int
    radii_at: int


_ARMS: dict[int, _Arm] = {}  # by id: hashing a rig costs more than a screen of 48 starts


def _arm(rig: RigConfig) -> _Arm:
    known = _ARMS.get(id(rig))
    if known is None or known.rig is not rig:
        if len(_ARMS) >= 16:  # the rigs of a test session: keep a few
            _ARMS.clear()
        lengths = np.ascontiguousarray(rig.arm.link_lengths, dtype=np.float64)
        radii = np.array([rig.arm.link_radius, rig.tool.wire_diameter / 2, rig.object.radius, SURE])
        base = float(rig.arm.base[0]), float(rig.arm.base[1])
        at = lengths.ctypes.data, radii.ctypes.data
        known = _ARMS[id(rig)] = _Arm(rig, lengths, radii, base, *at)
    return known


def clearance_rows(
    rig: RigConfig,
    table: Clouds,
    wire: NDArray[np.int32],
    thetas: NDArray[np.float64],
    p: NDArray[np.float64],
    floor: NDArray[np.float64] | None,
) -> NDArray[np.float64] | None:
    """`clearance_groups` of rows: poses θ (R, n), objects p (R, 2), row r's wire
    `wire[r]` of `table` (−1: none), floors (R,) or None → gaps (R,) [m]; None where the
    compiled loop is not available (the caller then runs numpy's)."""
    lib = _library()
    if lib is None:
        return None
    thetas = np.ascontiguousarray(thetas, dtype=np.float64)
    rows, n = thetas.shape
    phi = np.cumsum(thetas, axis=-1)  # as joint_positions and _wire_gaps compute them
    trig = np.empty((2, rows, n))  # sin φ, cos φ in one buffer: one address to read, not two
    np.sin(phi, out=trig[0])
    np.cos(phi, out=trig[1])
    trig_at = trig.ctypes.data
    sin_at, cos_at = trig_at, trig_at + 8 * rows * n
    turn = thetas.sum(axis=1)  # the wire's angle: φ's last column where it has the same bits
    if np.array_equal(turn.view(np.int64), phi[:, -1].view(np.int64)):
        # the wire's cosines and sines: φ's, from their first row's last element
        c_at, s_at, stride = cos_at + 8 * (n - 1), sin_at + 8 * (n - 1), n
        keep: tuple = ()
    else:
        keep = np.cos(turn), np.sin(turn)
        c_at, s_at, stride = keep[0].ctypes.data, keep[1].ctypes.data, 1
    arm = _arm(rig)
    p = np.ascontiguousarray(p, dtype=np.float64)
    wire = np.ascontiguousarray(wire, dtype=np.int32)
    fl = None if floor is None else np.ascontiguousarray(floor, dtype=np.float64)
    out = np.empty(rows)
    lib.ts_clearance(
        rows, n, arm.lengths_at, *arm.base, p.ctypes.data, sin_at, cos_at, c_at, s_at, stride,
        wire.ctypes.data, *table.at, None if fl is None else fl.ctypes.data, arm.radii_at,
        out.ctypes.data,
    )  # fmt: skip
    del keep  # alive until the call returned
    return out


def rasterize(wire: Wire, rig: RigConfig) -> Image:
    """`wire.rasterize`, its window cleaned by the compiled loop where it runs."""
    return _rasterize(wire, rig, _clean if _library() is not None else clean_and_resize)


@dataclass(frozen=True)
class _Cleaning:
    """One (kernel, block, coverage)'s constants for `ts_clean`, with their addresses."""

    taps: NDArray[np.int32]  # (T, 2): (dy, dx) of the structuring element's set elements
    keep: NDArray[np.uint8]  # `keep_table`
    taps_at: int
    keep_at: int


@functools.lru_cache(maxsize=16)
def _cleaning(kernel: int, block: int, coverage: float) -> _Cleaning:
    dy, dx = np.nonzero(_ellipse(kernel))  # from the anchor, the centre
    taps = np.ascontiguousarray(np.stack([dy, dx], axis=1) - kernel // 2, dtype=np.int32)
    keep = keep_table(block, coverage)
    return _Cleaning(taps, keep, taps.ctypes.data, keep.ctypes.data)


@functools.lru_cache(maxsize=16)
def keep_table(block: int, coverage: float) -> NDArray[np.uint8]:
    """(block² + 1,): 0/1, what INTER_AREA and the threshold make of a block with that many
    255 pixels, as OpenCV computes it (a 0/255 block's mean is its count × 255 / block²)."""
    out = np.zeros(block * block + 1, np.uint8)
    for n in range(len(out)):
        one = np.zeros(block * block, np.uint8)
        one[:n] = 255
        small = cv2.resize(one.reshape(block, block), (1, 1), interpolation=cv2.INTER_AREA)
        out[n] = small[0, 0] >= coverage * 255
    out.flags.writeable = False
    return out


def _clean(
    mask: NDArray[np.uint8],
    size: tuple[int, int],
    coverage: float,
    kernel: int,
    out: NDArray[np.uint8],
) -> NDArray[np.uint8]:
    """`clean_and_resize(mask, size, coverage, kernel, out)` of a 0/255 mask (a wire drawn in
    255 on zeros, as `wire._window` draws it), compiled; OpenCV's where the shapes do not fit."""
    h, w = mask.shape
    block = h // size[1]
    lib = _library()
    fits = block * size[1] == h and block * size[0] == w and 0 < block <= 15  # 15² < 256
    if lib is None or not fits or not mask.flags.c_contiguous or out.strides[1] != 1:
        return clean_and_resize(mask, size, coverage, kernel, out)
    c = _cleaning(kernel, block, coverage)
    lib.ts_clean(
        mask.ctypes.data, h, w, c.taps_at, len(c.taps), kernel // 2, block, c.keep_at,
        out.ctypes.data, out.strides[0],
    )  # fmt: skip
    return out
