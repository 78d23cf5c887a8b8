"""The simulated rig: a pymunk world that looks to the rest of the code like the real arm + camera.

Physics choices and their reasons are in `shared/notes/pymunk.md`: no gravity (top-down), a tiny
collision slop (the default is 10 cm in SI units), kinematic links moved by setting velocities so
they reach the interpolated pose at the end of each sub-step, and Coulomb table friction as a
pivot + gear joint with `max_bias = 0`. The object is rebuilt on every placement so cached
contacts never leak from one sample into the next, which keeps runs bit-identical for a seed.
"""

from __future__ import annotations

import itertools
import math

import cv2
import numpy as np
import pymunk
from numpy.typing import ArrayLike, NDArray

from toolstudio.collision import clearance
from toolstudio.config import RigConfig
from toolstudio.geometry import (
    camera_homography,
    joint_positions,
    task_frame,
    tool_to_world,
    within_limits,
)
from toolstudio.imaging import Image, Window, crop_footprint, crop_transform, segment
from toolstudio.rig.base import Arm, Camera, FrameCallback, Rig
from toolstudio.wire import Wire

# Colours of the simulated camera (RGB): a black sheet, a dark arm (background for the
# segmentation), a silver wire and a red object, as on the paper's rig.
BACKGROUND_RGB = (12, 12, 14)
ARM_RGB = (45, 55, 95)
WIRE_RGB = (205, 205, 210)
OBJECT_RGB = (205, 35, 30)

_LINK1, _LINK2, _OBJECT = 1, 2, 3


