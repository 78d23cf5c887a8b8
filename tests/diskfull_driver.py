"""Runs CLI invocations in one process, some on a "full disk", for tests/test_full_disk.py.

`python tests/diskfull_driver.py PLAN.json`: PLAN is a list of steps `{"name", "argv", "limit"}`
(or `{"name", "snapshot": [folders]}`: the sha256 of every file in them);
each step calls the real entry point (`toolstudio.cli.main`, what the console script calls)
with RLIMIT_FSIZE lowered to `limit` bytes (None: unlimited) and SIGXFSZ ignored, so every
write past the limit fails with EFBIG as a full disk fails with ENOSPC. One process runs every
step, so torch & co are imported once. Each step prints one JSON line as soon as it ends (exit
code, its stderr, a traceback if one escaped): a step that hangs leaves the steps before it
reported and the test's subprocess timeout says which one hung.
"""

from __future__ import annotations

import io
import json
import resource
import signal
import sys
import time
import traceback
from contextlib import redirect_stderr, redirect_stdout


def run_step(argv: list[str], limit: int | None) -> dict:
    from toolstudio.cli import main

    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    err, out = io.StringIO(), io.StringIO()
    code, tb = None, None
    try:
        if limit is not None:
            resource.setrlimit(resource.RLIMIT_FSIZE, (limit, hard))
        with redirect_stderr(err), redirect_stdout(out):
            code = main(argv)
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else 1
    except BaseException:
        code, tb = 1, traceback.format_exc()
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
    return {"code": code, "stderr": err.getvalue(), "stdout": out.getvalue(), "traceback": tb}


def snapshot(roots: list[str]) -> dict[str, str]:
    """sha256 of every file under `roots`: the outputs a later step must leave untouched."""
    import hashlib
    from pathlib import Path

    return {
        str(p): hashlib.sha256(p.read_bytes()).hexdigest()
        for root in roots
        for p in sorted(Path(root).rglob("*"))
        if p.is_file()
    }


def main() -> None:
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    from toolstudio.record import sink

    sink.SINK_TIMEOUT_S = 3.0  # a hung Rerun sink costs the test 3 s, not 10
    with open(sys.argv[1]) as f:
        plan = json.load(f)
    for step in plan:
        t0 = time.perf_counter()
        if "snapshot" in step:
            result = {"files": snapshot(step["snapshot"])}
        else:
            result = run_step(step["argv"], step.get("limit"))
        wall = round(time.perf_counter() - t0, 2)  # what each step costs, for the docs
        print(json.dumps({"name": step["name"], "wall_s": wall, **result}), flush=True)


if __name__ == "__main__":
    main()
