"""What the records of a `.tsd` file hold, and their byte layout.

Every payload is ``u32 meta length | sorted-key JSON meta | raw little-endian arrays``; the JSON
makes a record readable by anyone with `json` and `numpy`, the raw arrays keep it compact. Binary
images are bit-packed row-major (`np.packbits`), 512 bytes for 64×64.

A kept move stores every frame once (θ, object position, task image) and its sample pairs as
frame indices; the 2(1 + C_seq) samples, mirrored halves included, are made when reading. Nothing
in a payload depends on timing or on which worker made it, so the content of a dataset (and its
`content_hash`) is the same for a seed whatever the number of workers.
"""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from toolstudio.data.fileformat import DatasetError
from toolstudio.wire import Wire, WireError

_U32 = struct.Struct("<I")


def pack_images(images: NDArray) -> NDArray[np.uint8]:
    """(N, H, W) 0/1 images → (N, ceil(H·W / 8)) bytes."""
    images = np.asarray(images)
    return np.packbits(images.reshape(len(images), -1) != 0, axis=1)


def unpack_images(packed: NDArray[np.uint8], size: int) -> NDArray[np.uint8]:
    """Inverse of `pack_images` for square size × size images, vectorised over the batch."""
    packed = np.asarray(packed, dtype=np.uint8)
    flat = np.unpackbits(packed, axis=-1, count=size * size)
    return flat.reshape(*packed.shape[:-1], size, size)


def packed_size(size: int) -> int:
    return (size * size + 7) // 8


def _encode(meta: dict[str, Any], *arrays: NDArray) -> bytes:
    blob = json.dumps(meta, sort_keys=True, separators=(",", ":")).encode()
    return b"".join(
        [_U32.pack(len(blob)), blob, *(np.ascontiguousarray(a).tobytes() for a in arrays)]
    )


