"""The studio's 3-D scene: a top-down table with the arm, the tool, the tasks and the images.

Coordinates are the rig's (metres, x right, y forward from the arm base, z up, the table at
z = 0), so a pose read off the scene is a pose in a layout. The arm is a kinematic tree of scene
frames (`/arm/j1` turns by θ₁, `/arm/j1/j2` by θ₂, the wire hangs under `/arm/j1/j2/tool`), so
animating it means writing two rotations. START and TARGET of every task are transform controls
limited to the workspace; the target is a translucent ghost, orange with a label when no tool
can reach it. Beside the table: the camera frame and the 64×64 task image (right), the batch's
best candidate tools and the best candidate's predicted task image (left).

`TableScene` only draws: it reads the controller and never changes it; what a drag means is
decided by the callbacks `StudioApp` passes in.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import viser
import viser.transforms as vtf
from numpy.typing import NDArray

from toolstudio.geometry import ImageFrame, interpolate, joint_positions, task_frame
from toolstudio.rig.sim import ARM_RGB, OBJECT_RGB, WIRE_RGB, render_object_image
from toolstudio.studio.controller import StudioController
from toolstudio.studio.region import region_outline
from toolstudio.studio.state import Frame

TABLE_RGB = (30, 30, 36)
WORKSPACE_RGB = (120, 120, 130)
REACH_RGB = (80, 190, 120)
PLAN_RGB = {"start": (120, 200, 255), "end": (60, 110, 170)}  # the best plan: θ_start, θ_end
TIP_RGB = (250, 220, 90)  # the plan's path of the tool mount
UNREACHABLE_RGB = (255, 150, 30)
SELECTED_RGB = (90, 160, 255)
Z_LINK = 0.012  # link boxes are this thick, standing on the table
HANDLE_SCALE = 0.11  # START/TARGET arrows [m]: large enough to grab before the camera turns
# Views that stay empty until an optimisation runs say so; then they carry their titles.
EMPTY_HINTS = {
    "candidates": "best candidates of the batch: they appear here during Optimize",
    "prediction": "predicted s of the best: appears during Optimize",
}
VIEW_TITLES = {
    "candidates": "best distinct candidates of the batch",
    "prediction": "predicted s (best)",
}


def label_offset(r: float) -> tuple[float, float, float]:
    """Where a handle's label sits: below-left of the object, clear of the arrows (+x, +y)."""
    return (-2.2 * r, -1.6 * r, 0.0)


def reach_label_position(frame: ImageFrame) -> tuple[float, float, float]:
    """Where the "reachable" label sits: just below the workspace's bottom edge, left of the arm.
    No handle can be there (they stay inside the workspace, their arrows point +x and +y)."""
    (x0, x1), (y0, _y1) = frame.x_range, frame.y_range
    return (x0 + 0.25 * (x1 - x0), y0 - 0.015, 0.002)


PoseCallback = Callable[[str, str, tuple[float, float]], None]  # (task, "start"|"target", xy)


def rgb_image(img: NDArray, scale: int = 1) -> NDArray[np.uint8]:
    """An image for viser as H×W×3 uint8 (it refuses bool arrays and 2-D JPEGs).

    Floats are grey levels in [0, 1] (predictions); integer 2-D images are binary (0/1 masks).
    """
    a = np.asarray(img)
    if a.ndim == 2:
        if a.dtype.kind == "f":
            a = (np.clip(a, 0.0, 1.0) * 255).astype(np.uint8)
        else:
            a = (a > 0).astype(np.uint8) * 255
        a = np.repeat(a[..., None], 3, axis=-1)
    if scale > 1:
        a = np.repeat(np.repeat(a, scale, axis=0), scale, axis=1)
    return np.ascontiguousarray(a, dtype=np.uint8)


def tiles(images: NDArray, cols: int) -> NDArray:
    """(k, H, W) → one mosaic with 1-px grey borders (the Rerun recording's `tile_images`)."""
    from toolstudio.record.drawing import tile_images

    mosaic, _ = tile_images(np.asarray(images, dtype=np.float32), cols=cols, fill=0.35)
    return mosaic