class SimWorld:
    """The pymunk space with two kinematic arm bodies and one dynamic object."""

    def __init__(self, rig: RigConfig) -> None:
        self.rig = rig
        if rig.arm.n_joints != 2:
            raise ValueError("the pymunk rig simulates a 2-joint arm (rig.arm.link_lengths)")
        self.space = pymunk.Space()
        self.space.gravity = (0.0, 0.0)
        self.space.iterations = rig.sim.iterations
        self.space.collision_slop = rig.sim.collision_slop
        self.theta = np.zeros(2)
        self.bodies = [pymunk.Body(body_type=pymunk.Body.KINEMATIC) for _ in range(2)]
        l1, l2 = rig.arm.link_lengths
        self._link_shapes = [
            pymunk.Segment(self.bodies[0], (0, 0), (0, l1), rig.arm.link_radius),
            pymunk.Segment(self.bodies[1], (0, 0), (0, l2), rig.arm.link_radius),
        ]
        for body, shape, kind in zip(self.bodies, self._link_shapes, (_LINK1, _LINK2), strict=True):
            shape.friction, shape.elasticity = 1.0, 0.0
            shape.collision_type = kind
            self.space.add(body, shape)
        self.wire: Wire | None = None
        self._wire_shapes: list[pymunk.Segment] = []
        self.object: pymunk.Body | None = None
        self._object_parts: list = []
        self.events: list[str] = []
        self._touching = {_LINK1: 0, _LINK2: 0}
        for kind in (_LINK1, _LINK2):
            self.space.on_collision(
                _OBJECT, kind, begin=self._contact_begin, separate=self._contact_end
            )
        self._set_pose(self.theta)

    # Contacts with both arm bodies at once mean the object is squeezed between two infinitely
    # heavy bodies: the solver then ejects it violently, which is no push worth learning from.
    def _contact_begin(self, arbiter: pymunk.Arbiter, space: pymunk.Space, data: dict) -> None:
        self._touching[arbiter.shapes[1].collision_type] += 1
        if self._touching[_LINK1] and self._touching[_LINK2]:
            self._event("pinched")

    def _contact_end(self, arbiter: pymunk.Arbiter, space: pymunk.Space, data: dict) -> None:
        kind = arbiter.shapes[1].collision_type
        self._touching[kind] = max(0, self._touching[kind] - 1)

    # -- arm -------------------------------------------------------------------------------------
    def _body_poses(self, theta: NDArray) -> list[tuple[tuple[float, float], float]]:
        # Plain floats: this runs at every frame, where numpy's per-call overhead dominated.
        t1, t2 = float(theta[0]), float(theta[1])
        bx, by = self.rig.arm.base
        l1 = self.rig.arm.link_lengths[0]
        elbow = (bx - l1 * math.sin(t1), by + l1 * math.cos(t1))
        return [((float(bx), float(by)), t1), (elbow, t1 + t2)]

    def _set_pose(self, theta: NDArray) -> None:
        for body, (pos, angle) in zip(self.bodies, self._body_poses(theta), strict=True):
            body.position, body.angle = pos, angle
            body.velocity, body.angular_velocity = (0.0, 0.0), 0.0
            self.space.reindex_shapes_for_body(body)
        self.theta = np.array(theta, dtype=float)

    def attach_wire(self, wire: Wire | None) -> None:
        for shape in self._wire_shapes:
            self.space.remove(shape)
        self._wire_shapes = []
        self.wire = wire
        if wire is None:
            return
        wire.check_fits(self.rig)
        l2 = self.rig.arm.link_lengths[1]
        pts = wire.points + np.array([0.0, l2])
        r = self.rig.tool.wire_diameter / 2
        for a, b in itertools.pairwise(pts):
            seg = pymunk.Segment(self.bodies[1], tuple(a), tuple(b), r)
            seg.friction, seg.elasticity = 1.0, 0.0
            seg.collision_type = _LINK2
            self._wire_shapes.append(seg)
        self.space.add(*self._wire_shapes)

    def move(self, theta_end: NDArray, on_frame: FrameCallback | None = None) -> None:
        """Constant joint velocity θ → θ_end in `frames_per_move` frames of exact poses."""
        cfg = self.rig.sim
        start = self.theta.copy()
        delta = np.asarray(theta_end, dtype=float) - start
        duration = float(np.max(np.abs(delta))) / self.rig.arm.joint_speed
        if duration <= 0:
            return
        n_frames = cfg.frames_per_move
        frame_dt = duration / n_frames
        # Small enough that no point of the arm or wire travels more than max_step_travel per
        # step: fast sweeps of long tools would otherwise tunnel through the object.
        dt_max = min(
            cfg.dt, cfg.max_step_travel / max(self._max_point_speed(delta / duration), 1e-9)
        )
        substeps = max(1, math.ceil(frame_dt / dt_max))
        dt = frame_dt / substeps
        total = n_frames * substeps
        ks = np.arange(total + 1)
        thetas = start + delta * (ks / total)[:, None]
        # Constant joint velocity: both bodies spin at constant rates and body 1 rotates about
        # the fixed base, so per step only body 2's linear velocity (its elbow's chord) changes.
        elbow = joint_positions(self.rig, thetas)[:, 1, :]
        velocity = (np.diff(elbow, axis=0) / dt).tolist()
        omega = (float(delta[0] / duration), float((delta[0] + delta[1]) / duration))
        link1, link2 = self.bodies
        step = self.space.step

        def spin() -> None:
            link1.angular_velocity, link2.angular_velocity = omega

        spin()
        for k in range(total):
            link2.velocity = velocity[k]
            step(dt)
            if (k + 1) % substeps == 0:
                self._set_pose(thetas[k + 1])
                self._check_object()
                if on_frame is not None:
                    on_frame(thetas[k + 1].copy())
                spin()
        self._set_pose(np.asarray(theta_end, dtype=float))
        self.settle()

    def _max_point_speed(self, omega: NDArray) -> float:
        """Upper bound of the speed of any arm or wire point for joint velocities ω."""
        l1, l2 = self.rig.arm.link_lengths
        reach2 = l2 + (
            float(np.max(np.linalg.norm(self.wire.points, axis=1))) if self.wire else 0.0
        )
        return abs(omega[0]) * (l1 + reach2) + abs(omega[1]) * reach2

    def settle(self) -> None:
        """Let the object come to rest after a move (quasi-static: s_end is taken at rest)."""
        if self.object is None:
            return
        dt = self.rig.sim.dt
        for _ in range(math.ceil(self.rig.sim.settle_time / dt)):
            if self.object.velocity.length < 1e-4 and abs(self.object.angular_velocity) < 1e-3:
                break
            self.space.step(dt)
            self._check_object()

    # -- object ----------------------------------------------------------------------------------
    def remove_object(self) -> None:
        if self._object_parts:
            self.space.remove(*self._object_parts)
        self._object_parts, self.object = [], None
        self._touching = {_LINK1: 0, _LINK2: 0}

    def place_object(self, xy: ArrayLike, mu_scale: float = 1.0) -> list[str]:
        """Rebuild the object at xy; reports 'overlap' when the arm or wire is already there."""
        self.remove_object()
        oc = self.rig.object
        events = []
        if clearance(self.rig, self.wire, self.theta, xy) < 0:
            events.append("overlap")
        moment = pymunk.moment_for_circle(oc.mass, 0, oc.radius)
        body = pymunk.Body(oc.mass, moment)
        body.position = (float(xy[0]), float(xy[1]))
        shape = pymunk.Circle(body, oc.radius)
        shape.friction, shape.elasticity = oc.contact_mu * mu_scale, 0.0
        shape.collision_type = _OBJECT
        normal = oc.table_mu * mu_scale * oc.mass * oc.gravity
        pivot = pymunk.PivotJoint(self.space.static_body, body, (0, 0), (0, 0))
        pivot.max_bias, pivot.max_force = 0.0, normal
        gear = pymunk.GearJoint(self.space.static_body, body, 0.0, 1.0)
        gear.max_bias, gear.max_force = 0.0, 2.0 / 3.0 * normal * oc.radius
        self._object_parts = [body, shape, pivot, gear]
        self.space.add(*self._object_parts)
        self.object = body
        self.events.extend(events)
        return events

    def object_position(self) -> NDArray[np.float64] | None:
        if self.object is None:
            return None
        return np.array([self.object.position.x, self.object.position.y])

    def _check_object(self) -> None:
        if self.object is None:
            return
        if self.object.velocity.length > self.rig.sim.pinch_speed:
            self._event("ejected")

    def _event(self, name: str) -> None:
        if name not in self.events:
            self.events.append(name)


