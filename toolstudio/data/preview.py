"""A one-page picture of a dataset: what Tool-Net will and will not know after training on it.

Rows: a few tools t; the frames of one changed move (task image s with the arm and wire drawn
over it); and the coverage — where changed moves start, where their objects went (arrows, the
mirrored half of the data included, since training sees it), and in which direction objects were
pushed relative to the arm base (outwards / sideways / inwards). Radial pushes need hooks and
angled blades; a sparse outward or inward sector means the model has little to say about them.

Object positions are the centroids of s_start and s_end — what the model sees — so the picture
works for any rig, simulated or real.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from toolstudio.data.dataset import Dataset
from toolstudio.geometry import ImageFrame, joint_positions, task_frame, tool_to_world
from toolstudio.imaging import centroid_px


def changed_move_endpoints(ds: Dataset) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(start, end) object centroids [m] of every changed kept move (unmirrored), (M, 2) each."""
    meta = ds.move_meta()
    moves = np.array([i for i, m in enumerate(meta) if m["changed"]], dtype=np.int64)
    if len(moves) == 0:
        return np.zeros((0, 2)), np.zeros((0, 2))
    batch = ds.get(moves * ds.samples_per_move)  # pair 0, unmirrored: (s_start, s_end)
    frame = task_frame(ds.rig)
    starts, ends = [], []
    for a, b in zip(batch.s_initial, batch.s_final, strict=True):
        ca, cb = centroid_px(a), centroid_px(b)
        if ca is None or cb is None:
            continue
        starts.append(frame.to_metres(np.array(ca)))
        ends.append(frame.to_metres(np.array(cb)))
    return np.array(starts).reshape(-1, 2), np.array(ends).reshape(-1, 2)