def _split(payload: bytes | memoryview, what: str) -> tuple[dict[str, Any], int]:
    try:
        (n,) = _U32.unpack_from(payload, 0)
        meta = json.loads(bytes(payload[4 : 4 + n]))
    except (struct.error, UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise DatasetError(f"unreadable {what} record ({exc!r:.80}); the file is corrupt") from None
    if not isinstance(meta, dict):
        raise DatasetError(f"{what} record's meta is not a table; the file is corrupt")
    return meta, 4 + n


MAX_IMAGE_SIZE = 1024  # pixels a side: a record claiming more is corrupt (the paper's is 64)


def _count(meta: dict[str, Any], key: str, what: str, low: int = 1, high: int | None = None) -> int:
    """A whole number of a record's meta inside [low, high], or one DatasetError naming it: a
    missing or negative count would otherwise surface as a KeyError or a numpy shape error."""
    value = meta.get(key)
    if isinstance(value, bool) or not isinstance(value, int):
        raise DatasetError(f"{what} record lacks a whole-number {key!r}; the file is corrupt")
    if value < low or (high is not None and value > high):
        raise DatasetError(
            f"{what} record has {key} = {value}, outside {low}..{high or '∞'}; the file is corrupt"
        )
    return value


class _Reader:
    """Consecutive typed arrays out of a payload, with a clear error if the sizes do not add up."""

    def __init__(self, payload: bytes | memoryview, pos: int, what: str) -> None:
        self.payload, self.pos, self.what = payload, pos, what

    def take(self, dtype: str, shape: tuple[int, ...]) -> NDArray:
        count = int(np.prod(shape))
        nbytes = count * np.dtype(dtype).itemsize
        if self.pos + nbytes > len(self.payload):
            raise DatasetError(f"{self.what} record is shorter than its meta says; file is corrupt")
        out = np.frombuffer(self.payload, dtype=dtype, count=count, offset=self.pos).reshape(shape)
        self.pos += nbytes
        return out


# --- tool (T) ------------------------------------------------------------------------------------
@dataclass
class ToolEntry:
    """(a) + (b): the tool attached and its image t."""

    tool: int
    wire: Wire
    image: NDArray[np.uint8]

    def encode(self) -> bytes:
        meta = {"tool": self.tool, "wire": self.wire.to_json(), "image_size": len(self.image)}
        return _encode(meta, pack_images(self.image[None])[0])

    @classmethod
    def decode(cls, payload: bytes | memoryview) -> ToolEntry:
        meta, pos = _split(payload, "tool")
        size = _count(meta, "image_size", "tool", 1, MAX_IMAGE_SIZE)
        tool = _count(meta, "tool", "tool", 0)
        packed = _Reader(payload, pos, "tool").take("u1", (packed_size(size),))
        try:
            wire = Wire.from_json(meta.get("wire", {}))
        except (WireError, TypeError, ValueError) as exc:
            raise DatasetError(f"tool {tool} record has an unreadable wire ({exc})") from None
        return cls(tool, wire, unpack_images(packed, size))


# --- kept move (M) --------------------------------------------------------------------------------
@dataclass
class MoveEntry:
    """One kept move of (c)–(g) with every frame, and the sample pairs drawn from its frames.

    Pair 0 is (first frame, last frame) = (s_start, s_end); pairs 1..C_seq are the random
    (F_from < F_to) sub-moves. `skipped` counts the attempts of this tool discarded since its
    previous kept move, by reason, so a resumed tool ends with the same statistics.
    """

    tool: int
    kept: int
    attempt: int
    changed: bool
    chamfer: float
    thetas: NDArray[np.float64]  # (F, n_joints)
    object_xy: NDArray[np.float64]  # (F, 2), NaN where the rig does not know
    frames: NDArray[np.uint8]  # (F, S, S) 0/1
    pairs: NDArray[np.int64]  # (P, 2) frame indices, from < to
    pair_chamfer: NDArray[np.float32]  # (P,)
    pair_changed: NDArray[np.bool_]  # (P,) d_chamfer(s_from, s_to) ≥ d_thre
    skipped: dict[str, int] = field(default_factory=dict)

    def meta(self) -> dict[str, Any]:
        f, n = self.thetas.shape
        return {
            "tool": self.tool,
            "kept": self.kept,
            "attempt": self.attempt,
            "changed": bool(self.changed),
            "chamfer": float(self.chamfer),
            "n_frames": int(f),
            "n_joints": int(n),
            "n_pairs": len(self.pairs),
            "image_size": int(self.frames.shape[-1]),
            "skipped": {k: int(v) for k, v in sorted(self.skipped.items()) if v},
        }

    def encode(self) -> bytes:
        return _encode(
            self.meta(),
            self.thetas.astype("<f8"),
            self.object_xy.astype("<f8"),
            self.pairs.astype("<u2"),
            self.pair_chamfer.astype("<f4"),
            self.pair_changed.astype("u1"),
            pack_images(self.frames),
        )

    @classmethod
    def decode(cls, payload: bytes | memoryview) -> MoveEntry:
        idx = MoveIndex.decode(payload)
        packed = idx.reader.take("u1", (idx.n_frames, packed_size(idx.image_size)))
        m = idx.meta
        return cls(
            tool=idx.tool,
            kept=idx.kept,
            attempt=int(m["attempt"]),
            changed=bool(m["changed"]),
            chamfer=float(m["chamfer"]),
            thetas=idx.thetas.copy(),
            object_xy=idx.object_xy.copy(),
            frames=unpack_images(packed, idx.image_size),
            pairs=idx.pairs.astype(np.int64),
            pair_chamfer=idx.pair_chamfer.copy(),
            pair_changed=idx.pair_changed.copy(),
            skipped=dict(m.get("skipped", {})),
        )


@dataclass
class MoveIndex:
    """The small part of a move record the reader keeps in RAM; frames stay in the file."""

    meta: dict[str, Any]
    thetas: NDArray[np.float64]
    object_xy: NDArray[np.float64]
    pairs: NDArray[np.uint16]
    pair_chamfer: NDArray[np.float32]
    pair_changed: NDArray[np.bool_]
    frames_offset: int  # offset of the packed frames inside the payload
    reader: _Reader

    @property
    def tool(self) -> int:
        return int(self.meta["tool"])

    @property
    def kept(self) -> int:
        return int(self.meta["kept"])

    @property
    def n_frames(self) -> int:
        return int(self.meta["n_frames"])

    @property
    def image_size(self) -> int:
        return int(self.meta["image_size"])

    @classmethod
    def decode(cls, payload: bytes | memoryview) -> MoveIndex:
        meta, pos = _split(payload, "move")
        f, n = _count(meta, "n_frames", "move"), _count(meta, "n_joints", "move", 1, 16)
        p = _count(meta, "n_pairs", "move", 0)
        size = _count(meta, "image_size", "move", 1, MAX_IMAGE_SIZE)
        _count(meta, "tool", "move", 0), _count(meta, "kept", "move", 0)
        r = _Reader(payload, pos, "move")
        # copies: views would keep the whole payload (frames included) alive in the index
        thetas = r.take("<f8", (f, n)).astype(np.float64)
        xy = r.take("<f8", (f, 2)).astype(np.float64)
        pairs = r.take("<u2", (p, 2)).astype(np.uint16)
        pair_chamfer = r.take("<f4", (p,)).astype(np.float32)
        pair_changed = r.take("u1", (p,)).astype(bool)
        frames_offset = r.pos
        if r.pos + f * packed_size(size) != len(payload):
            raise DatasetError("move record size does not match its meta; the file is corrupt")
        if p and (pairs.max() >= f or np.any(pairs[:, 0] >= pairs[:, 1])):
            raise DatasetError("move record has frame pairs outside its frames; file is corrupt")
        if not np.isfinite(thetas).all():
            raise DatasetError("move record has joint angles that are NaN or infinite; corrupt")
        return cls(meta, thetas, xy, pairs, pair_chamfer, pair_changed, frames_offset, r)


# --- tool end (E) -------------------------------------------------------------------------------
@dataclass
class ToolEnd:
    """(h) finished for a tool: 'complete' (quotas met) or 'capped' (max attempts reached)."""

    tool: int
    status: str
    attempts: int
    kept_changed: int
    kept_unchanged: int
    discarded: dict[str, int] = field(default_factory=dict)

    def encode(self) -> bytes:
        meta = {
            "tool": self.tool,
            "status": self.status,
            "attempts": self.attempts,
            "kept_changed": self.kept_changed,
            "kept_unchanged": self.kept_unchanged,
            "discarded": {k: int(v) for k, v in sorted(self.discarded.items()) if v},
        }
        return _encode(meta)

    @classmethod
    def decode(cls, payload: bytes | memoryview) -> ToolEnd:
        m, _ = _split(payload, "tool end")
        try:
            return cls(
                int(m["tool"]),
                str(m["status"]),
                int(m["attempts"]),
                int(m["kept_changed"]),
                int(m["kept_unchanged"]),
                dict(m.get("discarded", {})),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise DatasetError(f"tool end record lacks {exc}; the file is corrupt") from exc
