"""LeRobot v3's on-disk layout, checked field by field with pyarrow (not toolstudio's code).

LeRobot's own reader cannot be installed beside toolstudio's pinned torch 2.13 on Python 3.11
(docs/dataset.md, "Exporting"), so the tests check what that reader reads, as lerobot 0.7.1's
`DatasetInfo` and `get_hf_features_from_features` define it: info.json's fields and types, each
feature's column and Arrow type, the episodes file's index columns, tasks and stats.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

# info.json: the fields of lerobot.datasets.utils.DatasetInfo (v3.0) and their JSON types
INFO_FIELDS = {
    "codebase_version": str,
    "fps": (int, float),
    "features": dict,
    "total_episodes": int,
    "total_frames": int,
    "total_tasks": int,
    "chunks_size": int,
    "data_files_size_in_mb": int,
    "video_files_size_in_mb": int,
    "data_path": str,
    "robot_type": str,
    "splits": dict,
}
# the episodes file's columns LeRobot's reader indexes the data with
EPISODE_INDEX_COLUMNS = {
    "episode_index": pa.int64(),
    "length": pa.int64(),
    "data/chunk_index": pa.int64(),
    "data/file_index": pa.int64(),
    "dataset_from_index": pa.int64(),
    "dataset_to_index": pa.int64(),
    "meta/episodes/chunk_index": pa.int64(),
    "meta/episodes/file_index": pa.int64(),
}
IMAGE = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
INDEX_FEATURES = ("timestamp", "frame_index", "episode_index", "index", "task_index")


def arrow_type(feature: dict[str, Any]) -> pa.DataType:
    """The Arrow type LeRobot's `datasets` features give a feature (a shape-(1,) one a scalar,
    a vector of known length a fixed-size list, an image a {bytes, path} struct)."""
    if feature["dtype"] == "image":
        return IMAGE
    scalar = pa.from_numpy_dtype(np.dtype(feature["dtype"]))
    shape = list(feature["shape"])
    return scalar if shape == [1] else pa.list_(scalar, shape[0])


@dataclass
class Export:
    """An export as read back: info.json, the data and episodes tables (columns), the tasks."""

    info: dict[str, Any]
    data: dict[str, list]
    episodes: dict[str, list]
    tasks: dict[str, list]
    stats: dict[str, Any]

    def episode(self, e: int) -> slice:
        return slice(self.episodes["dataset_from_index"][e], self.episodes["dataset_to_index"][e])


def read_v3(out: Path) -> Export:
    """Read `out` as LeRobot v3 and check its layout field by field; returns what it holds."""
    info = json.loads((out / "meta/info.json").read_text())
    for key, kind in INFO_FIELDS.items():
        assert isinstance(info[key], kind), (key, info[key])
    assert info["codebase_version"] == "v3.0" and info["fps"] > 0
    table = pq.read_table(out / info["data_path"].format(chunk_index=0, file_index=0))
    for name, feature in info["features"].items():  # every feature a column of its type
        assert table.schema.field(name).type == arrow_type(feature), name
        assert len(feature["shape"]) == 1 or feature["dtype"] == "image", name
    assert set(INDEX_FEATURES) | {"next.done"} <= set(info["features"])
    episodes_table = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet")
    for name, kind in EPISODE_INDEX_COLUMNS.items():
        assert episodes_table.schema.field(name).type == kind, name
    assert episodes_table.schema.field("tasks").type == pa.list_(pa.string())
    tasks = pq.read_table(out / "meta/tasks.parquet").to_pydict()
    ex = Export(
        info,
        table.to_pydict(),
        episodes_table.to_pydict(),
        tasks,
        json.loads((out / "meta/stats.json").read_text()),
    )
    _check_indices(ex)
    return ex


def _check_indices(ex: Export) -> None:
    """The counts agree, the episodes tile the data in order, each frame knows its place."""
    info, data, eps = ex.info, ex.data, ex.episodes
    n_frames = len(data["index"])
    assert info["total_frames"] == n_frames == sum(eps["length"])
    assert info["total_episodes"] == len(eps["episode_index"]) == len(set(eps["episode_index"]))
    assert info["splits"] == {"train": f"0:{info['total_episodes']}"}
    assert info["total_tasks"] == len(ex.tasks["task"]) and ex.tasks["task_index"] == list(
        range(len(ex.tasks["task"]))
    )
    assert data["index"] == list(range(n_frames))
    assert eps["dataset_from_index"][0] == 0 and eps["dataset_to_index"][-1] == n_frames
    assert eps["dataset_from_index"][1:] == eps["dataset_to_index"][:-1]
    for e, index in enumerate(eps["episode_index"]):
        rows = ex.episode(e)
        f = eps["length"][e]
        assert rows.stop - rows.start == f and set(data["episode_index"][rows]) == {index}
        assert data["frame_index"][rows] == list(range(f))
        np.testing.assert_allclose(data["timestamp"][rows], np.arange(f) / info["fps"], atol=1e-6)
        assert data["next.done"][rows] == [False] * (f - 1) + [True]
        (task,) = eps["tasks"][e]
        assert set(data["task_index"][rows]) == {ex.tasks["task"].index(task)}
    for key in ("observation.state", "action"):
        values = np.array(data[key], dtype=np.float64)
        assert ex.stats[key]["count"] == [n_frames]
        np.testing.assert_allclose(ex.stats[key]["min"], np.nanmin(values, axis=0), atol=1e-6)
        np.testing.assert_allclose(ex.stats[key]["max"], np.nanmax(values, axis=0), atol=1e-6)