def push_directions(
    starts: NDArray[np.float64], ends: NDArray[np.float64], base: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Angle [rad] of each push relative to the outward radial direction from the arm base."""
    d = ends - starts
    radial = starts - base
    radial /= np.maximum(np.linalg.norm(radial, axis=1, keepdims=True), 1e-9)
    cross = radial[:, 0] * d[:, 1] - radial[:, 1] * d[:, 0]
    return np.arctan2(cross, np.sum(radial * d, axis=1))


def draw_preview(
    ds: Dataset, png: str | Path, n_tools: int = 6, n_frames: int = 8
) -> dict[str, Any]:
    """Write the picture to `png`; return the coverage figures it shows (for the CLI summary)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rig = ds.rig
    frame = task_frame(rig)
    extent = (*frame.x_range, *frame.y_range)
    starts, ends = changed_move_endpoints(ds)
    base = np.asarray(rig.arm.base, dtype=float)
    both_s = np.concatenate([starts, starts * [-1, 1]])
    both_e = np.concatenate([ends, ends * [-1, 1]])
    angles = push_directions(both_s, both_e, base) if len(both_s) else np.zeros(0)
    shares = _shares(angles)

    fig = plt.figure(figsize=(16, 11), constrained_layout=True)
    grid = fig.add_gridspec(3, max(n_tools, n_frames), height_ratios=[1, 1, 2.4])
    wires = ds.tool_wires()
    images = ds.tool_images()
    for i in range(min(n_tools, ds.n_tools)):
        ax = fig.add_subplot(grid[0, i])
        ax.imshow(images[i], cmap="gray", interpolation="nearest")
        ax.set_title(f"tool {int(ds.tool_indices[i])}: {wires[i].family}", fontsize=9)
        ax.set_xticks([]), ax.set_yticks([])
    m = _example_move(ds)
    if m is not None:
        move = ds.move(m)
        wire = wires[int(ds.move_tool_ids()[m])]
        ks = np.unique(np.linspace(0, len(move.frames) - 1, n_frames).round().astype(int))
        for col, k in enumerate(ks):
            ax = fig.add_subplot(grid[1, col])
            _draw_frame(ax, rig, frame, extent, move.frames[k], move.thetas[k], wire)
            ax.set_title(f"frame {k}/{len(move.frames) - 1}", fontsize=9)
            if col == 0:
                ax.set_ylabel(
                    f"move {m}, tool {move.tool}\nd_chamfer {move.chamfer:.0f} px", fontsize=8
                )
    cov = fig.add_subplot(grid[2, : max(n_tools, n_frames) * 2 // 3])
    _draw_coverage(cov, rig, frame, extent, starts, ends)
    polar = fig.add_subplot(grid[2, max(n_tools, n_frames) * 2 // 3 :], projection="polar")
    _draw_directions(polar, angles, shares)
    fig.suptitle(
        f"{ds.path.name}: {len(ds)} samples, {ds.n_moves} kept moves "
        f"({len(starts)} changed), {ds.n_tools} tools, seed {ds.header.get('seed')}",
        fontsize=12,
    )
    Path(png).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=80)
    plt.close(fig)
    return {"changed_moves": len(starts), **{k: round(v, 3) for k, v in shares.items()}}


def _shares(angles: NDArray[np.float64]) -> dict[str, float]:
    """Share of pushes outwards (|angle| < 45°), inwards (> 135°) and sideways (the rest)."""
    if len(angles) == 0:
        return {"outward": 0.0, "sideways": 0.0, "inward": 0.0}
    a = np.abs(np.degrees(angles))
    return {
        "outward": float(np.mean(a < 45)),
        "sideways": float(np.mean((a >= 45) & (a <= 135))),
        "inward": float(np.mean(a > 135)),
    }


def _example_move(ds: Dataset) -> int | None:
    """The changed move of median d_chamfer: typical, not the most spectacular."""
    meta = ds.move_meta()
    changed = [(m["chamfer"], i) for i, m in enumerate(meta) if m["changed"]]
    if not changed:
        return 0 if meta else None
    changed.sort()
    return changed[len(changed) // 2][1]


def _draw_frame(
    ax: Any, rig: Any, frame: ImageFrame, extent: tuple, s: NDArray, theta: NDArray, wire: Any
) -> None:
    ax.imshow(s, cmap="Reds", vmin=0, vmax=1.3, extent=extent, interpolation="nearest")
    joints = joint_positions(rig, theta)
    ax.plot(joints[:, 0], joints[:, 1], color="#3b4a7a", lw=3)
    pts = tool_to_world(rig, theta, wire.points)
    ax.plot(pts[:, 0], pts[:, 1], color="#777777", lw=1.5)
    ax.set_xlim(frame.x_range), ax.set_ylim(frame.y_range)
    ax.set_xticks([]), ax.set_yticks([])
    ax.set_aspect("equal")


def _draw_coverage(
    ax: Any, rig: Any, frame: ImageFrame, extent: tuple, starts: NDArray, ends: NDArray
) -> None:
    bins = frame.size // 4
    if len(starts):
        both = np.concatenate([starts, starts * [-1, 1]])
        h, _, _ = np.histogram2d(
            both[:, 1], both[:, 0], bins=bins, range=[frame.y_range, frame.x_range]
        )
        ax.imshow(h[::-1], cmap="Greens", extent=extent, alpha=0.8, interpolation="nearest")
        d = ends - starts
        ax.quiver(
            -starts[:, 0],
            starts[:, 1],
            -d[:, 0],
            d[:, 1],
            color="#f4a582",
            angles="xy",
            scale_units="xy",
            scale=1,
            width=0.002,
            alpha=0.6,
            label="mirrored",
        )
        ax.quiver(
            starts[:, 0],
            starts[:, 1],
            d[:, 0],
            d[:, 1],
            color="#b2182b",
            angles="xy",
            scale_units="xy",
            scale=1,
            width=0.002,
            alpha=0.8,
            label="collected",
        )
        ax.legend(loc="upper right", fontsize=8)
    zero = joint_positions(rig, np.zeros(rig.arm.n_joints))
    ax.plot(zero[:, 0], zero[:, 1], color="#3b4a7a", lw=3, alpha=0.5)
    reach = sum(rig.arm.link_lengths)
    phi = np.linspace(-np.pi / 2, np.pi / 2, 100)
    ax.plot(-reach * np.sin(phi), reach * np.cos(phi), "--", color="#3b4a7a", lw=0.8)
    ax.set_xlim(frame.x_range), ax.set_ylim(frame.y_range), ax.set_aspect("equal")
    ax.set_title(
        "changed moves: start density (green, mirrored included) and where objects went "
        "(arrows); dashed: reach of the arm without a tool",
        fontsize=9,
    )
    ax.set_xlabel("x [m]"), ax.set_ylabel("y [m]")


def _draw_directions(ax: Any, angles: NDArray, shares: dict[str, float]) -> None:
    bins = np.linspace(-np.pi, np.pi, 25)
    counts, _ = np.histogram(angles, bins=bins)
    ax.bar(bins[:-1] + np.pi / 24, counts, width=2 * np.pi / 24, color="#b2182b", alpha=0.7)
    ax.set_theta_zero_location("N")
    ax.set_xticks(np.radians([0, 90, 180, 270]))
    ax.set_xticklabels(["outward", "left", "inward", "right"])
    ax.set_title(
        "push direction relative to the arm base\n"
        f"outward {shares['outward']:.0%} · sideways {shares['sideways']:.0%} · "
        f"inward {shares['inward']:.0%}",
        fontsize=9,
    )
