"""Where recordings go: `<directory>/<YYYYmmdd-HHMMSS>-<layout>.rrd`, never overwritten."""

from __future__ import annotations

import os
import uuid
from datetime import datetime
from pathlib import Path

from toolstudio.layout import slug
from toolstudio.record.drawing import RecordingError

DEFAULT_DIRECTORY = Path("recordings")
# A CLI result directory's own recording: the run and its history travel together
# (`toolstudio view DIR` opens it).
RUN_RECORDING = "recording.rrd"


def pending_recording(out: str | Path) -> Path:
    """Where a run records before its result directory exists: a hidden sibling of `out`.

    The directory is written whole at the end (`results.write_directory`) while the recording
    goes on a little longer (the verdict), so it is moved in once closed. The name is one of
    the `.NAME.tmp-…` siblings that the next writer of `out` removes if a kill left it
    (`toolstudio.outlock`).
    """
    out = Path(out).absolute()
    return out.parent / f".{out.name}.tmp-{uuid.uuid4().hex[:8]}"


def default_recording_path(
    layout_name: str, directory: str | Path = DEFAULT_DIRECTORY, now: datetime | None = None
) -> Path:
    """`<directory>/<YYYYmmdd-HHMMSS>-<layout>.rrd`, reserved on disk so no two runs share it.

    Two runs in the same second get `-2`, `-3`, ...
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    stem = f"{(now or datetime.now()):%Y%m%d-%H%M%S}-{slug(layout_name)}"
    for n in range(1, 10_000):
        path = directory / (f"{stem}.rrd" if n == 1 else f"{stem}-{n}.rrd")
        try:
            os.close(os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644))
        except FileExistsError:
            continue
        return path
    raise RecordingError(f"{directory}: 10000 recordings named {stem}*; clean up old ones")
