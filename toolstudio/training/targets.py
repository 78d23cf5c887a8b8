"""The blurred targets s'_final = blur(s_final, C_blur) of a dataset, cached on disk beside it.

Why a file: streamed training must not hold ≈ 8 KB per sample in RAM, and computing the blur per
batch (a distance transform per image, ≈ 6 ms for 100) would cost a fifth of a training step.
Many samples share an s_final (the C_seq sub-moves end on frames of the same move, and a mirrored
sample's target is the mirror of its original's), so the cache holds one float16 row per
distinct stored frame used as s_final, built once in one pass over the file (`x.tsd` →
`x.tsd.blur-0.2.tgt`). Rows are read with `os.pread`, not a memory map: page-cache pages do not
count towards the training process's memory, mapped ones would.

The file says which dataset it belongs to (its content hash), the blur and its own version; a
cache that does not match is rebuilt, never used. It is written to a temporary name and renamed,
so an interrupted build or several processes building at once leave either nothing or a whole
file.
"""

from __future__ import annotations

import json
import os
import struct
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from toolstudio.atomic import atomic_path
from toolstudio.data.shards import AnyDataset
from toolstudio.imaging import blur

MAGIC = b"TSDBLUR\n"
VERSION = 1
HEADER_BYTES = 4096  # rows start here (page aligned)
BUILD_CHUNK = 2048  # frames blurred per pass while building


def cache_path(ds: AnyDataset, c_blur: float, cache_dir: str | Path | None = None) -> Path:
    name = f"{ds.path.name}.blur-{c_blur:g}.tgt"
    return Path(cache_dir) / name if cache_dir is not None else ds.path.with_name(name)


class TargetCache:
    """Blurred targets of one dataset per sample, read from the sidecar file in batches."""

    def __init__(self, ds: AnyDataset, path: Path, frames: NDArray[np.int64]) -> None:
        self.ds, self.path, self._frames = ds, path, frames
        self._row = ds.image_size * ds.image_size * 2
        self._fd: int | None = None

    @classmethod
    def open(
        cls,
        ds: AnyDataset,
        c_blur: float,
        content_hash: str,
        cache_dir: str | Path | None = None,
        log: Any = None,
    ) -> TargetCache:
        """The dataset's cache for `c_blur`, built first when missing or stale."""
        path = cache_path(ds, c_blur, cache_dir)
        frames = ds.all_final_frames()
        want = _header(ds, c_blur, content_hash, len(frames))
        if _read_header(path) != want:
            if log is not None:
                log(f"building blurred-target cache {path} ({len(frames)} distinct targets)")
            _build(ds, path, frames, c_blur, want)
        return cls(ds, path, frames)

    def read(self, indices: NDArray[np.int64]) -> NDArray[np.float16]:
        """Targets (B, S, S) of dataset samples `indices`, mirrored where the sample is."""
        frames, mirrored = self.ds.final_frames(indices)
        rows = np.searchsorted(self._frames, frames)
        size = self.ds.image_size
        out = np.empty((len(rows), size, size), np.float16)
        if self._fd is None:
            self._fd = os.open(self.path, os.O_RDONLY)
        for i, r in enumerate(rows.tolist()):
            n = os.preadv(self._fd, [memoryview(out[i]).cast("B")], HEADER_BYTES + r * self._row)
            if n != self._row:
                raise OSError(f"{self.path}: short read at row {r}; delete the file to rebuild it")
        out[mirrored] = out[mirrored][..., ::-1]
        return out

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "_fd": None}

    def __del__(self) -> None:
        self.close()


def _header(ds: AnyDataset, c_blur: float, content_hash: str, n_rows: int) -> dict[str, Any]:
    return {
        "version": VERSION,
        "dataset_content_hash": content_hash,
        "c_blur": float(c_blur),
        "image_size": ds.image_size,
        "rows": int(n_rows),
        "dtype": "float16",
    }


def _read_header(path: Path) -> dict[str, Any] | None:
    try:
        with path.open("rb") as f:
            head = f.read(HEADER_BYTES)
            size = os.fstat(f.fileno()).st_size
    except OSError:
        return None
    if not head.startswith(MAGIC) or len(head) < len(MAGIC) + 4:
        return None
    (n,) = struct.unpack("<I", head[len(MAGIC) : len(MAGIC) + 4])
    try:
        header = json.loads(head[len(MAGIC) + 4 : len(MAGIC) + 4 + n])
        rows, side = int(header["rows"]), int(header["image_size"])
    except (ValueError, KeyError, TypeError):
        return None
    if size != HEADER_BYTES + rows * side * side * 2:
        return None  # an incomplete or foreign file: rebuild
    return header


def _build(
    ds: AnyDataset, path: Path, frames: NDArray[np.int64], c_blur: float, header: dict[str, Any]
) -> None:
    blob = json.dumps(header, sort_keys=True).encode()
    head = MAGIC + struct.pack("<I", len(blob)) + blob
    # Written whole or not at all (a full disk names the cache, not a temporary file); created
    # with the umask like any file, so other ranks and users read it.
    with atomic_path(path) as tmp, tmp.open("wb") as f:
        f.write(head.ljust(HEADER_BYTES, b"\0"))
        for start in range(0, len(frames), BUILD_CHUNK):
            images = ds.frame_images(frames[start : start + BUILD_CHUNK])
            f.write(np.stack([blur(s, c_blur) for s in images]).astype(np.float16).tobytes())
