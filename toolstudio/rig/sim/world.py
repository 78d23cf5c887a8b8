"""The simulated world: a pymunk space with the two arm links, the wire and the object.

Physics choices and their reasons: no gravity (top-down), a tiny collision slop (pymunk's
default is 10 cm in SI units), kinematic links moved by setting velocities so they reach the
interpolated pose at the end of each sub-step, and Coulomb table friction as a pivot + gear joint
with `max_bias = 0`. The object is rebuilt on every placement so cached contacts never leak from
one sample into the next, which keeps runs bit-identical for a seed.

Speed: the per-step work (set link 2's velocity, step) calls chipmunk through pymunk's own cffi
bindings (`_cp`): the same C functions pymunk's setters and `Space.step` call, so the results are
bit-identical, without their Python wrappers, which cost more than the physics itself.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from typing import Any

import numpy as np
import pymunk
from numpy.typing import ArrayLike, NDArray

from toolstudio.collision import clearance
from toolstudio.config import SQUARE_MEAN_LEVER, ObjectConfig, RigConfig
from toolstudio.geometry import joint_positions
from toolstudio.rig.base import FrameCallback, ObjectVariation, through_play
from toolstudio.wire import Wire

try:  # pymunk's cffi bindings of chipmunk (what its property setters and Space.step call)
    from pymunk._chipmunk_cffi import lib as _cp
except ImportError:  # pragma: no cover - another pymunk layout: the public API does the same
    _cp = None

_LINK1, _LINK2, _OBJECT = 1, 2, 3


def _link_of(arbiter: pymunk.Arbiter) -> int:
    """The arm link's collision type in a contact with the object. Chipmunk may list either
    shape first: it lists the object first when a square's contact ends as it is removed (a
    KeyError in the callback, counted on no link, before)."""
    a, b = arbiter.shapes
    return int(b.collision_type if a.collision_type == _OBJECT else a.collision_type)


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
        self.object_radius = rig.object.radius  # of the object as placed (a trial may vary it)
        self.placed: ObjectConfig = rig.object  # the object as placed (its size varied)
        self.backlash = 0.0  # [rad] the play of each joint's gears (`RigErrors.backlash`)
        self._object_parts: list[Any] = []
        self.events: list[str] = []
        self._touching = {_LINK1: 0, _LINK2: 0}
        for kind in (_LINK1, _LINK2):
            self.space.on_collision(
                _OBJECT, kind, begin=self._contact_begin, separate=self._contact_end
            )
        # Direct chipmunk calls: nothing here adds or removes bodies during a step, so what
        # Space.step adds around cpSpaceStep (deferred add/remove, post-step callbacks) is idle.
        self._fast = _cp is not None and hasattr(self.space, "_space")
        self.set_pose(self.theta)

    # Contacts with both arm bodies at once mean the object is squeezed between two infinitely
    # heavy bodies: the solver then ejects it violently, which is no push worth learning from.
    def _contact_begin(self, arbiter: pymunk.Arbiter, space: pymunk.Space, data: dict) -> None:
        self._touching[_link_of(arbiter)] += 1
        if self._touching[_LINK1] and self._touching[_LINK2]:
            self._event("pinched")

    def _contact_end(self, arbiter: pymunk.Arbiter, space: pymunk.Space, data: dict) -> None:
        kind = _link_of(arbiter)
        self._touching[kind] = max(0, self._touching[kind] - 1)

    # -- arm -------------------------------------------------------------------------------------
    def _body_poses(self, theta: NDArray) -> list[tuple[tuple[float, float], float]]:
        # Plain floats: this runs at every frame, where numpy's per-call overhead dominated.
        t1, t2 = float(theta[0]), float(theta[1])
        bx, by = self.rig.arm.base
        l1 = self.rig.arm.link_lengths[0]
        elbow = (bx - l1 * math.sin(t1), by + l1 * math.cos(t1))
        return [((float(bx), float(by)), t1), (elbow, t1 + t2)]

    def set_pose(self, theta: NDArray) -> None:
        """Put the arm at θ at once, sweeping nothing (callers check the limits)."""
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

    def stage(self, theta: NDArray) -> None:
        """Put the arm at θ as the staging move from home (θ = 0) leaves it: exactly there,
        or within the gears' play of it on the side of home."""
        self.set_pose(through_play(np.zeros_like(theta), theta, self.backlash))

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
        theta_end = through_play(start, np.asarray(theta_end, dtype=float), self.backlash)
        delta = theta_end - start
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
            self.set_pose(thetas[k])
            self._check_object()
            if on_frame is not None:
                on_frame(thetas[frame * substeps].copy())
        self.set_pose(np.asarray(theta_end, dtype=float))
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

    def place_object(
        self, xy: ArrayLike, variation: ObjectVariation | None = None, angle: float = 0.0
    ) -> list[str]:
        """Rebuild the object at xy, turned by `angle` (its frictions, mass and size varied by
        `variation`); reports 'overlap' when the arm or wire is already there."""
        self.remove_object()
        v = variation or ObjectVariation()
        nominal = self.rig.object
        mass, radius = nominal.mass * v.mass, nominal.radius * v.diameter
        events = []
        rig = self.rig
        placed = nominal.scaled(v.diameter) if v.diameter != 1.0 else nominal
        if v.diameter != 1.0:  # the overlap test sees the object as it is
            rig = dataclasses.replace(rig, object=placed)
        if clearance(rig, self.wire, self.theta, xy) < 0:
            events.append("overlap")
        body, shape = _object_body(placed, mass, radius)
        x, y = np.asarray(xy, dtype=float)
        body.position = (float(x), float(y))
        if angle:
            body.angle = float(angle)
        shape.friction, shape.elasticity = nominal.contact_mu * v.contact_mu, 0.0
        shape.collision_type = _OBJECT
        normal = nominal.table_mu * v.table_mu * mass * nominal.gravity
        pivot = pymunk.PivotJoint(self.space.static_body, body, (0, 0), (0, 0))
        pivot.max_bias, pivot.max_force = 0.0, normal
        gear = pymunk.GearJoint(self.space.static_body, body, 0.0, 1.0)
        gear.max_bias, gear.max_force = 0.0, _friction_torque(placed, normal, radius)
        self.object_radius, self.placed = radius, placed
        self._object_parts = [body, shape, pivot, gear]
        self.space.add(*self._object_parts)
        self.object = body
        self.events.extend(events)
        return events

    def object_position(self) -> NDArray[np.float64] | None:
        if self.object is None:
            return None
        return np.array([self.object.position.x, self.object.position.y])

    def object_angle(self) -> float:
        """How far the object has turned [rad] (a square's image turns with it)."""
        return 0.0 if self.object is None else float(self.object.angle)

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


def _object_body(
    placed: ObjectConfig, mass: float, radius: float
) -> tuple[pymunk.Body, pymunk.Shape]:
    """The object's body and shape: a disc of `radius`, or a box of the placed square's side."""
    if placed.shape == "square":
        size = (placed.side, placed.side)
        body = pymunk.Body(mass, pymunk.moment_for_box(mass, size))
        return body, pymunk.Poly.create_box(body, size)
    body = pymunk.Body(mass, pymunk.moment_for_circle(mass, 0, radius))
    return body, pymunk.Circle(body, radius)


def _friction_torque(placed: ObjectConfig, normal: float, radius: float) -> float:
    """The most torque the table's Coulomb friction (μN = `normal`) resists a turn with: μN
    times the mean distance of the footprint from its centre (⅔ r for a disc)."""
    if placed.shape == "square":
        return SQUARE_MEAN_LEVER * placed.side * normal
    return 2.0 / 3.0 * normal * radius


def _set_velocity(body: pymunk.Body, v: list[float]) -> None:
    body.velocity = (v[0], v[1])


def _set_angular_velocity(body: pymunk.Body, w: float) -> None:
    body.angular_velocity = w