class SimArm(Arm):
    def __init__(self, world: SimWorld) -> None:
        self.world = world
        self.rig = world.rig

    def angles(self) -> NDArray[np.float64]:
        return self.world.theta.copy()

    def _move(self, theta_end: NDArray[np.float64], on_frame: FrameCallback | None) -> None:
        self.world.move(theta_end, on_frame)


class SimCamera(Camera):
    """Renders the world top-down like the D435 view: black sheet, dark arm, silver wire, red object."""

    def __init__(self, world: SimWorld, seed: int | None = None) -> None:
        self.world = world
        self.rig = world.rig
        self.camera_from_world = camera_homography(world.rig)
        self._rng = np.random.default_rng(seed)
        cam = world.rig.camera
        self._px_per_m = cam.width / (cam.view_x[1] - cam.view_x[0])
        self._blank = np.empty((cam.height, cam.width, 3), np.uint8)
        self._blank[:] = BACKGROUND_RGB

    def _to_px(self, xy: NDArray) -> NDArray[np.int32]:
        uv = xy @ self.camera_from_world[:2, :2].T + self.camera_from_world[:2, 2]
        return np.round(uv * 16).astype(np.int32)  # 4 bits of sub-pixel precision

    def read(self, window: Window | None = None) -> NDArray[np.uint8]:
        """The frame; with `window` (row0, col0, row1, col1) only that patch of it, same pixels.

        Drawing is in integer 1/16-pixel coordinates, so shifting by the patch origin draws
        exactly the pixels of the full frame. Patches are for the noiseless camera only.
        """
        w, rig = self.world, self.rig
        if window is None:
            frame, off = self._blank.copy(), 0
        else:
            r0, c0, r1, c1 = window
            frame = np.empty((r1 - r0, c1 - c0, 3), np.uint8)
            frame[:] = BACKGROUND_RGB
            off = np.array([c0 * 16, r0 * 16], dtype=np.int32)
        joints = joint_positions(rig, w.theta)
        link_px = max(1, round(2 * rig.arm.link_radius * self._px_per_m))
        cv2.polylines(frame, [self._to_px(joints) - off], False, ARM_RGB, link_px, cv2.LINE_AA, 4)
        if w.wire is not None:
            pts = tool_to_world(rig, w.theta, w.wire.points)
            wire_px = max(1, round(rig.tool.wire_diameter * self._px_per_m))
            cv2.polylines(frame, [self._to_px(pts) - off], False, WIRE_RGB, wire_px, cv2.LINE_AA, 4)
        pos = w.object_position()
        if pos is not None:
            centre = tuple(int(v) for v in self._to_px(pos) - off)
            radius = round(rig.object.radius * self._px_per_m * 16)
            cv2.circle(frame, centre, radius, OBJECT_RGB, -1, cv2.LINE_AA, 4)
        sigma = rig.camera.noise_sigma
        if sigma > 0:
            noise = self._rng.normal(0.0, sigma, frame.shape)
            frame = np.clip(frame + noise, 0, 255).astype(np.uint8)
        return frame


