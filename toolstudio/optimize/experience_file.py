"""The experience file: every move the optimiser executed, kept beside the model across runs.

Why a file: the closed loop's executions are the most valuable data a rig produces (each one a
push a person resets on the real arm, and exactly where the model was wrong), and in RAM they
were gone at the end of the run. Kept here, a later run starts from the model fine-tuned on
them and `toolstudio train --experience` folds them into a new model, so the studio gets better
as someone works with it.

It holds the executed *moves*, not the samples derived from them, so a later change of C_seq or
of the blur derives the samples anew (`Experience`); one `np.savez_compressed` archive (no
pickles), rewritten through a temporary file and a rename, so a crash leaves the old file or the
new one. A file of another rig, schema or version, or one that does not read back, is refused
with one line naming it and what to do. Its arrays: docs/optimizer.md ("experience file").
"""

from __future__ import annotations

import json
import os
import secrets
import time
import zipfile
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from toolstudio.config import RigConfig
from toolstudio.optimize.experience import Experience
from toolstudio.rig.base import MoveRecord

SCHEMA = "toolstudio-experience"
VERSION = 1
ARRAYS = ("header", "tools", "tool", "start", "thetas", "frames", "positions")


class ExperienceError(ValueError):
    """An experience file that cannot be used: foreign rig, other schema, corrupt."""


@dataclass
class ExecutedMove:
    """One execution as it happened: the tool that made it and every frame of the move."""

    tool: NDArray[np.uint8]  # (H_t, W_t) 0/1
    record: MoveRecord
    task: str = ""  # the task it was executed for ("" where unknown)


@dataclass
class ExperienceFile:
    """The moves of one file (read when opened) and the rig they must come from."""

    path: Path
    rig: RigConfig
    moves: list[ExecutedMove] = field(default_factory=list)
    runs: list[dict[str, Any]] = field(default_factory=list)

    @classmethod
    def open(cls, path: str | Path, rig: RigConfig) -> ExperienceFile:
        """The file at `path` (none yet: an empty one, created by the first append)."""
        path = Path(path)
        if path.is_dir():
            raise ExperienceError(f"experience file {path} is a folder; give a file name inside it")
        if not path.exists():
            return cls(path, rig)
        header, arrays = _read(path)
        _check_header(path, header, rig)
        return cls(path, rig, _moves(path, header, arrays), list(header.get("runs", [])))

    @classmethod
    def read(cls, path: str | Path) -> ExperienceFile:
        """The file at `path` on the rig it was recorded on (an export needs no rig of its own);
        a missing file is refused, not started."""
        path = Path(path)
        if not path.is_file():
            raise ExperienceError(f"no experience file at {path}; give one optimize wrote")
        header, arrays = _read(path)
        _check_schema(path, header)
        try:
            rig = RigConfig.from_dict(header["rig"])
        except (KeyError, ValueError, TypeError) as exc:
            raise _refuse(path, f"names no rig it can be read for ({exc!s:.60})") from None
        runs = header.get("runs")
        return cls(path, rig, _moves(path, header, arrays), runs if isinstance(runs, list) else [])

    def __len__(self) -> int:
        return len(self.moves)

    def experience(self, seed: int = 0) -> Experience:
        """The moves as training samples, derived as the closed loop derives them."""
        exp = Experience(seed=seed)
        for m in self.moves:
            exp.add(m.tool, m.record)
        return exp

    def append(self, moves: Iterable[ExecutedMove], run: dict[str, Any] | None = None) -> int:
        """Add `moves` (one run's, described by `run`) to the file; returns how many were added.

        The file is replaced whole through a temporary file in its folder: a crash leaves the
        old file or the new one. Nothing is written when there is nothing to add.
        """
        new = list(moves)
        if not new:
            return 0
        self.moves += new
        entry = {"moves": len(new), "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
        self.runs.append(entry | (run or {}))
        try:
            _write_atomic(self.path, self._arrays())
        except OSError as exc:
            del self.moves[-len(new) :], self.runs[-1]
            raise ExperienceError(
                f"cannot write experience file {self.path} ({exc.strerror or exc}); the file "
                "is unchanged: free space or choose a writable --experience path"
            ) from exc
        return len(new)

    def _arrays(self) -> dict[str, NDArray]:
        keys: dict[bytes, int] = {}
        tools: list[NDArray[np.uint8]] = []
        tool_of: list[int] = []
        for m in self.moves:
            packed = np.packbits(np.asarray(m.tool) > 0)
            key = packed.tobytes()
            if key not in keys:
                keys[key] = len(tools)
                tools.append(packed)
            tool_of.append(keys[key])
        n, size = self.rig.arm.n_joints, self.rig.workspace.image_size
        # A frame is θ and s together: a record with fewer images than angles keeps the pairs.
        lengths = [min(len(m.record.thetas), len(m.record.images)) for m in self.moves]
        start = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
        frames = [range(count) for count in lengths]
        pairs = list(zip(self.moves, frames, strict=True))
        thetas = [
            np.asarray(m.record.thetas[k], np.float64).reshape(n) for m, f in pairs for k in f
        ]
        images = [np.packbits(np.asarray(m.record.images[k]) > 0) for m, f in pairs for k in f]
        positions = [_xy(m.record, k) for m, f in pairs for k in f]
        header = {
            "schema": SCHEMA,
            "version": VERSION,
            "rig": self.rig.to_dict(),
            "rig_fingerprint": self.rig.fingerprint(),
            "tool_size": self.rig.tool.image_size,
            "image_size": size,
            "runs": self.runs,
            "moves": [{"task": m.task, "events": list(m.record.events)} for m in self.moves],
        }
        n_bytes = (size * size + 7) // 8
        return {
            "header": np.frombuffer(json.dumps(header).encode(), np.uint8),
            "tools": np.stack(tools),
            "tool": np.asarray(tool_of, np.int32),
            "start": start,
            "thetas": np.stack(thetas) if thetas else np.zeros((0, n)),
            "frames": np.stack(images) if images else np.zeros((0, n_bytes), np.uint8),
            "positions": np.stack(positions) if positions else np.zeros((0, 2)),
        }


def load(path: str | Path, rig: RigConfig, seed: int = 0) -> Experience:
    """The samples of the experience file at `path` for `rig` (an empty one if there is none)."""
    return ExperienceFile.open(path, rig).experience(seed)


def _xy(record: MoveRecord, k: int) -> NDArray[np.float64]:
    p = record.positions[k] if k < len(record.positions) else None
    return np.full(2, np.nan) if p is None else np.asarray(p, np.float64).reshape(2)


def _refuse(path: Path, why: str) -> ExperienceError:
    return ExperienceError(
        f"experience file {path} {why}; give another --experience path (a new file is started "
        "there) or restore this one"
    )


def _read(path: Path) -> tuple[dict[str, Any], dict[str, NDArray]]:
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in ARRAYS if k not in z.files]
            if missing:
                raise _refuse(path, f"is not an experience file (no {', '.join(missing)})")
            arrays = {k: z[k] for k in ARRAYS}
        header = json.loads(arrays["header"].tobytes().decode())
    except ExperienceError:
        raise
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile) as exc:
        reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise _refuse(
            path, f"cannot be read (corrupt or not an experience file: {reason})"
        ) from None
    if not isinstance(header, dict):
        raise _refuse(path, "has no header table (not an experience file)")
    return header, arrays


