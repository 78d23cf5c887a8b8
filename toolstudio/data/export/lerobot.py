"""LeRobot v3 export ("codebase_version": "v3.0"), written with pyarrow alone.

`write_source` writes the episodes of any source (`episodes.EpisodeSource`: a training set,
executed trials, an experience file); `write` is the training set's. For a `.tsd`:
one episode per kept move, one frame per stored camera frame: `observation.state` =
(θ_1, θ_2, object x, object y), `action` = the move's θ_end (what the arm was commanded to),
`observation.images.task` the 64×64 task image and `observation.images.tool` the tool image.
Images are PNG bytes inside the parquet (LeRobot's `image` dtype: a struct of `bytes` and
`path`), not videos: binary 64×64 frames compress far better as PNG than through a video codec,
and no encoder is needed. A move's frames are evenly spaced along the move, not in time; `fps`
is the rig's frames per move, so every episode's timestamps run from 0 to 1 s.

All episodes go to one data file and one episodes file (`chunk-000/file-000`): a paper-size
dataset exports to a few MB, far below LeRobot's 100 MB per file.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from numpy.typing import NDArray

from toolstudio.data.dataset import Dataset
from toolstudio.data.export.episodes import Episode, EpisodeSource
from toolstudio.data.export.source import ExportError, iter_moves

CODEBASE_VERSION = "v3.0"
TASK = "push the object with the bent-wire tool along a random joint trajectory"
SCALARS = ("timestamp", "frame_index", "episode_index", "index", "task_index", "next.done")
DATA_FILE = "data/chunk-000/file-000.parquet"
EPISODES_FILE = "meta/episodes/chunk-000/file-000.parquet"
IMAGE_TYPE = pa.struct([("bytes", pa.binary()), ("path", pa.string())])


def png(image: NDArray[np.uint8]) -> bytes:
    """A 0/1 image as an 8-bit grayscale PNG (0 / 255)."""
    ok, buf = cv2.imencode(".png", (image * 255).astype(np.uint8))
    if not ok:
        raise OSError("could not encode a PNG")
    return buf.tobytes()


def _image_feature(size: int) -> dict[str, Any]:
    return {"dtype": "image", "shape": [size, size, 1], "names": ["height", "width", "channels"]}


def _scalar(dtype: str) -> dict[str, Any]:
    return {"dtype": dtype, "shape": [1], "names": None}


def features(src: EpisodeSource) -> dict[str, Any]:
    """info.json's features: state and action always, the two images where the source has them."""
    joints = [f"theta_{i + 1}" for i in range(src.n_joints)]
    out: dict[str, Any] = {
        "observation.state": {
            "dtype": "float32",
            "shape": [src.n_joints + 2],
            "names": [*joints, "object_x", "object_y"],
        },
        "action": {"dtype": "float32", "shape": [src.n_joints], "names": joints},
    }
    if src.image_size is not None and src.tool_image_size is not None:
        out["observation.images.task"] = _image_feature(src.image_size)
        out["observation.images.tool"] = _image_feature(src.tool_image_size)
    scalars = ("float32", "int64", "int64", "int64", "int64", "bool")
    return out | {k: _scalar(d) for k, d in zip(SCALARS, scalars, strict=True)}


def _episode_columns(
    ep: Episode, index: int, first_index: int, task_index: int, fps: float
) -> dict[str, Any]:
    f = ep.n_frames
    cols: dict[str, Any] = {
        "observation.state": list(ep.state()),
        "action": list(np.repeat(ep.action.astype(np.float32)[None], f, axis=0)),
    }
    if ep.frames is not None and ep.tool_image is not None:
        tool_png = png(ep.tool_image)
        cols["observation.images.task"] = [{"bytes": png(fr), "path": None} for fr in ep.frames]
        cols["observation.images.tool"] = [{"bytes": tool_png, "path": None}] * f
    return cols | {
        "timestamp": (np.arange(f) / fps).astype(np.float32),
        "frame_index": np.arange(f, dtype=np.int64),
        "episode_index": np.full(f, index, np.int64),
        "index": np.arange(first_index, first_index + f, dtype=np.int64),
        "task_index": np.full(f, task_index, np.int64),
        "next.done": np.arange(f) == f - 1,
    }


def _schema(n_joints: int, images: bool) -> pa.Schema:
    """The data file's columns as LeRobot's own writer types them (through `datasets`): a
    vector of known length is a fixed-size list, an image a {bytes, path} struct."""
    pictures = [("observation.images.task", IMAGE_TYPE), ("observation.images.tool", IMAGE_TYPE)]
    return pa.schema(
        [
            ("observation.state", pa.list_(pa.float32(), n_joints + 2)),
            ("action", pa.list_(pa.float32(), n_joints)),
            *(pictures if images else []),
            ("timestamp", pa.float32()),
            ("frame_index", pa.int64()),
            ("episode_index", pa.int64()),
            ("index", pa.int64()),
            ("task_index", pa.int64()),
            ("next.done", pa.bool_()),
        ]
    )