def _segments(polyline: NDArray, z: float) -> NDArray[np.float32]:
    p = np.asarray(polyline, dtype=np.float32)
    p3 = np.concatenate([p, np.full((len(p), 1), z, np.float32)], axis=1)
    return np.stack([p3[:-1], p3[1:]], axis=1)


# viser draws an image in its node's x-y plane upside down (camera convention, y down): turning
# the node half a turn about x shows it from above with its first row at the far (+y) edge.
FACE_UP = (0.0, 1.0, 0.0, 0.0)


def _rot_z(angle: float) -> NDArray[np.float64]:
    return np.asarray(vtf.SO3.from_z_radians(float(angle)).wxyz, dtype=np.float64)


@dataclass
class _TaskNodes:
    start: viser.TransformControlsHandle
    target: viser.TransformControlsHandle
    start_disc: viser.CylinderHandle
    ghost: viser.CylinderHandle
    arrow: viser.LineSegmentsHandle
    start_label: viser.LabelHandle
    target_label: viser.LabelHandle
    pose: dict[str, tuple[float, float]] = field(default_factory=dict)


class TableScene:
    """Builds the scene once (`setup`) and redraws parts of it on demand (`update_*`)."""

    def __init__(
        self, server: viser.ViserServer, controller: StudioController, on_pose: PoseCallback
    ):
        self.server = server
        self.c = controller
        self.rig = controller.config
        self.on_pose = on_pose
        self._tasks: dict[str, _TaskNodes] = {}
        self.view_labels: dict[str, viser.LabelHandle] = {}
        self._wire_key: object = None
        self._target_key: tuple[float, float] | None = None

    # -- building --------------------------------------------------------------------------------
    def setup(self) -> None:
        s, rig = self.server.scene, self.rig
        self.server.initial_camera.position = (0.0, 0.26, 0.98)
        self.server.initial_camera.look_at = (0.0, 0.26, 0.0)
        self.server.initial_camera.up = (0.0, 1.0, 0.0)
        s.set_up_direction("+z")
        cam = rig.camera
        (vx0, vx1), (vy0, vy1) = cam.view_x, cam.view_y
        s.add_box(
            "/table",
            color=TABLE_RGB,
            dimensions=(vx1 - vx0, vy1 - vy0, 0.004),
            position=((vx0 + vx1) / 2, (vy0 + vy1) / 2, -0.002),
            receive_shadow=False,
            cast_shadow=False,
        )
        frame = task_frame(rig)
        (x0, x1), (y0, y1) = frame.x_range, frame.y_range
        rect = np.array([(x0, y0), (x1, y0), (x1, y1), (x0, y1), (x0, y0)])
        s.add_line_segments("/workspace", _segments(rect, 0.0005), WORKSPACE_RGB, thickness=0.002)
        outline = [_segments(o, 0.0008) for o in region_outline(rig)]
        if outline:
            s.add_line_segments("/reach", np.concatenate(outline), REACH_RGB, thickness=0.003)
            s.add_label(
                "/reach-label",
                "reachable",
                position=reach_label_position(frame),
                font_screen_scale=0.8,
            )
        self._build_arm()
        oc = rig.object
        self.object = s.add_cylinder(
            "/object",
            radius=oc.radius,
            height=oc.diameter / 2,
            color=OBJECT_RGB,
            position=(0, 0, oc.diameter / 4),
        )
        self._build_views()
        self._build_plan()
        self.update_tasks()
        self.update_arm()
        self.update_camera()

    def _build_arm(self) -> None:
        s, arm = self.server.scene, self.rig.arm
        l1, l2 = arm.link_lengths
        w = 2 * arm.link_radius
        s.add_cylinder(
            "/arm/base",
            radius=arm.link_radius * 1.6,
            height=Z_LINK * 1.5,
            color=(70, 70, 80),
            position=(*arm.base, Z_LINK * 0.75),
        )
        self.j1 = s.add_frame("/arm/j1", show_axes=False, position=(*arm.base, 0.0))
        s.add_box(
            "/arm/j1/link",
            color=ARM_RGB,
            dimensions=(w, l1, Z_LINK),
            position=(0.0, l1 / 2, Z_LINK / 2),
        )
        self.j2 = s.add_frame("/arm/j1/j2", show_axes=False, position=(0.0, l1, 0.0))
        s.add_cylinder(
            "/arm/j1/j2/joint",
            radius=arm.link_radius * 1.2,
            height=Z_LINK * 1.3,
            color=(90, 100, 140),
            position=(0.0, 0.0, Z_LINK * 0.65),
        )
        s.add_box(
            "/arm/j1/j2/link",
            color=ARM_RGB,
            dimensions=(w, l2, Z_LINK),
            position=(0.0, l2 / 2, Z_LINK / 2),
        )
        self.tool = s.add_frame("/arm/j1/j2/tool", show_axes=False, position=(0.0, l2, 0.0))
        self.wire: viser.LineSegmentsHandle | None = None

    def _view(
        self,
        name: str,
        image: NDArray,
        w: float,
        h: float,
        xy: tuple[float, float],
        label: str,
        *,
        fmt: Literal["auto", "png", "jpeg"] = "png",
        visible: bool = True,
    ) -> viser.ImageHandle:
        """An image lying on the table plane beside it, seen from above, with a label on top."""
        s = self.server.scene
        handle = s.add_image(
            f"/views/{name}",
            image,
            w,
            h,
            format=fmt,
            position=(*xy, 0.0),
            wxyz=FACE_UP,
            cast_shadow=False,
            receive_shadow=False,
            visible=visible,
        )
        self.view_labels[name] = s.add_label(
            f"/views/{name}-label",
            label,
            position=(xy[0] - w / 2, xy[1] + h / 2 + 0.025, 0.0),
            font_screen_scale=0.8,
            visible=True,
        )
        return handle

    def _build_views(self) -> None:
        cam = self.rig.camera
        size = self.rig.workspace.image_size
        blank = np.zeros((size, size, 3), np.uint8)
        w = 0.36
        h = w * cam.height / cam.width
        self.camera_image = self._view(
            "camera",
            np.zeros((cam.height // 2, cam.width // 2, 3), np.uint8),
            w,
            h,
            (0.62, 0.42),
            "camera frame",
            fmt="jpeg",
        )
        self.task_img = self._view("task", blank, 0.17, 0.17, (0.53, 0.12), "task image s")
        self.target_img = self._view("target", blank, 0.17, 0.17, (0.72, 0.12), "target s")
        self.candidates = self._view(
            "candidates", blank, 0.36, 0.18, (-0.62, 0.42), EMPTY_HINTS["candidates"]
        )
        self.prediction = self._view(
            "prediction", blank, 0.17, 0.17, (-0.62, 0.12), EMPTY_HINTS["prediction"]
        )

    def _build_plan(self) -> None:
        """The best candidate's plan on the table: arm and tool at θ_start / θ_end, tip path."""
        s = self.server.scene
        empty = np.zeros((1, 2, 3), np.float32)
        self.plan_arm = {
            key: s.add_line_segments(
                f"/plan/arm_{key}", empty, PLAN_RGB[key], thickness=0.006, visible=False
            )
            for key in ("start", "end")
        }
        self.plan_tool = {
            key: s.add_point_cloud(
                f"/plan/tool_{key}",
                np.zeros((1, 3), np.float32),
                PLAN_RGB[key],
                point_size=0.005,
                point_shape="circle",
                visible=False,
            )
            for key in ("start", "end")
        }
        self.plan_path = s.add_line_segments(
            "/plan/tip_path", empty, TIP_RGB, thickness=0.002, visible=False
        )

    # -- tasks -------------------------------------------------------------------------------------
    def _add_task(self, name: str) -> _TaskNodes:
        s, oc = self.server.scene, self.rig.object
        limits = self.c.workspace_limits()
        lim3 = (limits[0], limits[1], (0.0, 0.0))
        base = f"/tasks/{name}"
        start = s.add_transform_controls(
            f"{base}/start",
            scale=HANDLE_SCALE,
            active_axes=(True, True, False),
            disable_rotations=True,
            disable_sliders=False,
            translation_limits=lim3,
            depth_test=False,
        )
        disc = s.add_cylinder(
            f"{base}/start/disc",
            radius=oc.radius,
            height=0.002,
            color=OBJECT_RGB,
            opacity=0.45,
            position=(0, 0, 0.001),
        )
        start_label = s.add_label(
            f"{base}/start/label",
            f"START {name}",
            position=label_offset(oc.radius),
            font_screen_scale=0.8,
        )
        target = s.add_transform_controls(
            f"{base}/target",
            scale=HANDLE_SCALE,
            active_axes=(True, True, False),
            disable_rotations=True,
            translation_limits=lim3,
            depth_test=False,
        )
        ghost = s.add_cylinder(
            f"{base}/target/ghost",
            radius=oc.radius,
            height=oc.diameter / 2,
            color=OBJECT_RGB,
            opacity=0.3,
            position=(0, 0, oc.diameter / 4),
        )
        target_label = s.add_label(
            f"{base}/target/label",
            f"TARGET {name}",
            position=label_offset(oc.radius),
            font_screen_scale=0.8,
        )
        arrow = s.add_line_segments(
            f"{base}/arrow", np.zeros((1, 2, 3), np.float32), (230, 230, 230), thickness=0.002
        )
        nodes = _TaskNodes(start, target, disc, ghost, arrow, start_label, target_label)
        for key, handle in (("start", start), ("target", target)):
            self._on_drag(name, key, handle)
        return nodes

    def _on_drag(self, name: str, key: str, handle: viser.TransformControlsHandle) -> None:
        @handle.on_update
        def _(event: viser.TransformControlsEvent) -> None:
            if event.phase == "end":
                x, y, _z = event.target.position
                self.on_pose(name, key, (float(x), float(y)))

    def update_tasks(self) -> None:
        """Handles for every task at the controller's poses; unreachable targets flagged."""
        layout, selected = self.c.layout, self.c.selected_task.name
        names = [t.name for t in layout.tasks]
        for gone in [n for n in self._tasks if n not in names]:
            self.server.scene.remove_by_name(f"/tasks/{gone}")
            del self._tasks[gone]
        unreachable = self.c.unreachable_tasks()
        for t in layout.tasks:
            nodes = self._tasks.get(t.name) or self._tasks.setdefault(
                t.name, self._add_task(t.name)
            )
            self.place_handle(t.name, "start", t.start)
            self.place_handle(t.name, "target", t.target)
            nodes.arrow.points = np.array([[[*t.start, 0.03], [*t.target, 0.03]]], np.float32)
            bad = t.name in unreachable
            nodes.ghost.color = UNREACHABLE_RGB if bad else OBJECT_RGB
            nodes.target_label.text = f"TARGET {t.name}" + (" — out of reach" if bad else "")
            colour = (
                UNREACHABLE_RGB if bad else SELECTED_RGB if t.name == selected else (200, 200, 200)
            )
            nodes.arrow.colors = np.tile(np.array(colour, np.uint8), (1, 2, 1))
            nodes.start_disc.visible = t.name != selected  # the selected task's object stands there

    def place_handle(self, task: str, key: str, xy: tuple[float, float]) -> None:
        """Put a handle where the controller has the pose (also after a refused drag)."""
        nodes = self._tasks.get(task)
        if nodes is None:
            return
        handle = nodes.start if key == "start" else nodes.target
        handle.position = (float(xy[0]), float(xy[1]), 0.0)
        nodes.pose[key] = (float(xy[0]), float(xy[1]))

    # -- arm, tool, object -----------------------------------------------------------------------
    def update_arm(self, theta: NDArray | None = None, object_xy: NDArray | None = None) -> None:
        theta = self.c.arm_angles() if theta is None else theta
        self.j1.wxyz = _rot_z(theta[0])
        self.j2.wxyz = _rot_z(theta[1])
        xy = self.c.object_position() if object_xy is None else object_xy
        self.object.visible = xy is not None
        if xy is not None:
            self.object.position = (float(xy[0]), float(xy[1]), self.rig.object.diameter / 4)
        wire = self.c.current_wire
        if wire is not self._wire_key:
            self._wire_key = wire
            if self.wire is not None:
                self.wire.remove()
                self.wire = None
            if wire is not None:
                self.wire = self.server.scene.add_line_segments(
                    "/arm/j1/j2/tool/wire",
                    _segments(wire.points, Z_LINK * 0.6),
                    WIRE_RGB,
                    thickness=max(self.rig.tool.wire_diameter, 0.004),
                )

    def update_camera(self, frame: Frame | None = None) -> None:
        """The camera frame and the task image (live, or of one frame of an animation)."""
        rgb = self.c.camera_frame()
        self.camera_image.image = rgb[::2, ::2]
        self.task_img.image = rgb_image(
            self.c.task_image() if frame is None else frame.task_image, 4
        )
        target = self.c.selected_task.target
        if self._target_key != target:
            self._target_key = target
            self.target_img.image = rgb_image(render_object_image(self.rig, target), 4)

    def update_progress(self) -> None:
        """Candidate tools of the batch and the best candidate's predicted task image."""
        p = self.c.progress
        if p.candidates is None or p.best_prediction is None:
            return
        from toolstudio.record.drawing import grid_columns

        for name, title in VIEW_TITLES.items():
            self.view_labels[name].text = title
        k = len(p.candidates)
        self.candidates.image = rgb_image(tiles(p.candidates, grid_columns(k)), 3)
        rows = -(-k // grid_columns(k))
        self.candidates.render_height = 0.36 * rows / grid_columns(k)
        self.candidates.visible = True
        try:
            k_task = p.task_names.index(self.c.selected_task.name)
        except ValueError:
            k_task = 0
        k_task = min(k_task, len(p.best_prediction) - 1)
        self.prediction.image = rgb_image(
            np.asarray(p.best_prediction[k_task], dtype=np.float32), 4
        )
        self.prediction.visible = True
        if p.best_u is not None and p.best_tool is not None:
            self._draw_plan(p.best_tool, np.asarray(p.best_u)[k_task])

    def _draw_plan(self, tool: NDArray, u: NDArray) -> None:
        from toolstudio.record.drawing import tool_points_on_table

        rig = self.rig
        n = rig.arm.n_joints
        for key, theta in (("start", u[:n]), ("end", u[n:])):
            joints = joint_positions(rig, theta)
            self.plan_arm[key].points = _segments(joints, 0.02)
            self.plan_arm[key].visible = True
            pts = tool_points_on_table(rig, tool, theta)
            if len(pts):
                self.plan_tool[key].points = np.concatenate(
                    [pts, np.full((len(pts), 1), 0.02)], axis=1
                ).astype(np.float32)
                self.plan_tool[key].visible = True
        tips = joint_positions(rig, interpolate(u[:n], u[n:], 24))[:, -1, :]
        self.plan_path.points = _segments(tips, 0.02)
        self.plan_path.visible = True

    def hide_plan(self) -> None:
        for h in (*self.plan_arm.values(), *self.plan_tool.values(), self.plan_path):
            h.visible = False

    def play(
        self,
        frames: tuple[Frame, ...],
        fps: float = 25.0,
        sleep: Callable[[float], None] | None = None,
    ) -> None:
        """Animate an executed move: arm, object and task image frame by frame."""
        import time

        sleep = sleep or time.sleep
        for f in frames:
            with self.server.atomic():
                self.update_arm(f.theta, f.object_xy)
                self.task_img.image = rgb_image(f.task_image, 4)
            self.server.flush()
            sleep(1.0 / fps)
