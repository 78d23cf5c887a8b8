"""preview.png: everything fabrication made, on one page, to check before bending or printing.

Panels: the optimised tool image with the wire over it; the wire's raster against the image
(white = both, red = pixels the wire misses, blue = wire where the image has none) with the
fidelity; the bend plan with numbered bends and the bend table; the printable guide in 3D.
Drawn with matplotlib's object API (no pyplot state), so it is safe from any thread.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from mpl_toolkits.mplot3d.art3d import Poly3DCollection

from toolstudio.config import RigConfig
from toolstudio.fabricate.bend_table import bend_steps
from toolstudio.fabricate.guide_mesh import Guide
from toolstudio.fabricate.report import FabricationReport
from toolstudio.imaging import Image
from toolstudio.wire import rasterize


def write_preview(
    path: str | Path,
    report: FabricationReport,
    image: Image,
    rig: RigConfig,
    guide: Guide | None = None,
    springback: float = 1.0,
) -> Path:
    """The five panels side by side in one PNG at `path` (see the module docstring)."""
    path = Path(path)
    tc = rig.tool
    extent = (
        tc.x_range[0] * 1000,
        tc.x_range[1] * 1000,
        tc.y_range[0] * 1000,
        tc.y_range[1] * 1000,
    )
    fig = Figure(figsize=(19, 4.6), dpi=100)
    grid = fig.add_gridspec(1, 5, width_ratios=[1, 1, 1, 0.8, 1.3])
    axes = [fig.add_subplot(grid[0, k]) for k in range(4)]
    ax3d = fig.add_subplot(grid[0, 4], projection="3d")
    _image_and_wire(axes[0], report, image, extent)
    _fidelity(axes[1], report, image, rig, extent)
    _bend_plan(axes[2], report)
    _bend_table(axes[3], report, springback)
    if guide is not None:
        _guide(ax3d, guide)
    # Fixed margins: tight_layout measured every label of the five panels (the 3D one most),
    # two thirds of the preview's time and most of a cancelled studio run's write.
    fig.subplots_adjust(left=0.035, right=0.995, bottom=0.11, top=0.92, wspace=0.28)
    fig.savefig(path)
    return path


Extent = tuple[float, float, float, float]  # the tool image's x0, x1, y0, y1 [mm]


def _image_and_wire(ax: Axes, report: FabricationReport, image: Image, extent: Extent) -> None:
    """The optimised tool image with the wire and its mount over it."""
    wire_mm = report.plan.fillet() * 1000
    ax.imshow(image, cmap="gray", extent=extent, origin="upper", interpolation="nearest")
    ax.plot(wire_mm[:, 0], wire_mm[:, 1], "-", color="tab:orange", lw=1.5, label="wire")
    ax.plot([0], [0], "o", color="tab:red", ms=5, label="mount")
    ax.set_title("optimized tool image + wire")
    ax.legend(loc="upper right", fontsize=7)


def _fidelity(
    ax: Axes, report: FabricationReport, image: Image, rig: RigConfig, extent: Extent
) -> None:
    """The wire's raster against the image: white both, red missed, blue extra."""
    raster = rasterize(report.wire, rig) > 0
    img = image > 0
    rgb = np.zeros((*img.shape, 3))
    rgb[img & raster] = 1.0
    rgb[img & ~raster] = (0.9, 0.15, 0.1)
    rgb[~img & raster] = (0.2, 0.4, 1.0)
    ax.imshow(rgb, extent=extent, origin="upper", interpolation="nearest")
    verdict = "accepted" if report.accepted else "BEST EFFORT"
    ax.set_title(
        f"shape fidelity {report.fidelity_chamfer:.0f} px ({verdict}, "
        f"< {report.acceptance_chamfer:.0f})"
    )


def _bend_plan(ax: Axes, report: FabricationReport) -> None:
    """The bent wire over its designed corners, each bend numbered with its angle."""
    wire_mm = report.plan.fillet() * 1000
    corners = report.plan.points * 1000
    ax.plot(wire_mm[:, 0], wire_mm[:, 1], "-", color="0.5", lw=3)
    ax.plot(corners[:, 0], corners[:, 1], ":", color="tab:blue", lw=0.8)
    ax.plot([0], [0], "s", color="tab:red", ms=6)
    for b in report.plan.bends():
        c = np.asarray(b.corner) * 1000
        ax.annotate(
            f"{b.index}: {np.degrees(b.angle):+.0f}°",
            (float(c[0]), float(c[1])),
            fontsize=8,
            color="tab:red",
            xytext=(4, 4),
            textcoords="offset points",
        )
    ax.set_aspect("equal")
    ax.set_xlabel("x_t [mm]")
    ax.set_ylabel("y_t [mm]")
    ax.set_title(f"bend plan: {report.length_m * 1000:.0f} mm, {report.bends} bend(s)")


def _bend_table(ax: Axes, report: FabricationReport, springback: float) -> None:
    """The first 24 steps of the bend table as text (the rest are in bend_table.csv)."""
    rows = [
        f"{s.step:>3} feed {s.feed_mm:6.1f} mm "
        + ("" if s.angle_deg is None else f"{s.angle_deg:+6.1f}° → {s.bend_to_deg:+6.1f}°")
        for s in bend_steps(report.plan, springback)
    ]
    ax.axis("off")
    more = [f"... {len(rows) - 24} more in bend_table.csv"] if len(rows) > 24 else []
    ax.text(
        0.0,
        1.0,
        "bend table (from the mount end)\n\n" + "\n".join(rows[:24] + more),
        transform=ax.transAxes,
        fontsize=8,
        va="top",
        family="monospace",
    )


def _guide(ax3d: Any, guide: Guide) -> None:
    """The printable guide, shaded, its height drawn ×3 so the pegs show."""
    m = guide.mesh
    tris = m.vertices[m.faces]
    normals = m.face_normals
    shade = 0.35 + 0.65 * np.clip(normals @ np.array([0.3, -0.4, 0.87]), 0, 1)
    colours = np.stack([shade * 0.55, shade * 0.75, shade * 0.95, np.ones_like(shade)], axis=1)
    ax3d.add_collection3d(Poly3DCollection(tris, facecolors=colours, linewidths=0))
    lo, hi = m.bounds
    ax3d.set_xlim(lo[0], hi[0])
    ax3d.set_ylim(lo[1], hi[1])
    ax3d.set_zlim(0, hi[2])
    ax3d.set_box_aspect((hi[0] - lo[0], hi[1] - lo[1], 3 * hi[2]))  # height shown ×3
    ax3d.view_init(elev=50, azim=-65)
    ax3d.set_title(f"bending guide, {len(guide.pegs)} peg(s) [mm, height ×3]")
