"""The simulated camera: the world drawn top-down like the D435 view, in integer 1/16 pixels.

Drawing in 1/16-pixel integer coordinates means a patch of the frame, drawn with its origin
shifted, has exactly the pixels of the full frame; the collector and the task images rely on it
to draw only the few pixels around the object.
"""

from __future__ import annotations

import functools

import cv2
import numpy as np
from numpy.typing import NDArray

from toolstudio.geometry import camera_homography, joint_positions
from toolstudio.imaging import Window
from toolstudio.rig.base import Camera, RigErrors
from toolstudio.rig.sim.world import SimWorld

# Colours of the simulated camera (RGB): a black sheet, a dark arm (background for the
# segmentation), a silver wire and a red object, as on the paper's rig.
BACKGROUND_RGB = (12, 12, 14)
ARM_RGB = (45, 55, 95)
WIRE_RGB = (205, 205, 210)
OBJECT_RGB = (205, 35, 30)


def _point(uv: NDArray[np.int32]) -> tuple[int, int]:
    return int(uv[0]), int(uv[1])


@functools.lru_cache(maxsize=4)
def _blank_frame(height: int, width: int) -> NDArray[np.uint8]:
    frame = np.empty((height, width, 3), np.uint8)
    frame[:] = BACKGROUND_RGB
    frame.flags.writeable = False
    return frame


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
        # What the camera really draws with; `camera_from_world` is what the pipeline believes
        # (they differ in a world with a mis-calibrated camera, `set_errors`).
        self._seen_from_world = self.camera_from_world
        self._seen_from_true: NDArray[np.float64] | None = None  # None: the camera is right

    def set_errors(self, errors: RigErrors) -> None:
        """See the table through `errors`' camera offset and rotation (`RigErrors`)."""
        if not errors.camera_is_off:
            self._seen_from_world, self._seen_from_true = self.camera_from_world, None
            return
        ws = self.rig.workspace
        centre = np.array([sum(ws.x_range) / 2, sum(ws.y_range) / 2])
        c, s = np.cos(errors.camera_rotation), np.sin(errors.camera_rotation)
        turn = np.array([[c, -s], [s, c]])
        moved = np.eye(3)
        moved[:2, :2] = turn
        moved[:2, 2] = centre + np.asarray(errors.camera_offset) - turn @ centre
        self._seen_from_true = moved
        self._seen_from_world = self.camera_from_world @ moved

    def seen(self, xy: NDArray[np.float64]) -> NDArray[np.float64]:
        """Where on the table (as the pipeline reads the image) points at `xy` (…, 2) appear."""
        m = self._seen_from_true
        return xy if m is None else xy @ m[:2, :2].T + m[:2, 2]

    def _object_px16(self) -> int:
        """The object's radius in 1/16 px, as placed (a varied trial's object is drawn its size)."""
        return round(self.world.object_radius * self._px_per_m * 16)

    def reseed(self, seed: int | None) -> None:
        """Restart the noise stream (a fresh episode depends on its own seed only)."""
        self._rng = np.random.default_rng(seed)

    def _to_px(self, xy: NDArray) -> NDArray[np.int32]:
        h = self._seen_from_world
        uv = xy @ h[:2, :2].T + h[:2, 2]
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
        corners: NDArray[np.int32] | None = None,
    ) -> None:
        cv2.polylines(frame, [arm], False, ARM_RGB, self._link_px, cv2.LINE_AA, 4)
        if wire is not None:
            cv2.polylines(frame, [wire], False, WIRE_RGB, self._wire_px, cv2.LINE_AA, 4)
        if centre is not None:
            self._draw_object(frame, centre, corners)

    def _draw_object(
        self, frame: NDArray[np.uint8], centre: tuple[int, int], corners: NDArray[np.int32] | None
    ) -> None:
        """The red object: a disc about `centre`, or the square's `corners` (1/16 px)."""
        if corners is None:
            cv2.circle(frame, centre, self._object_px16(), OBJECT_RGB, -1, cv2.LINE_AA, 4)
        else:
            cv2.fillConvexPoly(frame, corners, OBJECT_RGB, cv2.LINE_AA, 4)

    def _corners_px(
        self, positions: NDArray[np.float64], angles: NDArray[np.float64] | None
    ) -> NDArray[np.int32] | None:
        """A square object's corners (N, 4, 2) in 1/16 px at p_j turned by angles_j; None for a
        disc, whose image does not turn."""
        placed = self.world.placed
        if placed.shape != "square":
            return None
        a = np.zeros(len(positions)) if angles is None else np.asarray(angles, dtype=float)
        half = placed.side / 2
        box = np.array([[-half, -half], [half, -half], [half, half], [-half, half]])
        c, s = np.cos(a)[:, None], np.sin(a)[:, None]
        x = positions[:, None, 0] + c * box[None, :, 0] - s * box[None, :, 1]
        y = positions[:, None, 1] + s * box[None, :, 0] + c * box[None, :, 1]
        return self._to_px(np.stack([x, y], axis=-1))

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
        centre = None if pos is None else _point(self._to_px(pos) - off)
        corners = None
        if pos is not None:
            square = self._corners_px(pos[None], np.array([w.object_angle()]))
            corners = None if square is None else square[0] - off
        self._draw(frame, arm[0] - off, None if wire is None else wire[0] - off, centre, corners)
        sigma = self.rig.camera.noise_sigma
        if sigma > 0:
            noise = self._rng.normal(0.0, sigma, frame.shape)
            frame = np.clip(frame + noise, 0, 255).astype(np.uint8)
        return frame

    def read_patches(
        self,
        thetas: NDArray[np.float64],
        positions: NDArray[np.float64],
        rects: list[Window | None],
        angles: NDArray[np.float64] | None = None,
    ) -> list[NDArray[np.uint8] | None]:
        """Patches (v0, u0, v1, u1) [px] of the noiseless frame with the arm at θ_j (N, n) and the
        object at p_j (N, 2) turned by angles_j (N,) (default 0), each with the pixels `read`
        gives in that state (None: no patch).

        What is shared is the geometry of all N poses (one vectorised computation) and the
        culling of arm and wire segments that cannot reach a patch: a thick polyline is drawn
        segment by segment (body, then round cap), so leaving out segments whose end points and
        body lie farther than their thickness from the patch leaves every patch pixel as it is,
        and OpenCV spends as long clipping a far segment as drawing a near one.
        """
        rect = np.zeros((len(positions), 4), np.int64)  # u0, v0, u1, v1 of the patch, 1/16 px
        for j, r in enumerate(rects):
            if r is not None:
                v0, u0, v1, u1 = r
                rect[j] = (u0 * 16, v0 * 16, u1 * 16, v1 * 16)
        # Each frame's patch in its own 1/16-px drawing coordinates, and the polylines shifted there.
        off = rect[:, None, :2].astype(np.int32)
        local = rect[:, 2:] - rect[:, :2]
        arm, wire = self.poses_px(thetas)
        arm_runs = _runs_near(arm - off, local, self._link_px)
        wire_runs = None if wire is None else _runs_near(wire - off, local, self._wire_px)
        centres = (self._to_px(positions) - off[:, 0]).tolist()
        squares = self._corners_px(positions, angles)
        out: list[NDArray[np.uint8] | None] = []
        for j, r in enumerate(rects):
            if r is None:
                out.append(None)
                continue
            v0, u0, v1, u1 = r
            patch = self._blank[v0:v1, u0:u1].copy()
            if arm_runs[j]:
                cv2.polylines(patch, arm_runs[j], False, ARM_RGB, self._link_px, cv2.LINE_AA, 4)
            if wire_runs is not None and wire_runs[j]:
                cv2.polylines(patch, wire_runs[j], False, WIRE_RGB, self._wire_px, cv2.LINE_AA, 4)
            cx, cy = centres[j]
            self._draw_object(patch, (cx, cy), None if squares is None else squares[j] - off[j])
            out.append(patch)
        return out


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
