"""What a recording logs once (static): task images, the table in metres, the run's settings.

Static data is shown at every iteration; logging it once keeps the per-iteration cost to what
changes.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
from numpy.typing import NDArray

from toolstudio.geometry import task_frame
from toolstudio.layout import Layout, layout_to_dict
from toolstudio.optimize.reach import region_outline
from toolstudio.record import blueprint as bp
from toolstudio.record.drawing import (
    BLACK,
    BORDER,
    WHITE,
    task_colours,
    xyz,
)

GHOST_ALPHA = 120  # the target object and the arm at θ_end are drawn translucent
# The loss series' colours (best so far, the batch's best, median, worst), one set per round of
# the closed loop, alternating: a colour that changes breaks the line, so each round is its own.
LOSS_COLOURS = (
    [(0, 0, 0), (46, 160, 67), (29, 120, 220), (230, 57, 70)],
    [(110, 110, 110), (130, 210, 140), (120, 180, 240), (240, 150, 150)],
)


def tile_boxes(origins: NDArray, shape: Sequence[int], labels: Sequence[str]) -> rr.Boxes2D:
    """One labelled box per tile of a mosaic (names of tasks, ranks of candidates)."""
    h, w = shape
    return rr.Boxes2D(
        mins=origins.astype(np.float32),
        sizes=np.tile(np.array([w, h], np.float32), (len(origins), 1)),
        labels=list(labels),
        colors=[(20, 80, 200)],  # the label text is this colour on a light pill: dark reads
        radii=0.3,
    )


def log_annotations(rec: rr.RecordingStream) -> None:
    """The classes of the segmentation images under /optim (the best tool's data)."""
    rec.log(
        "optim",
        rr.AnnotationContext(
            [
                (BLACK, "black", (0, 0, 0)),
                (WHITE, "white", (255, 255, 255)),
                (BORDER, "tile border", (70, 70, 70)),
            ]
        ),
        static=True,
    )


def log_table(rec: rr.RecordingStream, layout: Layout) -> None:
    """The table in metres at z = 0 (x right, y forward from the arm base), as one entity: the
    task image's crop and the reach as strips, the objects, their moves."""
    rig, names = layout.rig, [t.name for t in layout.tasks]
    frame = task_frame(rig)
    (x0, x1), (y0, y1) = frame.x_range, frame.y_range
    outlines = region_outline(rig)  # the region the studio draws (`optimize.reach`)
    strips = [xyz([(x0, y0), (x1, y0), (x1, y1), (x0, y1), (x0, y0)])] + [xyz(o) for o in outlines]
    starts = np.array([t.start for t in layout.tasks])
    targets = np.array([t.target for t in layout.tasks])
    colours = task_colours(len(names))
    r, h = rig.object.radius, rig.object.diameter / 2
    alpha = np.array([255] * len(names) + [GHOST_ALPHA] * len(names), np.uint8)[:, None]
    rec.log(
        bp.TABLE,
        rr.ViewCoordinates.RIGHT_HAND_Z_UP,
        rr.LineStrips3D(
            strips,
            radii=[0.001] + [0.0008] * len(outlines),
            colors=[(160, 160, 160)] + [(120, 120, 200)] * len(outlines),
            labels=["task image crop"] + ["where a tool can touch the object"] * len(outlines),
            show_labels=False,
        ),
        rr.Cylinders3D(
            lengths=np.full(2 * len(names), h),
            radii=np.full(2 * len(names), r),
            centers=xyz(np.concatenate([starts, targets]), h / 2),
            colors=np.concatenate([np.concatenate([colours, colours]), alpha], 1),
            labels=[f"{n} start" for n in names] + [f"{n} target" for n in names],
        ),
        rr.Arrows3D(
            origins=xyz(starts, h), vectors=xyz(targets - starts), radii=0.0015, colors=colours
        ),
        static=True,
    )


def log_settings(
    rec: rr.RecordingStream, layout: Layout, meta: Mapping[str, Any], path: Path
) -> None:
    """The run's settings, layout and rig as documents, and the names and styles of the series."""
    rig, names = layout.rig, [t.name for t in layout.tasks]
    run = {"layout": layout.name, "tasks": ", ".join(names), **meta, "recording": str(path)}
    rec.log(
        f"{bp.CONFIG}/run",
        rr.TextDocument(
            "\n".join(f"- **{k}**: {v}" for k, v in run.items()), media_type="text/markdown"
        ),
        static=True,
    )
    layout_json = json.dumps({k: v for k, v in layout_to_dict(layout).items() if k != "rig"})
    rec.log(
        f"{bp.CONFIG}/layout",
        rr.TextDocument(f"```json\n{layout_json}\n```", media_type="text/markdown"),
        static=True,
    )
    rec.log(
        f"{bp.CONFIG}/rig",
        rr.TextDocument(
            f"```json\n{json.dumps(rig.to_dict(), indent=1)}\n```", media_type="text/markdown"
        ),
        static=True,
    )
    n = rig.arm.n_joints
    rec.log(
        bp.BEST_THETA,
        rr.SeriesLines(
            names=[
                f"{task} θ{j + 1} {end}"
                for task in names
                for end in ("start", "end")
                for j in range(n)
            ]
        ),
        static=True,
    )
    rec.log(
        bp.LOSS,
        rr.SeriesLines(names=list(bp.LOSS_SERIES), widths=[2.5, 1.5, 1.0, 1.0]),
        static=True,
    )