class SimRig(Rig):
    """The default backend: no hardware, same interfaces, deterministic for a seed."""

    def __init__(self, config: RigConfig, seed: int | None = None) -> None:
        self.config = config
        self.world = SimWorld(config)
        self.arm = SimArm(self.world)
        self.camera = SimCamera(self.world, seed)
        self._cache_key: tuple[float, float] | None = None
        self._cache_image: Image | None = None
        self._camera_from_crop: NDArray[np.float64] | None = None  # of the supersampled task crop

    def attach_tool(self, wire: Wire | None) -> None:
        self.world.attach_wire(wire)

    def place_object(self, xy: ArrayLike, mu_scale: float = 1.0) -> list[str]:
        return self.world.place_object(np.asarray(xy, dtype=float), mu_scale)

    def remove_object(self) -> None:
        self.world.remove_object()

    def object_position(self) -> NDArray[np.float64] | None:
        return self.world.object_position()

    def teleport(self, theta: ArrayLike) -> None:
        """Set the arm pose without sweeping through the world (a move with no object present)."""
        theta = np.asarray(theta, dtype=float)
        if not within_limits(self.config, theta):
            raise ValueError(f"teleport outside joint limits: {np.degrees(theta)}")
        self.world._set_pose(theta)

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
        self.world.attach_wire(wire)
        self.arm.world = self.world
        self.camera.world = self.world
        self.camera._rng = np.random.default_rng(seed)
        self._cache_key, self._cache_image = None, None

    def task_image(self) -> Image:
        """As on any rig (render + segment), memoised on the object pose when there is no noise.

        The arm and wire are background in s, so with a noiseless camera the image is a pure
        function of where the object is; a stationary object (most frames) costs nothing.
        """
        if self.config.camera.noise_sigma > 0:
            return super().task_image()
        pos = self.world.object_position()
        key = None if pos is None else (float(pos[0]), float(pos[1]))
        if self._cache_key != key or self._cache_image is None:
            self._cache_image = self.render_task_image()
            self._cache_key = key
        return self._cache_image.copy()

    def render_task_image(self) -> Image:
        """s of the world as it is now, always rendered (no memo); around the object if noiseless."""
        pos = self.world.object_position()
        if self.config.camera.noise_sigma > 0 or pos is None:
            return super().task_image()
        return self._object_window(pos)

    def _object_window(self, pos: NDArray[np.float64]) -> Image:
        """The same task image, segmented only around the object (the only red thing), ~5× faster.

        Bit-identical to the full frame (tests/test_collect.py checks thousands of poses): the
        window keeps 2 output pixels of black around the disc, so closing, opening and the
        block-wise INTER_AREA resize see the same pixels as in the full image.
        """
        region = task_frame(self.config)
        ss = self.config.camera.supersample
        col, row = region.to_pixel(pos)
        pad = self.config.object.radius / min(region.pixel_size) + 2
        size = region.size
        c0, c1 = max(0, math.floor(col - pad)), min(size, math.ceil(col + pad))
        r0, r1 = max(0, math.floor(row - pad)), min(size, math.ceil(row + pad))
        if c1 <= c0 or r1 <= r0:  # entirely outside the task image
            return np.zeros((size, size), np.uint8)
        window = (r0, c0, r1, c1)
        cam = self.camera
        if self._camera_from_crop is None:
            big = region.scaled(ss)
            self._camera_from_crop = np.linalg.inv(crop_transform(cam.camera_from_world, big))
        v0, u0, v1, u1 = crop_footprint(self._camera_from_crop, tuple(v * ss for v in window))
        h, w = self.config.camera.height, self.config.camera.width
        v0, u0, v1, u1 = max(v0, 0), max(u0, 0), min(v1, h), min(u1, w)
        patch = cam.read((v0, u0, v1, u1))
        patch_from_world = (
            np.array([[1.0, 0, -u0], [0, 1.0, -v0], [0, 0, 1.0]]) @ cam.camera_from_world
        )
        return segment(
            patch, patch_from_world, region, "object", self.config.camera, cam.thresholds, window
        )


def render_object_image(rig: RigConfig, xy: ArrayLike) -> Image:
    """The task image s of the object alone at xy, through the simulated camera and segmentation.

    Layout poses become s_current / s_target this way, so they look exactly like collected data.
    """
    sim = SimRig(rig)
    sim.place_object(np.asarray(xy, dtype=float))
    return sim.task_image()
