"""Files written whole or not at all, and one line for a full disk.

Every output a run writes goes through here (or through `results.write_directory`, which uses
a temporary sibling directory the same way), so a full disk never leaves a truncated file that
reads as a finished one: the bytes go to a hidden temporary sibling, are fsync'ed, and only
then renamed over the destination; on any error the temporary file is removed and the old
destination is left as it was.

A full disk reaches Python as ENOSPC, a quota as EDQUOT, a file-size limit (`ulimit -f`, what
the tests use to fill a "disk" without root) as EFBIG: all three mean "this output does not
fit here" and get the same message (`no_space`), naming the file the user asked for, never
the temporary name.
"""

from __future__ import annotations

import contextlib
import errno
import os
import shutil
import uuid
from collections.abc import Iterator
from pathlib import Path

DISK_FULL_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EFBIG})


def is_disk_full(exc: BaseException) -> bool:
    """An OSError that says the output does not fit (full disk, quota, file-size limit)."""
    return isinstance(exc, OSError) and exc.errno in DISK_FULL_ERRNOS


def no_space(path: str | Path, flag: str = "--out") -> str:
    """The one line a full disk gets, wherever it happens."""
    return f"no space left on device writing {path}; free space or choose another {flag}"


def _named(exc: OSError, path: Path) -> OSError:
    """The same error naming the destination (a failed write() names no file at all)."""
    return type(exc)(exc.errno, exc.strerror or str(exc), str(path))


def _sibling(path: Path, kind: str) -> Path:
    return path.with_name(f".{path.name}.{kind}-{uuid.uuid4().hex[:8]}")


def _fsync_directory(directory: Path) -> None:
    """The rename itself survives a crash only once the directory is synced."""
    with contextlib.suppress(OSError):
        fd = os.open(directory, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """A temporary sibling to write `path` through (for writers that take a path: torch, trimesh,
    cv2, matplotlib, h5py); renamed over `path` once the block ends without error.

    A disk-full error inside the block is re-raised naming `path`.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _sibling(path, "tmp")
    try:
        yield tmp
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except OSError as exc:
        if not is_disk_full(exc):
            raise
        raise _named(exc, path) from exc
    finally:
        tmp.unlink(missing_ok=True)
    _fsync_directory(path.parent)


def write_bytes(path: str | Path, data: bytes) -> Path:
    """`Path.write_bytes`, whole or not at all."""
    path = Path(path)
    with atomic_path(path) as tmp, tmp.open("wb") as f:
        f.write(data)
    return path


def write_text(path: str | Path, text: str) -> Path:
    """`Path.write_text` (UTF-8), whole or not at all."""
    return write_bytes(path, text.encode("utf-8"))


@contextlib.contextmanager
def staged_files(directory: str | Path) -> Iterator[Path]:
    """A fresh hidden directory beside `directory` to write a set of files into; once the block
    ends without error each file is renamed into `directory` (created if missing).

    For commands that write several files into a folder that may hold other things (so the
    folder cannot be replaced whole): on a failure none of the new files appears and the files
    already there are untouched; renames need no space, so a full disk fails inside the block.
    """
    directory = Path(directory).absolute()  # `--out .` has a name too
    directory.parent.mkdir(parents=True, exist_ok=True)
    stage = _sibling(directory, "stage")
    stage.mkdir()
    try:
        try:
            yield stage
            for f in stage.rglob("*"):
                if f.is_file():
                    with f.open("rb") as handle:
                        os.fsync(handle.fileno())
        except OSError as exc:
            if not is_disk_full(exc):
                raise
            raise _named(exc, directory / _relative(exc, stage)) from exc
        directory.mkdir(parents=True, exist_ok=True)
        for f in sorted(stage.rglob("*")):
            target = directory / f.relative_to(stage)
            if f.is_dir():
                target.mkdir(exist_ok=True)
            else:
                os.replace(f, target)
        _fsync_directory(directory)
    finally:
        shutil.rmtree(stage, ignore_errors=True)


def _relative(exc: OSError, stage: Path) -> str:
    """The file a staged write failed on, relative to the stage ('' when it says none)."""
    name = Path(exc.filename) if exc.filename else None
    if name is None or not name.is_relative_to(stage):
        return ""
    return str(name.relative_to(stage))
