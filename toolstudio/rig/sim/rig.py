"""The simulated rig: the pymunk world, its arm and camera, behind the same `Rig` interface as
the real arm + camera; deterministic for a seed."""

from __future__ import annotations

import functools
import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from toolstudio.config import RigConfig
from toolstudio.geometry import ImageFrame, task_frame
from toolstudio.imaging import Image, Window, crop_footprint, crop_transform, segment
from toolstudio.rig.base import Arm, FrameCallback, ObjectVariation, Rig, RigErrors, check_limits
from toolstudio.rig.sim.camera import SimCamera
from toolstudio.rig.sim.world import SimWorld
from toolstudio.wire import Wire


class SimArm(Arm):
    def __init__(self, world: SimWorld) -> None:
        self.world = world
        self.rig = world.rig

    def angles(self) -> NDArray[np.float64]:
        return self.world.theta.copy()

    def _move(self, theta_end: NDArray[np.float64], on_frame: FrameCallback | None) -> None:
        self.world.move(theta_end, on_frame)


class SimRig(Rig):
    """The default backend: no hardware, same interfaces, deterministic for a seed."""

    def __init__(self, config: RigConfig, seed: int | None = None) -> None:
        self.config = config
        self.world = SimWorld(config)
        self.arm: SimArm = SimArm(self.world)
        self.camera: SimCamera = SimCamera(self.world, seed)
        self._cache_key: tuple[float, float, float, float] | None = None
        self._cache_image: Image | None = None
        self._patch_key: tuple | None = None  # what the camera patch of a window depends on
        self.errors = RigErrors()  # the world's camera and gear errors (`set_errors`)

    free_staging = True  # jumps, and nobody is asked to place anything
    live_camera = False  # the world changes only through this object
    renders_states = True

    @property
    def wire(self) -> Wire | None:
        return self.world.wire

    @wire.setter
    def wire(self, wire: Wire | None) -> None:
        self.world.attach_wire(wire)

    def attach_tool(self, wire: Wire | None) -> None:
        self.world.attach_wire(wire)

    def place_object(
        self,
        xy: ArrayLike,
        friction_scale: float = 1.0,
        variation: ObjectVariation | None = None,
        angle: float = 0.0,
    ) -> list[str]:
        """As on any rig; `angle` turns the object (a square) as it is put down."""
        variation = variation or ObjectVariation.uniform(friction_scale)
        return self.world.place_object(np.asarray(xy, dtype=float), variation, angle)

    def set_errors(self, errors: RigErrors) -> None:
        """The world's camera offset and rotation and its gears' backlash, until set again."""
        self.errors = errors
        self.camera.set_errors(errors)
        self.world.backlash = errors.backlash
        self._cache_key, self._cache_image = None, None

    def remove_object(self) -> None:
        self.world.remove_object()

    def object_position(self) -> NDArray[np.float64] | None:
        return self.world.object_position()

    def teleport(self, theta: ArrayLike) -> None:
        """Set the arm pose without sweeping through the world (a move with no object present)."""
        theta = np.asarray(theta, dtype=float)
        check_limits(self.config, theta)
        self.world.stage(theta)

    def go_to(self, theta: ArrayLike) -> None:
        self.teleport(theta)

    def take_events(self) -> list[str]:
        events, self.world.events = self.world.events, []
        return events

    def reset(self, seed: int | None = None) -> None:
        """A fresh world with the same tool: arm at θ = 0, no object, camera noise reseeded.

        pymunk's contact order depends on the space's history, so an episode after others can
        differ in the last bits from the same episode in a new world; resetting makes an episode
        a function of its own seed only (resumable, parallel collection relies on it).
        """
        wire = self.world.wire
        self.world = SimWorld(self.config)
        self.world.backlash = self.errors.backlash
        self.world.attach_wire(wire)
        self.arm.world = self.world
        self.camera.world = self.world
        self.camera.reseed(seed)
        self._cache_key, self._cache_image = None, None

    def task_image(self) -> Image:
        """As on any rig (render + segment), memoised on the object pose when there is no noise.

        The arm and wire are background in s, so with a noiseless camera the image is a pure
        function of where the object is; a stationary object (most frames) costs nothing.
        """
        if self.config.camera.noise_sigma > 0:
            return super().task_image()
        pos = self.world.object_position()
        radius = self.world.object_radius
        turn = self.world.object_angle() if self.world.placed.shape == "square" else 0.0
        key = None if pos is None else (float(pos[0]), float(pos[1]), radius, turn)
        if self._cache_key != key or self._cache_image is None:
            self._cache_image = self.render_task_image()
            self._cache_key = key
        return self._cache_image.copy()

    def render_task_image(self) -> Image:
        """s of the world as it is now, always rendered (no memo); around the object if noiseless."""
        pos = self.world.object_position()
        if self.config.camera.noise_sigma > 0 or pos is None:
            return super().task_image()
        angle = np.array([self.world.object_angle()])
        return self.render_task_images(self.world.theta[None], pos[None], angle)[0]

    def render_task_images(
        self, thetas: ArrayLike, positions: ArrayLike, angles: ArrayLike | None = None
    ) -> list[Image]:
        """`render_task_image` of the world with the arm at θ_j (N, n) and the object at p_j (N, 2),
        turned by angles_j (N,) (a square's image turns; default 0).

        Noiseless camera only. Each image is drawn (`SimCamera.read_patches`) and segmented on its
        own, with the pixels `render_task_image` gives with the world in that state; the camera
        patch of each window is planned once per process.
        """
        if self.config.camera.noise_sigma > 0:
            raise ValueError("batch rendering is for the noiseless camera (noise is per frame)")
        thetas = np.asarray(thetas, dtype=float).reshape(-1, self.config.arm.n_joints)
        positions = np.asarray(positions, dtype=float).reshape(-1, 2)
        region, cam = task_frame(self.config), self.camera
        size = region.size
        radius = max(self.config.object.radius, self.world.object_radius)  # a varied object too
        pad = radius / min(region.pixel_size) + 2
        windows: list[Window | None] = []
        plans: list[tuple[Window, NDArray[np.float64]] | None] = []
        # Around where the object appears: off where it is, for a mis-calibrated camera.
        for col, row in region.to_pixel(cam.seen(positions)).tolist():
            c0, c1 = max(0, math.floor(col - pad)), min(size, math.ceil(col + pad))
            r0, r1 = max(0, math.floor(row - pad)), min(size, math.ceil(row + pad))
            if c1 <= c0 or r1 <= r0:  # entirely outside the task image
                windows.append(None)
                plans.append(None)
                continue
            window = (r0, c0, r1, c1)
            windows.append(window)
            plans.append(self._patch_for(window))
        turns = None if angles is None else np.asarray(angles, dtype=float).reshape(-1)
        patches = self.camera.read_patches(
            thetas, positions, [None if plan is None else plan[0] for plan in plans], turns
        )
        cfg, thresholds = self.config.camera, cam.thresholds
        out: list[Image] = []
        for win, plan, patch in zip(windows, plans, patches, strict=True):
            if win is None or plan is None or patch is None:
                out.append(np.zeros((size, size), np.uint8))
                continue
            out.append(segment(patch, plan[1], region, "object", cfg, thresholds, win))
        return out

    def _patch_for(self, window: Window) -> tuple[Window, NDArray[np.float64]]:
        """The camera patch (v0, u0, v1, u1) that segmenting `window` of s reads, and its pose.

        Windowed segmentation is bit-identical to the full frame (tests/test_collect.py checks
        thousands of poses): the window keeps 2 output pixels of black around the disc, so
        closing, opening and the block-wise INTER_AREA resize see the same pixels as in the
        full image; only the patch around the object is drawn and segmented (~5× faster).
        """
        if self._patch_key is None:
            cam = self.config.camera
            self._patch_key = (
                self.camera.camera_from_world.tobytes(),
                task_frame(self.config),
                cam.supersample,
                cam.height,
                cam.width,
            )
        return _patch_plan(*self._patch_key, window)


