"""Distances, blur, mirror and segmentation: the measurements everything else is judged by."""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest

from toolstudio import paper
from toolstudio.config import DEFAULT_RIG
from toolstudio.geometry import task_frame
from toolstudio.imaging import blur, blur_batch, centroid_px, chamfer, distance_to_white, mirror
from toolstudio.rig.sim import SimRig


def brute_distance_to_white(s: np.ndarray) -> np.ndarray:
    rows, cols = np.nonzero(s)
    r, c = np.mgrid[: s.shape[0], : s.shape[1]]
    d = np.hypot(r[..., None] - rows, c[..., None] - cols)
    return d.min(axis=-1)


def brute_chamfer(a: np.ndarray, b: np.ndarray) -> float:
    return float((a * brute_distance_to_white(b)).sum() + (b * brute_distance_to_white(a)).sum())


def test_two_single_pixels_five_apart_give_ten() -> None:
    a = np.zeros((64, 64), np.uint8)
    b = np.zeros((64, 64), np.uint8)
    a[10, 10] = 1
    b[10, 15] = 1
    assert chamfer(a, b) == pytest.approx(10.0)
    b[10, 15], b[13, 14] = 0, 1  # a 3-4-5 triangle
    assert chamfer(a, b) == pytest.approx(10.0)


def test_chamfer_matches_brute_force_on_random_images() -> None:
    rng = np.random.default_rng(0)
    for _ in range(10):
        a = (rng.random((32, 32)) < rng.uniform(0.005, 0.1)).astype(np.uint8)
        b = (rng.random((32, 32)) < rng.uniform(0.005, 0.1)).astype(np.uint8)
        a[rng.integers(32), rng.integers(32)] = 1
        b[rng.integers(32), rng.integers(32)] = 1
        assert chamfer(a, b) == pytest.approx(brute_chamfer(a, b), rel=1e-5)
    assert chamfer(a, a) == 0.0


def test_blur_matches_brute_force_and_is_one_on_the_object() -> None:
    rng = np.random.default_rng(1)
    s = (rng.random((32, 32)) < 0.02).astype(np.uint8)
    s[5, 5] = 1
    expected = 1.0 - np.tanh(paper.C_blur * brute_distance_to_white(s))
    np.testing.assert_allclose(blur(s), expected, atol=1e-5)
    assert np.all(blur(s)[s > 0] == 1.0)
    assert blur(s, c_blur=1.0)[0, 31] < blur(s)[0, 31]  # larger C_blur blurs less


def exact_distance_to_white(s: np.ndarray) -> np.ndarray:
    """√ of the integer squared distance, rounded once: the same bits on every machine."""
    rows, cols = np.nonzero(s)
    r, c = np.mgrid[: s.shape[0], : s.shape[1]]
    squared = ((r[..., None] - rows) ** 2 + (c[..., None] - cols) ** 2).min(axis=-1)
    return np.sqrt(squared.astype(np.float64)).astype(np.float32)


def test_distances_are_exact_to_the_bit_whatever_the_cpu() -> None:
    """A seeded collection must give the same dataset on any machine: its changed / unchanged
    decisions and the verdicts' chamfer distances all rest on these distances. Intel IPP's
    transform, which OpenCV calls by default on x86, is off in the last bits, differently on
    each CPU (every image here differs under it)."""
    import cv2

    rng = np.random.default_rng(7)
    for i in range(60):
        s = np.zeros((64, 64), np.uint8)
        if i % 3 == 0:
            centre = tuple(int(v) for v in rng.integers(0, 64, 2))
            cv2.circle(s, centre, int(rng.integers(1, 25)), 1, -1)
        elif i % 3 == 1:
            s = (rng.random((64, 64)) < rng.uniform(0.002, 0.05)).astype(np.uint8)
        else:
            line = rng.integers(0, 64, (5, 1, 2)).astype(np.int32)
            cv2.polylines(s, [line], False, 1, int(rng.integers(1, 4)))
        s[rng.integers(64), rng.integers(64)] = 1
        ipp = cv2.ipp.useIPP()
        got = distance_to_white(s)
        assert cv2.ipp.useIPP() == ipp  # the caller's switch is left as it was
        assert got.dtype == np.float32
        np.testing.assert_array_equal(got, exact_distance_to_white(s))


