"""The simulated rig: a pymunk world that looks to the rest of the code like the real arm + camera.

Physics choices and their reasons are in `shared/notes/pymunk.md`: no gravity (top-down), a tiny
collision slop (the default is 10 cm in SI units), kinematic links moved by setting velocities so
they reach the interpolated pose at the end of each sub-step, and Coulomb table friction as a
pivot + gear joint with `max_bias = 0`. The object is rebuilt on every placement so cached
contacts never leak from one sample into the next, which keeps runs bit-identical for a seed.

Speed: the per-step work (set link 2's velocity, step) calls chipmunk through pymunk's own cffi
bindings (`_cp`): the same C functions pymunk's setters and `Space.step` call, so the results are
bit-identical, without their Python wrappers, which cost more than the physics itself.
"""

from __future__ import annotations

import functools
import itertools
import math

import cv2
import numpy as np
import pymunk
from numpy.typing import ArrayLike, NDArray

from toolstudio.collision import clearance
from toolstudio.config import RigConfig
from toolstudio.geometry import (
    ImageFrame,
    camera_homography,
    joint_positions,
    task_frame,
    within_limits,
)
from toolstudio.imaging import Image, Window, crop_footprint, crop_transform, segment
from toolstudio.rig.base import Arm, Camera, FrameCallback, Rig
from toolstudio.wire import Wire

try:  # pymunk's cffi bindings of chipmunk (what its property setters and Space.step call)
    from pymunk._chipmunk_cffi import lib as _cp
except ImportError:  # pragma: no cover - another pymunk layout: the public API does the same
    _cp = None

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
        # Direct chipmunk calls: nothing here adds or removes bodies during a step, so what
        # Space.step adds around cpSpaceStep (deferred add/remove, post-step callbacks) is idle.
        self._fast = _cp is not None and hasattr(self.space, "_space")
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
        if self._fast:
            sp = self.space._space
            for body, (pos, angle) in zip(self.bodies, self._body_poses(theta), strict=True):
                h = body._body
                _cp.cpBodySetPosition(h, pos)
                _cp.cpBodySetAngle(h, angle)
                _cp.cpBodySetVelocity(h, (0.0, 0.0))
                _cp.cpBodySetAngularVelocity(h, 0.0)
                _cp.cpSpaceReindexShapesForBody(sp, h)
        else:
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
        w1, w2 = float(delta[0] / duration), float((delta[0] + delta[1]) / duration)
        link1, link2 = self.bodies
        if self._fast:
            sp, h1, h2 = self.space._space, link1._body, link2._body
            step, set_v, set_w = (
                _cp.cpSpaceStep,
                _cp.cpBodySetVelocity,
                _cp.cpBodySetAngularVelocity,
            )
        else:
            sp, h1, h2 = self.space, link1, link2
            step = pymunk.Space.step
            set_v = _set_velocity
            set_w = _set_angular_velocity
        k = 0
        for frame in range(1, n_frames + 1):
            set_w(h1, w1)
            set_w(h2, w2)
            for _ in range(substeps):
                set_v(h2, velocity[k])
                step(sp, dt)
                k += 1
            self._set_pose(thetas[k])
            self._check_object()
            if on_frame is not None:
                on_frame(thetas[frame * substeps].copy())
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
            if self._object_speed() < 1e-4 and abs(self.object.angular_velocity) < 1e-3:
                break
            if self._fast:
                _cp.cpSpaceStep(self.space._space, dt)
            else:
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

    def _object_speed(self) -> float:
        """|v| of the object, computed as pymunk's `Vec2d.length` does."""
        assert self.object is not None
        v = _cp.cpBodyGetVelocity(self.object._body) if self._fast else self.object.velocity
        return math.sqrt(v.x**2 + v.y**2)

    def _check_object(self) -> None:
        if self.object is None:
            return
        if self._object_speed() > self.rig.sim.pinch_speed:
            self._event("ejected")

    def _event(self, name: str) -> None:
        if name not in self.events:
            self.events.append(name)


@functools.lru_cache(maxsize=4)
def _blank_frame(height: int, width: int) -> NDArray[np.uint8]:
    frame = np.empty((height, width, 3), np.uint8)
    frame[:] = BACKGROUND_RGB
    frame.flags.writeable = False
    return frame


def _set_velocity(body: pymunk.Body, v: list[float]) -> None:
    body.velocity = (v[0], v[1])