@functools.lru_cache(maxsize=16)
def _camera_from_crop(camera_from_world: bytes, region: ImageFrame) -> NDArray[np.float64]:
    cfw = np.frombuffer(camera_from_world, dtype=np.float64).reshape(3, 3)
    return np.asarray(np.linalg.inv(crop_transform(cfw, region)), dtype=np.float64)


@functools.lru_cache(maxsize=1 << 15)
def _patch_plan(
    camera_from_world: bytes,
    region: ImageFrame,
    supersample: int,
    height: int,
    width: int,
    window: Window,
) -> tuple[Window, NDArray[np.float64]]:
    """`SimRig._patch_for`, remembered per process: the same windows recur across tools."""
    camera_from_crop = _camera_from_crop(camera_from_world, region.scaled(supersample))
    big_window = tuple(v * supersample for v in window)
    v0, u0, v1, u1 = crop_footprint(camera_from_crop, big_window)  # type: ignore[arg-type]
    v0, u0, v1, u1 = max(v0, 0), max(u0, 0), min(v1, height), min(u1, width)
    cfw = np.frombuffer(camera_from_world, dtype=np.float64).reshape(3, 3)
    patch_from_world = np.array([[1.0, 0, -u0], [0, 1.0, -v0], [0, 0, 1.0]]) @ cfw
    patch_from_world.flags.writeable = False
    return (v0, u0, v1, u1), patch_from_world


def render_object_image(rig: RigConfig, xy: ArrayLike) -> Image:
    """The task image s of the object alone at xy, through the simulated camera and segmentation.

    Layout poses become s_current / s_target this way, so they look exactly like collected data.
    """
    sim = SimRig(rig)
    sim.place_object(np.asarray(xy, dtype=float))
    return sim.task_image()
