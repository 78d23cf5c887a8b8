"""Calibrate the real camera: the table homography (workspace crop) and the colour thresholds.

Three ways to give the camera's view of the table, all needing ≥ 4 table points (metres, arm-base
frame: x right, y forward) and where they are in the image:

  --points x,y:u,v ...   you give the pixel (u, v) of each marked table point (x, y), e.g. read
                         off a saved frame in an image viewer (u right, v down, from 0); quote
                         the list when it starts with a minus: --points "-0.2,0.45:160,96 ..."
  --markers              red markers (stickers, discs) lie at the marker positions all at once;
                         they are found and matched in one frame
  --place                one red object is placed at each marker position in turn; press Enter
                         after each placement and it is found in the next frames

Marker positions default to the task crop's corners 5 cm inside; --marker-positions changes them.
For the wire threshold, attach a tool and leave the arm at θ = 0 (straight along +y): the wire is
looked for in the tool's rectangle. Writes the calibration (.json or .toml; an older one is kept
as .bak) and a preview PNG of what the segmentation will see. See docs/camera.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # imported where used, so --help stays instant
    import numpy as np

    from toolstudio.config import RigConfig
    from toolstudio.rig.calibration import Calibration
    from toolstudio.rig.realsense import RealSenseCamera


def add_arguments(p: argparse.ArgumentParser) -> None:
    src = p.add_mutually_exclusive_group()
    src.add_argument(
        "--playback", type=Path, metavar="FILE", help="a .db3 recording instead of a camera"
    )
    src.add_argument(
        "--serial", help="the camera's serial number (default: the only one connected)"
    )
    how = p.add_mutually_exclusive_group(required=True)
    how.add_argument("--points", nargs="+", metavar="x,y:u,v", help="table point (m) : pixel, ≥ 4")
    how.add_argument("--markers", action="store_true", help="find red markers in one frame")
    how.add_argument("--place", action="store_true", help="place one red object at each position")
    p.add_argument("--marker-positions", nargs="+", metavar="x,y", help="table positions (m), ≥ 4")
    p.add_argument("--frames", type=int, default=10, help="frames averaged (median) per capture")
    p.add_argument("--out", type=Path, default=Path("recordings/calibration.json"))
    p.add_argument("--preview", type=Path, help="preview PNG (default: <out>_preview.png)")
    p.add_argument("--rig", type=Path, help="rig config TOML (workspace and tool frames)")
    p.add_argument(
        "--keep-thresholds", action="store_true", help="keep the default colour thresholds"
    )
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--fps", type=int, default=30)


def _pair(text: str, what: str) -> tuple[float, float]:
    from toolstudio.cli import UserError

    parts = text.split(",")
    try:
        if len(parts) != 2:
            raise ValueError
        return float(parts[0]), float(parts[1])
    except ValueError:
        raise UserError(f"{what} {text!r} is not two numbers like 0.1,0.4") from None


def parse_points(items: list[str]) -> tuple[list[tuple[float, float]], list[tuple[float, float]]]:
    """`x,y:u,v` items → (table points, pixels)."""
    from toolstudio.cli import UserError

    world, pixel = [], []
    for item in (piece for text in items for piece in text.replace(";", " ").split()):
        if item.count(":") != 1:
            raise UserError(f"--points item {item!r} must look like x,y:u,v (metres:pixels)")
        xy, uv = item.split(":")
        world.append(_pair(xy, "table point"))
        pixel.append(_pair(uv, "pixel"))
    return world, pixel


def run(args: argparse.Namespace) -> int:
    """Check the arguments, measure the table's points through the camera, write and report."""
    from toolstudio.cli import UserError
    from toolstudio.rig.calibration import CalibrationError
    from toolstudio.rig.realsense import CameraError

    if args.frames < 1:
        raise UserError("--frames must be at least 1")
    if args.out.suffix not in (".json", ".toml"):
        raise UserError(f"--out must end in .json or .toml, not {args.out.name}")
    rig = _rig(args)
    world, pixel = _table_points(args, rig)
    camera = _open_camera(args)
    try:
        with camera:
            frame, pixel = _view(args, camera, world, pixel)
            calibration, notes = _calibrate(args, camera, rig, frame, world, pixel)
    except (CameraError, CalibrationError) as exc:
        raise UserError(str(exc)) from exc
    _write(args, rig, frame, calibration, len(world), notes)
    return 0


def _rig(args: argparse.Namespace) -> RigConfig:
    from toolstudio.cli import UserError
    from toolstudio.config import DEFAULT_RIG, ConfigError, RigConfig

    try:
        return RigConfig.load(args.rig) if args.rig else DEFAULT_RIG
    except ConfigError as exc:
        raise UserError(str(exc)) from exc


Points = list[tuple[float, float]]


def _table_points(args: argparse.Namespace, rig: RigConfig) -> tuple[Points, Points | None]:
    """The table points (m) and, with --points, their pixels; ≥ 4 of them, or a UserError."""
    from toolstudio.cli import UserError
    from toolstudio.rig.calibration import default_marker_positions

    if args.points:
        world, pixel = parse_points(args.points)
        if len(world) < 4:
            raise UserError(
                f"--points needs at least 4 table-point:pixel pairs, got {len(world)} "
                "(e.g. the four corners of the workspace)"
            )
        return world, pixel
    if args.marker_positions:
        world = [_pair(t, "marker position") for t in args.marker_positions]
    else:
        world = [(float(x), float(y)) for x, y in default_marker_positions(rig).tolist()]
    if len(world) < 4:
        raise UserError(f"--marker-positions needs at least 4 positions, got {len(world)}")
    return world, None