def _set_angular_velocity(body: pymunk.Body, w: float) -> None:
    body.angular_velocity = w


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
        rig, cam = world.rig, world.rig.camera
        self._px_per_m = cam.width / (cam.view_x[1] - cam.view_x[0])
        self._blank = _blank_frame(cam.height, cam.width)  # read-only, shared: frames copy it
        self._link_px = max(1, round(2 * rig.arm.link_radius * self._px_per_m))
        self._wire_px = max(1, round(rig.tool.wire_diameter * self._px_per_m))
        self._radius_px16 = round(rig.object.radius * self._px_per_m * 16)

    def _to_px(self, xy: NDArray) -> NDArray[np.int32]:
        uv = xy @ self.camera_from_world[:2, :2].T + self.camera_from_world[:2, 2]
        return np.round(uv * 16).astype(np.int32)  # 4 bits of sub-pixel precision

    def poses_px(
        self, thetas: NDArray[np.float64]
    ) -> tuple[NDArray[np.int32], NDArray[np.int32] | None]:
        """Arm (N, n + 1, 2) and wire (N, K, 2) polylines in 1/16 camera px for poses (N, n).

        One vectorised computation for any number of poses: a live frame (N = 1) and frames
        rendered afterwards in a batch get exactly the same pixels.
        """
        rig, wire = self.rig, self.world.wire
        joints = joint_positions(rig, thetas)
        arm = self._to_px(joints)
        if wire is None:
            return arm, None
        tip, phi = joints[:, -1, :], np.sum(thetas, axis=-1)
        c, s = np.cos(phi), np.sin(phi)
        rot_t = np.stack([np.stack([c, s], axis=-1), np.stack([-s, c], axis=-1)], axis=-2)
        return arm, self._to_px(np.matmul(wire.points, rot_t) + tip[:, None, :])

    def _draw(
        self,
        frame: NDArray[np.uint8],
        arm: NDArray[np.int32],
        wire: NDArray[np.int32] | None,
        centre: tuple[int, int] | None,
    ) -> None:
        cv2.polylines(frame, [arm], False, ARM_RGB, self._link_px, cv2.LINE_AA, 4)
        if wire is not None:
            cv2.polylines(frame, [wire], False, WIRE_RGB, self._wire_px, cv2.LINE_AA, 4)
        if centre is not None:
            cv2.circle(frame, centre, self._radius_px16, OBJECT_RGB, -1, cv2.LINE_AA, 4)

    def read(self, window: Window | None = None) -> NDArray[np.uint8]:
        """The frame; with `window` (row0, col0, row1, col1) only that patch of it, same pixels.

        Drawing is in integer 1/16-pixel coordinates, so shifting by the patch origin draws
        exactly the pixels of the full frame. Patches are for the noiseless camera only.
        """
        w = self.world
        if window is None:
            frame, off = self._blank.copy(), np.zeros(2, np.int32)
        else:
            r0, c0, r1, c1 = window
            frame = self._blank[r0:r1, c0:c1].copy()
            off = np.array([c0 * 16, r0 * 16], dtype=np.int32)
        arm, wire = self.poses_px(w.theta[None])
        pos = w.object_position()
        centre = None if pos is None else tuple(int(v) for v in self._to_px(pos) - off)
        self._draw(frame, arm[0] - off, None if wire is None else wire[0] - off, centre)
        sigma = self.rig.camera.noise_sigma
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
        self._patch_key: tuple | None = None  # what the camera patch of a window depends on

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
        return self.render_task_images(self.world.theta[None], pos[None])[0]

    def render_task_images(self, thetas: ArrayLike, positions: ArrayLike) -> list[Image]:
        """`render_task_image` of the world with the arm at θ_j (N, n) and the object at p_j (N, 2).

        Noiseless camera only. Each image is drawn and segmented on its own, with the pixels
        `render_task_image` gives with the world in that state; what is shared is the geometry
        of all N poses (one vectorised computation), the camera patch of each window, and the
        culling of arm and wire segments that cannot reach the patch: a thick polyline is drawn
        segment by segment (body, then round cap), so leaving out segments whose end points and
        body lie farther than their thickness from the patch leaves every patch pixel as it is,
        and OpenCV spends as long clipping a far segment as drawing a near one.
        """
        if self.config.camera.noise_sigma > 0:
            raise ValueError("batch rendering is for the noiseless camera (noise is per frame)")
        thetas = np.asarray(thetas, dtype=float).reshape(-1, self.config.arm.n_joints)
        positions = np.asarray(positions, dtype=float).reshape(-1, 2)
        n = len(positions)
        region, cam = task_frame(self.config), self.camera
        size = region.size
        pad = self.config.object.radius / min(region.pixel_size) + 2
        windows: list[Window | None] = []
        plans = []
        for col, row in region.to_pixel(positions).tolist():
            c0, c1 = max(0, math.floor(col - pad)), min(size, math.ceil(col + pad))
            r0, r1 = max(0, math.floor(row - pad)), min(size, math.ceil(row + pad))
            if c1 <= c0 or r1 <= r0:  # entirely outside the task image
                windows.append(None)
                plans.append(None)
                continue
            window = (r0, c0, r1, c1)
            windows.append(window)
            plans.append(self._patch_for(window))
        # Each frame's patch in its own 1/16-px drawing coordinates, and the polylines shifted there.
        rect = np.zeros((n, 4), np.int64)  # u0, v0, u1, v1 of the patch, 1/16 px
        for j, plan in enumerate(plans):
            if plan is not None:
                v0, u0, v1, u1 = plan[0]
                rect[j] = (u0 * 16, v0 * 16, u1 * 16, v1 * 16)
        off = rect[:, None, :2].astype(np.int32)
        local = rect[:, 2:] - rect[:, :2]
        arm, wire = cam.poses_px(thetas)
        arm_runs = _runs_near(arm - off, local, cam._link_px)
        wire_runs = None if wire is None else _runs_near(wire - off, local, cam._wire_px)
        centres = (cam._to_px(positions) - off[:, 0]).tolist()
        blank, cfg, thresholds = cam._blank, self.config.camera, cam.thresholds
        out: list[Image] = []
        for j, window in enumerate(windows):
            if window is None:
                out.append(np.zeros((size, size), np.uint8))
                continue
            (v0, u0, v1, u1), patch_from_world = plans[j]
            patch = blank[v0:v1, u0:u1].copy()
            if arm_runs[j]:
                cv2.polylines(patch, arm_runs[j], False, ARM_RGB, cam._link_px, cv2.LINE_AA, 4)
            if wire_runs is not None and wire_runs[j]:
                cv2.polylines(patch, wire_runs[j], False, WIRE_RGB, cam._wire_px, cv2.LINE_AA, 4)
            cx, cy = centres[j]
            cv2.circle(patch, (cx, cy), cam._radius_px16, OBJECT_RGB, -1, cv2.LINE_AA, 4)
            out.append(segment(patch, patch_from_world, region, "object", cfg, thresholds, window))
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
    return np.linalg.inv(crop_transform(cfw, region))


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