def test_empty_images_have_defined_finite_results() -> None:
    empty = np.zeros((64, 64), np.uint8)
    one = empty.copy()
    one[3, 4] = 1
    assert chamfer(empty, empty) == 0.0
    diag = np.hypot(64, 64)
    assert chamfer(empty, one) == pytest.approx(diag)
    assert np.all(np.isfinite(distance_to_white(empty)))
    assert np.all(blur(empty) == 0.0)


def test_mirror_flips_left_right() -> None:
    s = np.zeros((4, 6), np.uint8)
    s[1, 0] = 1
    m = mirror(s)
    assert m[1, 5] == 1 and m.sum() == 1
    np.testing.assert_array_equal(mirror(m), s)


@pytest.mark.parametrize("xy", [(0.0, 0.40), (-0.17, 0.31), (0.2, 0.12), (0.083, 0.452)])
def test_segmented_object_lies_within_one_pixel_of_its_true_position(xy) -> None:
    rig = SimRig(DEFAULT_RIG)
    rig.teleport(np.radians([40.0, 40.0]) * (1 if xy[0] > 0 else -1))  # arm out of the way
    assert rig.place_object(xy) == []
    s = rig.task_image()
    col, row = centroid_px(s)
    true_col, true_row = task_frame(DEFAULT_RIG).to_pixel(xy)
    assert abs(col - true_col) <= 1.0 and abs(row - true_row) <= 1.0
    # the object is about its true size: π r² in pixels
    r_px = DEFAULT_RIG.object.radius / task_frame(DEFAULT_RIG).pixel_size[0]
    assert abs(s.sum() - np.pi * r_px**2) < 0.35 * np.pi * r_px**2


def test_segmentation_ignores_arm_and_wire_and_survives_camera_noise() -> None:
    from dataclasses import replace

    from toolstudio.wire import Wire

    noisy = replace(DEFAULT_RIG, camera=replace(DEFAULT_RIG.camera, noise_sigma=8.0))
    rig = SimRig(noisy, seed=3)
    rig.attach_tool(Wire(np.array([[0.0, 0.0], [0.0, 0.2]])))
    assert rig.task_image().sum() == 0  # no object: arm and wire are background
    rig.place_object((0.15, 0.45))
    col, row = centroid_px(rig.task_image())
    true_col, true_row = task_frame(noisy).to_pixel((0.15, 0.45))
    assert abs(col - true_col) <= 1.0 and abs(row - true_row) <= 1.0


def _discs(n: int, rng: np.random.Generator) -> np.ndarray:
    yy, xx = np.mgrid[:64, :64]
    c = rng.uniform(8, 56, (n, 2))
    return ((yy - c[:, :1, None]) ** 2 + (xx - c[:, 1:, None]) ** 2 < 36).astype(np.uint8)


def test_blur_batch_is_blur_of_each_image_in_the_asked_dtype() -> None:
    s = _discs(6, np.random.default_rng(0)).reshape(2, 3, 64, 64)
    s[1, 2] = 0  # an empty image blurs to zeros
    for dtype in (np.float32, np.float16):
        out = blur_batch(s, paper.C_blur, dtype)
        assert out.shape == s.shape and out.dtype == dtype
        for idx in np.ndindex(2, 3):
            np.testing.assert_allclose(out[idx], blur(s[idx]).astype(dtype), rtol=0, atol=0)


def test_blur_batch_holds_only_its_output() -> None:
    """Training targets of many executed moves: building them once held four copies of the stack
    (the OOM of `train --experience` with 9,400 moves); now the peak is the output itself."""
    s = _discs(2000, np.random.default_rng(1))
    tracemalloc.start()
    try:
        out = blur_batch(s, paper.C_blur, np.float16)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 1.5 * out.nbytes  # one float16 stack (16 MB) and a few per-image buffers
