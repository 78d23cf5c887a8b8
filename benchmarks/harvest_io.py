"""What the two harvest benchmarks share: refusing to overwrite their experience file, and the
JSON report with the wall time, the workers and the machine's load (figures need their load)."""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path


def refuse_existing(out: Path, prog: str) -> bool:
    """True (after one line on stderr) when `out` exists: a harvest never replaces a file."""
    if out.exists():
        print(f"{prog}: {out} exists; choose another --out", file=sys.stderr)
        return True
    return False


def print_report(fields: dict, t0: float, workers: int) -> None:
    """`fields` plus the wall time since `t0`, the worker count and the load average, as JSON."""
    report = fields | {
        "wall_s": round(time.perf_counter() - t0, 1),
        "workers": workers,
        "load_avg": [round(x, 2) for x in os.getloadavg()],
    }
    print(json.dumps(report, indent=2))