def _open_camera(args: argparse.Namespace) -> RealSenseCamera:
    from toolstudio.cli import UserError
    from toolstudio.rig.realsense import CameraError, RealSenseCamera, RealSenseConfig

    try:
        config = RealSenseConfig(
            serial=args.serial,
            width=args.width,
            height=args.height,
            fps=args.fps,
            playback_file=args.playback,
        )
        return RealSenseCamera(config)
    except (CameraError, ValueError) as exc:
        raise UserError(str(exc)) from exc


def _capture(camera: RealSenseCamera, frames_wanted: int) -> np.ndarray:
    """The median of `frames_wanted` frames (fewer if a recording ends first)."""
    import numpy as np

    frames: list[np.ndarray] = []
    while len(frames) < frames_wanted:
        frame = camera.next_frame()
        if frame is None:  # the recording has ended: its last frame stays
            break
        frames.append(frame.rgb)
    if not frames:
        frames.append(camera.read())
    return np.median(np.stack(frames), axis=0).round().astype(np.uint8)


def _view(
    args: argparse.Namespace, camera: RealSenseCamera, world: Points, pixel: Points | None
) -> tuple[np.ndarray, Points]:
    """The frame the thresholds are estimated on, and the table points' pixels: given
    (--points), found in one frame (--markers), or one placement at a time (--place)."""
    from toolstudio.rig.calibration import detect_markers, match_markers

    if args.place:
        found, shots = [], []
        for k, (x, y) in enumerate(world):
            print(
                f"[{k + 1}/{len(world)}] place the object at x={x:+.3f} y={y:.3f} m, then press Enter"
            )
            sys.stdout.flush()
            sys.stdin.readline()
            shots.append(_capture(camera, args.frames))
            found.append(tuple(detect_markers(shots[-1], 1)[0]))
        return shots[0], found  # world holds at least 4 points (refused above otherwise)
    frame = _capture(camera, args.frames)
    if args.markers:
        pixel = match_markers(world, detect_markers(frame, len(world))).tolist()
    assert pixel is not None  # neither --place nor --markers: --points gave them
    return frame, pixel


def _calibrate(
    args: argparse.Namespace,
    camera: RealSenseCamera,
    rig: RigConfig,
    frame: np.ndarray,
    world: Points,
    pixel: Points,
) -> tuple[Calibration, list[str]]:
    """The homography from the points; the colour thresholds estimated on `frame` unless
    --keep-thresholds (their defaults stay, with a note, when the frame cannot give them)."""
    from toolstudio.geometry import tool_frame_in_world_at_zero
    from toolstudio.imaging import DEFAULT_THRESHOLDS
    from toolstudio.rig.calibration import (
        Calibration,
        CalibrationError,
        estimate_thresholds,
        region_mask,
    )

    size = (camera.config.width, camera.config.height)
    calibration = Calibration.from_points(world, pixel, size, serial=camera.serial)
    notes: list[str] = []
    if args.keep_thresholds:
        return calibration, notes
    wire_region = region_mask(
        calibration.camera_from_world, tool_frame_in_world_at_zero(rig), calibration.image_size
    )
    try:
        est = estimate_thresholds(frame, wire_region, DEFAULT_THRESHOLDS)
    except CalibrationError as exc:
        return calibration, [f"colour thresholds kept at their defaults: {exc}"]
    notes += [
        f"object pixels {est.object_pixels} (kept {est.object_recall:.0%}), wire "
        f"pixels {est.wire_pixels} (kept {est.wire_recall:.0%}), cross-talk "
        f"{est.cross_talk:.1%}",
        *est.notes,
    ]
    return dataclasses.replace(calibration, thresholds=est.thresholds), notes


def _write(
    args: argparse.Namespace,
    rig: RigConfig,
    frame: np.ndarray,
    calibration: Calibration,
    n_points: int,
    notes: list[str],
) -> None:
    """The calibration (an older one kept as .bak), its preview, and what was found."""
    from toolstudio.rig.calibration import preview_image, save_preview

    if args.out.exists():
        args.out.replace(args.out.with_name(args.out.name + ".bak"))
    calibration.save(args.out)
    preview = args.preview or args.out.with_name(args.out.stem + "_preview.png")
    save_preview(preview, preview_image(frame, calibration, rig))
    residuals = ", ".join(f"{r:.2f}" for r in calibration.residuals_px())
    print(
        f"camera {calibration.serial}: homography from {n_points} points, RMS {calibration.rms_px:.2f} px ({residuals})"
    )
    t = calibration.thresholds
    print(
        f"object hue 0..{t.red_high_1[0]} | {t.red_low_2[0]}..179, S ≥ {t.red_low_1[1]}, "
        f"V ≥ {t.red_low_1[2]}; wire S ≤ {t.wire_max_saturation}, V ≥ {t.wire_min_value}"
    )
    for note in notes:
        print(f"  {note}")
    print(f"wrote {args.out} and {preview}")