def _runs_near(
    pts: NDArray[np.int32], size: NDArray[np.int64], thickness: int
) -> list[list[NDArray[np.int32]]]:
    """Per frame, the runs of consecutive polyline segments that may touch its patch.

    pts (N, K, 2) in each frame's patch coordinates (1/16 px), size (N, 2) the patch's width and
    height in 1/16 px. A segment is kept when its bounding box, grown by the line's thickness
    plus 4 px (half the width, the round cap, antialiasing, and slack), meets the patch; the
    runs keep the original order, and a run that starts after a dropped segment adds a cap
    only at a point that is itself out of reach.
    """
    reach = (thickness + 4) * 16
    a, b = pts[:, :-1, :], pts[:, 1:, :]
    lo, hi = np.minimum(a, b) - reach, np.maximum(a, b) + reach
    near = np.all((hi >= 0) & (lo <= size[:, None, :]), axis=-1)  # (N, K - 1)
    every, some = near.all(axis=1).tolist(), near.any(axis=1).tolist()
    runs: list[list[NDArray[np.int32]]] = [
        [p] if e else [] for p, e in zip(pts, every, strict=True)
    ]
    if any(s and not e for s, e in zip(some, every, strict=True)):
        padded = np.zeros((near.shape[0], near.shape[1] + 2), np.int8)
        padded[:, 1:-1] = near
        edges = np.diff(padded, axis=1)
        starts, ends = np.nonzero(edges == 1), np.nonzero(edges == -1)[1]  # row-major order
        for j, s, e in zip(starts[0].tolist(), starts[1].tolist(), ends.tolist(), strict=True):
            if not every[j]:
                runs[j].append(pts[j, s : e + 1])
    return runs


def render_object_image(rig: RigConfig, xy: ArrayLike) -> Image:
    """The task image s of the object alone at xy, through the simulated camera and segmentation.

    Layout poses become s_current / s_target this way, so they look exactly like collected data.
    """
    sim = SimRig(rig)
    sim.place_object(np.asarray(xy, dtype=float))
    return sim.task_image()
