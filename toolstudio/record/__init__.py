"""Rerun recordings of optimisation runs (used by `optimize --rrd`, the studio and script mode).

| module | what it holds |
|---|---|
| `recorder.py` | `RunRecorder` (an iteration callback writing one `.rrd`), its verdicts and lifetime |
| `sink.py` | Rerun's sink calls with a time limit (a full disk never hangs a run), `release_streams` |
| `static.py` | what a recording logs once: task images, the table in metres, the settings |
| `drawing.py` | pure numpy helpers (tiles, grid columns, tool pixels on the table, reach outline) |
| `paths.py` | `default_recording_path` (`<time>-<layout>.rrd`, never overwritten) |
| `web.py` | `serve_web`: one Rerun web viewer per process that every later run streams to |
| `blueprint.py` | the viewer layout in code; `python -m toolstudio.record.blueprint` writes the `.rbl` |

Names are imported lazily, so `toolstudio.record.drawing` (the studio's scene) does not pull in
rerun.
"""

from __future__ import annotations

import os
from typing import Any

# Rerun's own level (warn), less the two log targets that restate a failed file sink on stderr
# in several lines: the recorder reports that failure itself, in one (`RunRecorder.lost`). Set
# before rerun is first imported; a RUST_LOG of the user's is left as it is.
RUST_LOG_DEFAULT = "warn,re_sdk::recording_stream=off,re_log_encoding=off"
os.environ.setdefault("RUST_LOG", RUST_LOG_DEFAULT)

_LAZY = {
    "RunRecorder": "toolstudio.record.recorder",
    "release_streams": "toolstudio.record.sink",
    "RecordingError": "toolstudio.record.drawing",
    "WebViewer": "toolstudio.record.web",
    "serve_web": "toolstudio.record.web",
    "default_recording_path": "toolstudio.record.paths",
}

__all__ = sorted(_LAZY)


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'toolstudio.record' has no attribute {name!r}")