def _stats(values: NDArray) -> dict[str, Any]:
    return {
        "min": np.nanmin(values, axis=0).tolist(),
        "max": np.nanmax(values, axis=0).tolist(),
        "mean": np.nanmean(values, axis=0).tolist(),
        "std": np.nanstd(values, axis=0).tolist(),
        "count": [len(values)],
    }


def _episode_row(ep: Episode, index: int, first: int) -> dict[str, Any]:
    """The episodes file's row: LeRobot's columns, then the source's own (`Episode.meta`)."""
    return {
        "episode_index": index,
        "tasks": [ep.task],
        "length": ep.n_frames,
        "data/chunk_index": 0,
        "data/file_index": 0,
        "dataset_from_index": first,
        "dataset_to_index": first + ep.n_frames,
        "meta/episodes/chunk_index": 0,
        "meta/episodes/file_index": 0,
    } | ep.meta


def write_source(src: EpisodeSource, out: Path) -> None:
    """The episodes of `src` as a LeRobot v3 dataset in the (fresh) directory `out`."""
    schema = _schema(src.n_joints, src.has_images)
    (out / DATA_FILE).parent.mkdir(parents=True)
    (out / EPISODES_FILE).parent.mkdir(parents=True)
    rows: list[dict[str, Any]] = []
    tasks: dict[str, int] = {}  # task → task_index, in order of first appearance
    states, actions = [], []
    total = 0
    with pq.ParquetWriter(out / DATA_FILE, schema) as writer:
        for index, ep in enumerate(src.episodes):
            task_index = tasks.setdefault(ep.task, len(tasks))
            cols = _episode_columns(ep, index, total, task_index, src.fps)
            writer.write_table(pa.table(cols, schema=schema))
            states.append(ep.state())
            actions.append(np.asarray(cols["action"]))
            rows.append(_episode_row(ep, index, total))
            total += ep.n_frames
    if not rows:
        raise ExportError("the source holds no episodes; nothing to export")
    episodes = {k: [r[k] for r in rows] for k in rows[0]}
    pq.write_table(pa.table(episodes), out / EPISODES_FILE)
    pq.write_table(
        pa.table({"task_index": list(tasks.values()), "task": list(tasks)}),
        out / "meta/tasks.parquet",
    )
    stats = {
        "observation.state": _stats(np.concatenate(states)),
        "action": _stats(np.concatenate(actions)),
    }
    (out / "meta/stats.json").write_text(json.dumps(stats, indent=2) + "\n")
    info = _info(src, len(rows), total, len(tasks))
    (out / "meta/info.json").write_text(json.dumps(info, indent=2) + "\n")


def _info(src: EpisodeSource, n_episodes: int, n_frames: int, n_tasks: int) -> dict[str, Any]:
    return {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": f"toolstudio-{src.n_joints}dof-planar",
        "total_episodes": n_episodes,
        "total_frames": n_frames,
        "total_tasks": n_tasks,
        "chunks_size": 1000,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 200,
        "fps": src.fps,
        "splits": {"train": f"0:{n_episodes}"},
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": None,
        "features": features(src),
        "toolstudio": src.info | {"images": "png-in-parquet" if src.has_images else "none"},
    }


def dataset_source(ds: Dataset) -> EpisodeSource:
    """A `.tsd`'s kept moves as episodes: action = θ_end, images, the move's tool and outcome."""
    episodes = (
        Episode(
            thetas=mv.thetas,
            object_xy=mv.object_xy,
            action=mv.thetas[-1],
            task=TASK,
            meta={
                "tool_id": mv.tool_id,
                "tool_index": mv.tool_index,
                "kept": mv.kept,
                "changed": mv.changed,
                "chamfer": mv.chamfer,
            },
            frames=mv.frames,
            tool_image=mv.tool_image,
        )
        for mv in iter_moves(ds)
    )
    info = {
        "source": "dataset",
        "content_hash": ds.content_hash(),
        "rig": ds.rig.to_dict(),
        "seed": ds.header.get("seed"),
        "n_tools": ds.n_tools,
    }
    return EpisodeSource(
        n_joints=ds.rig.arm.n_joints,
        fps=float(ds.rig.sim.frames_per_move),
        episodes=episodes,
        info=info,
        image_size=ds.image_size,
        tool_image_size=ds.tool_image_size,
    )


def write(ds: Dataset, out: Path) -> None:
    """The training set `ds` as LeRobot v3 (`export_dataset`'s writer for --format lerobot)."""
    write_source(dataset_source(ds), out)
