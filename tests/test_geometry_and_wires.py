"""Kinematics, image frames, mirroring and wire rasters agree with each other."""

from __future__ import annotations

import numpy as np
import pytest

from toolstudio.config import DEFAULT_RIG, ConfigError, RigConfig
from toolstudio.geometry import (
    joint_positions,
    mount_pixel,
    task_frame,
    tool_frame,
    tool_to_world,
    world_to_tool,
)
from toolstudio.imaging import chamfer, mirror
from toolstudio.rig.sim import SimRig, render_object_image
from toolstudio.wire import FAMILY_MIX, Wire, WireError, random_wire, rasterize


def test_theta_zero_points_straight_ahead_and_ccw_is_positive() -> None:
    pts = joint_positions(DEFAULT_RIG, [0.0, 0.0])
    np.testing.assert_allclose(pts, [[0, 0], [0, 0.15], [0, 0.25]], atol=1e-12)
    left = joint_positions(DEFAULT_RIG, [np.pi / 2, 0.0])[-1]
    np.testing.assert_allclose(left, [-0.25, 0.0], atol=1e-12)  # counter-clockwise → −x


def test_tool_frame_round_trip_and_axes() -> None:
    theta = np.radians([20.0, -35.0])
    pts = np.array([[0.0, 0.0], [0.1, 0.05], [-0.03, 0.2]])
    np.testing.assert_allclose(
        world_to_tool(DEFAULT_RIG, theta, tool_to_world(DEFAULT_RIG, theta, pts)), pts
    )
    np.testing.assert_allclose(
        tool_to_world(DEFAULT_RIG, theta, [[0, 0]])[0], joint_positions(DEFAULT_RIG, theta)[-1]
    )


def test_image_frames_put_the_mount_at_the_bottom_centre() -> None:
    assert mount_pixel(DEFAULT_RIG) == (63, 32)
    f = task_frame(DEFAULT_RIG)
    assert f.pixel_size[0] == pytest.approx(0.5 / 64)
    np.testing.assert_allclose(f.to_metres(f.to_pixel([0.1, 0.3])), [0.1, 0.3])


def test_mirroring_the_world_mirrors_the_images_and_the_angles() -> None:
    xy = np.array([0.11, 0.37])
    np.testing.assert_array_equal(
        render_object_image(DEFAULT_RIG, xy * [-1, 1]), mirror(render_object_image(DEFAULT_RIG, xy))
    )
    theta = np.radians([25.0, -10.0])
    a = joint_positions(DEFAULT_RIG, theta)
    b = joint_positions(DEFAULT_RIG, -theta)
    np.testing.assert_allclose(b, a * [-1, 1], atol=1e-12)
    wire = random_wire(np.random.default_rng(5), DEFAULT_RIG, "hook")
    a, b = rasterize(wire.mirrored(), DEFAULT_RIG), mirror(rasterize(wire, DEFAULT_RIG))
    assert chamfer(a, b) <= 0.1 * a.sum()  # equal up to the line drawing's rounding


@pytest.mark.parametrize("family", list(FAMILY_MIX))
def test_random_tools_fit_the_frame_and_never_vanish(family: str) -> None:
    rng = np.random.default_rng(11)
    lo, hi = DEFAULT_RIG.tool.random_length
    for _ in range(20):
        wire = random_wire(rng, DEFAULT_RIG, family)
        wire.check_fits(DEFAULT_RIG)
        assert lo - 1e-6 <= wire.length <= hi + 1e-6
        img = rasterize(wire, DEFAULT_RIG)
        # one white pixel at least every ~pixel of length: a 3 mm wire never breaks up at 64×64
        assert img.sum() >= 0.8 * wire.length / tool_frame(DEFAULT_RIG).pixel_size[0]
        assert img[mount_pixel(DEFAULT_RIG)] == 1


