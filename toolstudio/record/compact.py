"""A closed recording rewritten with few, large chunks, so Rerun's web viewer loads it at once.

While a run records, Rerun's batcher writes a chunk per entity per flush: a 50-iteration run is
≈770 chunks of one row each. The web viewer ingests messages for at most ≈10 ms per frame, and
on software WebGL (a browser without a GPU) one frame of this layout takes seconds, so it filled
in about one iteration per frame: minutes for a run it had received in 5 s
(`benchmarks/rerun_load.py`, docs/recording.md). `rerun rrd optimize` (the pinned wheel's own
CLI) merges each entity's rows into one chunk: ≈40 chunks, loaded within a frame or two, with
the same data and the embedded default layout.

The original stays when compacting fails in any way (the binary missing, a full disk, a time
limit): it is a valid recording that only loads slower, so the failure is logged, not raised.
"""

from __future__ import annotations

import logging
import os
import subprocess
import uuid
from pathlib import Path

log = logging.getLogger(__name__)

COMPACT_TIMEOUT_S = 120.0  # ≈1 s for a 1.7 MB run on a loaded 2-core machine


def rerun_binary() -> Path | None:
    """The pinned wheel's `rerun` executable (run directly: its Python wrapper adds a process)."""
    try:
        import rerun_cli
    except ImportError:
        return None
    binary = Path(rerun_cli.__file__).parent / "rerun"
    return binary if binary.is_file() else None


def recording_damage(path: Path, timeout: float = COMPACT_TIMEOUT_S) -> str | None:
    """Why the closed file at `path` is not a whole recording (`rerun rrd verify`: e.g. no
    footer, as when a full disk cut its last write), or None: whole, or no binary to ask.

    Why a check after closing: Rerun's file writer can fail on the stream's last bytes after its
    flush has answered, and the cut file would read as the run's recording (≈ 30 ms for a run's
    file)."""
    binary = rerun_binary()
    if binary is None or not path.is_file():
        return None
    try:
        done = subprocess.run(
            [str(binary), "rrd", "verify", str(path)],
            stdin=subprocess.DEVNULL,
            capture_output=True,
            timeout=timeout,
            env={**os.environ, "RUST_LOG": "warn"},
        )
    except (OSError, subprocess.SubprocessError):
        return None  # the check could not run: the file is kept as it is
    if done.returncode == 0:
        return None
    text = (done.stdout + done.stderr).decode(errors="replace").strip().splitlines()
    return text[0] if text else f"rerun rrd verify exited {done.returncode}"


def compact_recording(path: Path, timeout: float = COMPACT_TIMEOUT_S) -> bool:
    """Rewrite `path` in place with compacted chunks (a temporary sibling, then a rename).
    True when it was rewritten; False (the file as it was) otherwise."""
    binary = rerun_binary()
    if binary is None or not path.is_file():
        return False
    tmp = path.with_name(f".{path.name}.compact-{uuid.uuid4().hex[:8]}.rrd")
    try:
        subprocess.run(
            [str(binary), "rrd", "optimize", str(path), "-o", str(tmp)],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            timeout=timeout,
            check=True,
            env={**os.environ, "RUST_LOG": "warn"},
        )
        os.replace(tmp, path)
        return True
    except (OSError, subprocess.SubprocessError) as exc:
        detail = getattr(exc, "stderr", None) or b""
        log.warning(
            "recording %s kept as written (compacting it failed: %s %s)",
            path,
            exc,
            detail.decode(errors="replace").strip()[-300:],
        )
        return False
    finally:
        tmp.unlink(missing_ok=True)