def _check_header(path: Path, header: dict[str, Any], rig: RigConfig) -> None:
    _check_schema(path, header)
    if header.get("rig_fingerprint") == rig.fingerprint():
        return
    try:
        diffs = RigConfig.from_dict(header["rig"]).differences(rig)
    except (KeyError, ValueError, TypeError):
        diffs = []
    ignored = ("sim.", "camera.noise_sigma", "camera.width", "camera.height")  # as fingerprint()
    shown = "; ".join(d for d in diffs if not d.startswith(ignored))[:200] or "fingerprint"
    raise ExperienceError(
        f"experience file {path} was recorded on another rig (file's != yours: {shown}); "
        "use it with that rig's layouts, or give another --experience file for this rig"
    )


def _check_schema(path: Path, header: dict[str, Any]) -> None:
    if header.get("schema") != SCHEMA:
        raise _refuse(path, f"is not an experience file (schema {header.get('schema')!r})")
    if header.get("version") != VERSION:
        raise ExperienceError(
            f"experience file {path} has version {header.get('version')!r}, this toolstudio "
            f"reads version {VERSION}; use the toolstudio that wrote it, or start a new file"
        )


def _moves(path: Path, header: dict[str, Any], a: dict[str, NDArray]) -> list[ExecutedMove]:
    """The moves of a checked header's arrays; any inconsistency is corruption."""
    try:
        size_t, size = int(header["tool_size"]), int(header["image_size"])
        meta = header["moves"]
        start, tool = a["start"].astype(np.int64), a["tool"].astype(np.int64)
        frames = np.unpackbits(a["frames"], axis=1, count=size * size)
        frames = frames.reshape(-1, size, size)
        tools = np.unpackbits(a["tools"], axis=1, count=size_t * size_t).reshape(-1, size_t, size_t)
        n_frames = len(a["thetas"])
        ok = (
            len(start) == len(meta) + 1 == len(tool) + 1
            and start[0] == 0
            and np.all(np.diff(start) >= 0)
            and start[-1] == n_frames == len(frames) == len(a["positions"])
            and (len(tool) == 0 or 0 <= tool.min() <= tool.max() < len(tools))
        )
        if not ok:
            raise ValueError("its arrays do not agree")
        out = []
        for i, m in enumerate(meta):
            sl = slice(int(start[i]), int(start[i + 1]))
            record = MoveRecord(
                thetas=[t.copy() for t in a["thetas"][sl]],
                images=list(frames[sl]),
                events=[str(e) for e in m["events"]],
                positions=[None if np.isnan(p).any() else p.copy() for p in a["positions"][sl]],
            )
            out.append(ExecutedMove(tools[tool[i]], record, str(m.get("task", ""))))
        return out
    except (KeyError, ValueError, TypeError, IndexError) as exc:
        raise _refuse(path, f"is corrupt ({exc})") from None


def _write_atomic(path: Path, arrays: dict[str, NDArray]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp"
    # A new file gets the umask's permissions (mkstemp's would be owner-only), a replaced one its own.
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez_compressed(f, **arrays)  # type: ignore[arg-type]
            f.flush()
            os.fsync(f.fileno())
        if path.exists():
            os.chmod(tmp, path.stat().st_mode & 0o777)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
