"""A dataset's samples split by tool, in RAM (`SplitArrays`): the batch interface training uses.

`toolstudio.training.stream.StreamedSplit` offers the same interface (`take`, `batch`, `tools`,
`tool_key`, `changed`, `index`) reading from the file instead; it is the default, and gives the
same batches for the same indices.

Why in RAM and precomputed: at ≈3,000 samples/s a batch of 100 has ≈30 ms of compute; reading
and unpacking it from the file (≈1 ms), blurring 100 targets (≈6 ms) and Algorithm 1 on 100 tools
(≈1.5 ms dense) would eat a fifth of that. The blur is deterministic, so the blurred s'_final is
computed once per distinct image (float16: 8 KB a sample, ≈1.2 GB for 100,000 samples); the
noise is not, so it is drawn fresh per sample from candidates precomputed per tool
(`toolstudio.noise.ToolNoise`). A tool and its mirror image are two noise "keys", one tool id:
the split is by tool id, so a validation tool's mirror never trains.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from numpy.typing import NDArray

from toolstudio.data.shards import AnyDataset
from toolstudio.imaging import blur

CHUNK = 4096  # samples read from the file at a time


class TrainingDataError(ValueError):
    """A dataset that cannot be trained on as it is (too few tools, wrong joints, ...)."""


@dataclass
class SplitArrays:
    """One split (train or validation) of a dataset, in RAM."""

    index: NDArray[np.int64]  # (N,) sample indices in the dataset
    s_initial: NDArray[np.uint8]  # (N, H, W) 0/1
    target: NDArray[np.float16]  # (N, H, W) blur(s_final, C_blur)
    tool_key: NDArray[np.int64]  # (N,) row of `tools`
    u: NDArray[np.float32]  # (N, 2n)
    changed: NDArray[np.bool_]  # (N,)
    tools: NDArray[np.uint8]  # (K, H_t, W_t): t per key (tool id × mirrored)

    def __len__(self) -> int:
        return len(self.index)

    @property
    def nbytes(self) -> int:
        return sum(a.nbytes for a in (self.s_initial, self.target, self.u, self.tools))

    def take(self, idx: NDArray[np.int64]) -> tuple[NDArray[np.uint8], NDArray[np.float16]]:
        """(s_initial, target) of split rows `idx`, as numpy arrays."""
        return self.s_initial[idx], self.target[idx]

    def batch(
        self, idx: NDArray[np.int64], t: NDArray[np.uint8] | None, device: torch.device
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        return as_batch(self, idx, t, device)


def split_by_tool(
    tool_ids: NDArray[np.int64], val_fraction: float, seed: int
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """(train tool ids, validation tool ids): disjoint, ≥ 1 each, drawn with `seed`."""
    tools = np.unique(tool_ids)
    if len(tools) < 2:
        raise TrainingDataError(
            f"the dataset has {len(tools)} tool(s); validation needs tools that never train, so "
            "collect at least 2 (better ≥ 20): `toolstudio collect --tools 48 ...`"
        )
    if not 0.0 < val_fraction < 1.0:
        raise TrainingDataError(f"val_fraction must be in (0, 1), got {val_fraction}")
    n_val = min(max(1, round(val_fraction * len(tools))), len(tools) - 1)
    val = np.sort(np.random.default_rng(seed).choice(tools, n_val, replace=False))
    train = np.setdiff1d(tools, val)
    return train, val


def _blur_unique(s_final: NDArray[np.uint8], c_blur: float) -> NDArray[np.float16]:
    """blur() of each image, computed once per distinct image (sub-moves share end frames)."""
    b = len(s_final)
    packed = np.packbits(s_final.reshape(b, -1).astype(bool), axis=1)
    uniq, first, inverse = np.unique(packed, axis=0, return_index=True, return_inverse=True)
    blurred = np.stack([blur(s_final[i], c_blur) for i in first]) if len(uniq) else s_final * 0.0
    return blurred.astype(np.float16)[inverse.reshape(-1)]


def tool_keys(
    tool_id: NDArray[np.int64], mirrored: NDArray[np.bool_]
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """(key per sample, first sample of each key): keys numbered by first appearance.

    A key is (tool id, mirrored); `ToolNoise` draws per key, so both data paths must number
    them alike for the same noise to reach the same sample.
    """
    code = tool_id.astype(np.int64) * 2 + mirrored.astype(np.int64)
    uniq, first, inverse = np.unique(code, return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")
    rank = np.empty(len(uniq), np.int64)
    rank[order] = np.arange(len(uniq))
    return rank[inverse.reshape(-1)], first[order]


def load_split(
    ds: AnyDataset, indices: NDArray[np.int64], c_blur: float, progress: bool = False
) -> SplitArrays:
    """Read samples `indices` of `ds` into RAM with their blurred targets."""
    indices = np.asarray(indices, dtype=np.int64)
    n, size = len(indices), ds.image_size
    s_initial = np.empty((n, size, size), np.uint8)
    target = np.empty((n, size, size), np.float16)
    u = np.empty((n, 2 * ds.rig.arm.n_joints), np.float32)
    changed = np.empty(n, bool)
    tool_key, first = tool_keys(ds.sample_tool_ids()[indices], ds.sample_mirrored()[indices])
    chunks = range(0, n, CHUNK)
    if progress:
        from tqdm import tqdm

        chunks = tqdm(chunks, desc="reading samples", unit="chunk", leave=False)
    for start in chunks:
        sl = slice(start, min(start + CHUNK, n))
        b = ds.get(indices[sl])
        check_joints(ds, b.u.shape[1])
        s_initial[sl], u[sl], changed[sl] = b.s_initial, b.u, b.changed
        target[sl] = _blur_unique(b.s_final, c_blur)
    size_t = ds.tool_image_size
    tools = ds.get(indices[first]).t if len(first) else np.zeros((0, size_t, size_t), np.uint8)
    return SplitArrays(
        index=indices,
        s_initial=s_initial,
        target=target,
        tool_key=tool_key,
        u=u,
        changed=changed,
        tools=tools,
    )


def check_joints(ds: AnyDataset, n_values: int) -> None:
    want = 2 * ds.rig.arm.n_joints
    if n_values != want:
        raise TrainingDataError(
            f"{ds.path}: samples have {n_values} trajectory values, the rig's "
            f"{ds.rig.arm.n_joints} joints need {want}; the file is inconsistent"
        )


def to_tensors(
    s: NDArray, t: NDArray, u: NDArray, y: NDArray, device: torch.device
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """(s, t, u, y) as float tensors (B, 1, H, W) / (B, 2n) on `device`."""
    nb = device.type == "cuda"
    parts = (
        torch.from_numpy(np.ascontiguousarray(s)).unsqueeze(1),
        torch.from_numpy(np.ascontiguousarray(t)).unsqueeze(1),
        torch.from_numpy(np.ascontiguousarray(u)),
        torch.from_numpy(np.ascontiguousarray(y)).unsqueeze(1),
    )
    s_, t_, u_, y_ = (p.to(device, non_blocking=nb) for p in parts)
    return s_.float(), t_.float(), u_, y_.float()


def as_batch(
    arrays: SplitArrays,
    idx: NDArray[np.int64],
    t: NDArray[np.uint8] | None,
    device: torch.device,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """(s, t, u, y) tensors for samples `idx`; t None means the clean tools (validation)."""
    if t is None:
        t = arrays.tools[arrays.tool_key[idx]]
    return to_tensors(arrays.s_initial[idx], t, arrays.u[idx], arrays.target[idx], device)


@dataclass
class ExtraSamples:
    """Samples from outside the dataset (an experience file's executed moves) for training.

    They join the training split only: a model is still judged on dataset tools it never saw.
    """

    arrays: SplitArrays
    source: dict  # what they are (files, moves), for the checkpoint's metadata


class JoinedSplit:
    """A dataset's training split (streamed or in RAM) followed by extra samples in RAM.

    Rows 0..N-1 are the split's, N.. the extra samples'; the extra tools get keys after the
    split's, so `ToolNoise` draws for them like for any tool. A batch mixing both comes back in
    the order asked for.
    """

    def __init__(self, first, extra: SplitArrays) -> None:
        self.first, self.extra, self.n = first, extra, len(first)
        self.tools = np.concatenate([first.tools, extra.tools])
        self.tool_key = np.concatenate([first.tool_key, extra.tool_key + len(first.tools)])
        self.changed = np.concatenate([first.changed, extra.changed])
        self.index = np.concatenate([first.index, -1 - np.arange(len(extra))])  # < 0: extra

    def __len__(self) -> int:
        return self.n + len(self.extra)

    @property
    def nbytes(self) -> int:
        return self.first.nbytes + self.extra.nbytes

    def _parts(self, idx: NDArray[np.int64]) -> tuple[NDArray[np.bool_], NDArray[np.int64]]:
        lo = np.asarray(idx) < self.n
        order = np.concatenate([np.flatnonzero(lo), np.flatnonzero(~lo)])
        return lo, np.argsort(order, kind="stable")

    def take(self, idx: NDArray[np.int64]) -> tuple[NDArray[np.uint8], NDArray[np.float16]]:
        idx = np.asarray(idx, dtype=np.int64)
        lo, back = self._parts(idx)
        if lo.all() or not lo.any():  # one side only (the file reader wants rows to read)
            return self.first.take(idx) if lo.all() else self.extra.take(idx - self.n)
        a, b = self.first.take(idx[lo]), self.extra.take(idx[~lo] - self.n)
        return np.concatenate([a[0], b[0]])[back], np.concatenate([a[1], b[1]])[back]

    def batch(
        self, idx: NDArray[np.int64], t: NDArray[np.uint8] | None, device: torch.device
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        idx = np.asarray(idx, dtype=np.int64)
        if t is None:
            t = self.tools[self.tool_key[idx]]
        lo, back = self._parts(idx)
        if lo.all() or not lo.any():
            return (
                self.first.batch(idx, t, device)
                if lo.all()
                else self.extra.batch(idx - self.n, t, device)
            )
        a = self.first.batch(idx[lo], t[lo], device)
        b = self.extra.batch(idx[~lo] - self.n, t[~lo], device)
        order = torch.from_numpy(back).to(device)
        joined = tuple(torch.cat([x, y])[order] for x, y in zip(a, b, strict=True))
        return joined[0], joined[1], joined[2], joined[3]


def split_tools(ds: AnyDataset, indices: NDArray[np.int64]) -> NDArray[np.uint8]:
    """The tool images (each key's: tool × mirrored) of the samples `indices` of `ds`."""
    _, first = tool_keys(ds.sample_tool_ids()[indices], ds.sample_mirrored()[indices])
    size_t = ds.tool_image_size
    return ds.get(indices[first]).t if len(first) else np.zeros((0, size_t, size_t), np.uint8)


def without_tools(extra: SplitArrays, tools: NDArray[np.uint8]) -> tuple[SplitArrays, int]:
    """`extra` without the samples whose tool is one of `tools` (the validation tools), and how
    many were dropped: a validation tool never trains, whichever file it comes from."""
    held = {np.packbits(t > 0).tobytes() for t in tools}
    bad_key = np.array([np.packbits(t > 0).tobytes() in held for t in extra.tools], dtype=bool)
    keep = ~bad_key[extra.tool_key] if len(extra.tools) else np.ones(len(extra), bool)
    if keep.all():
        return extra, 0
    rows = np.flatnonzero(keep)
    kept = SplitArrays(
        index=extra.index[rows],
        s_initial=extra.s_initial[rows],
        target=extra.target[rows],
        tool_key=extra.tool_key[rows],
        u=extra.u[rows],
        changed=extra.changed[rows],
        tools=extra.tools,
    )
    return kept, int(len(extra) - len(rows))