def test_the_camera_sees_the_tool_as_the_raster_does() -> None:
    rig = SimRig(DEFAULT_RIG)
    rng = np.random.default_rng(2)
    for family in FAMILY_MIX:
        wire = random_wire(rng, DEFAULT_RIG, family)
        rig.attach_tool(wire)
        seen, drawn = rig.tool_image(), rasterize(wire, DEFAULT_RIG)
        assert chamfer(seen, drawn) < 0.5 * drawn.sum()  # on average within half a pixel


def test_bad_wires_are_refused_with_reasons() -> None:
    with pytest.raises(WireError, match="at least 2 points"):
        Wire(np.zeros((1, 2)))
    with pytest.raises(WireError, match="from the mount"):
        Wire(np.array([[0.05, 0.0], [0.05, 0.1]])).check_fits(DEFAULT_RIG)
    with pytest.raises(WireError, match="leaves the tool frame"):
        Wire(np.array([[0.0, 0.0], [0.3, 0.1]])).check_fits(DEFAULT_RIG)


def test_rig_config_round_trips_and_names_differences(tmp_path) -> None:
    rig = RigConfig.from_dict(DEFAULT_RIG.to_dict())
    assert rig == DEFAULT_RIG and rig.fingerprint() == DEFAULT_RIG.fingerprint()
    path = tmp_path / "rig.toml"
    path.write_text("[arm]\nlink_lengths = [0.2, 0.1]\n")
    other = RigConfig.load(path)
    assert other.arm.link_lengths == (0.2, 0.1)
    assert other.fingerprint() != DEFAULT_RIG.fingerprint()
    assert any("link_lengths" in d for d in other.differences(DEFAULT_RIG))
    path.write_text("[arm]\nlink_lenghts = [0.2, 0.1]\n")
    with pytest.raises(ConfigError, match=r"unknown key.*link_lenghts"):
        RigConfig.load(path)


def test_tool_files_are_read_or_refused_with_the_reason(tmp_path) -> None:
    import cv2

    from toolstudio.wire import load_tool_file

    wire = random_wire(np.random.default_rng(3), DEFAULT_RIG, "L")
    (tmp_path / "w.json").write_text(__import__("json").dumps(wire.to_json()))
    assert np.allclose(
        load_tool_file(tmp_path / "w.json", DEFAULT_RIG).points, wire.points, atol=1e-6
    )
    cv2.imwrite(str(tmp_path / "t.png"), rasterize(wire, DEFAULT_RIG) * 255)
    np.testing.assert_array_equal(
        load_tool_file(tmp_path / "t.png", DEFAULT_RIG), rasterize(wire, DEFAULT_RIG)
    )
    with pytest.raises(WireError, match="does not exist"):
        load_tool_file(tmp_path / "nope.png", DEFAULT_RIG)
    cv2.imwrite(str(tmp_path / "small.png"), np.full((32, 32), 255, np.uint8))
    with pytest.raises(WireError, match="must be 64×64"):
        load_tool_file(tmp_path / "small.png", DEFAULT_RIG)
    cv2.imwrite(str(tmp_path / "black.png"), np.zeros((64, 64), np.uint8))
    with pytest.raises(WireError, match="all black"):
        load_tool_file(tmp_path / "black.png", DEFAULT_RIG)


def test_spline_tools_are_scipys_bspline_bit_for_bit() -> None:
    """Spline tools are evaluated without SciPy (its import costs every collection worker ≈0.4 s)."""
    from scipy.interpolate import BSpline

    from toolstudio.wire import _bspline

    rng = np.random.default_rng(0)
    x = np.linspace(0, 1, 200)
    for _ in range(300):
        k, degree = int(rng.integers(4, 8)), int(rng.integers(1, 4))
        ctrl = rng.uniform(-0.1, 0.2, (k, 2))
        inner = np.sort(rng.uniform(0, 1, k - degree - 1))
        knots = np.concatenate([np.zeros(degree + 1), inner, np.ones(degree + 1)])
        assert np.array_equal(_bspline(knots, ctrl, degree, x), BSpline(knots, ctrl, degree)(x))
