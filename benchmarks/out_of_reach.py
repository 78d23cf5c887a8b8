"""Seconds from Optimize to the out-of-reach answer for layouts/reach-far.toml (JSON on stdout).

A layout with a task out of reach is refused before optimising (docs/optimizer.md, "Out of
reach"); this times that answer on every face, each from a fresh output directory:
- `screen_s`: the run service's reach screen alone (`run.screen_reach`: the screen and the
  nearest-target search), first call (`cold`, the rig's sweeps made) and again (`warm`);
- `cli_s`: `toolstudio optimize layouts/reach-far.toml --out DIR` in this process (`cli.main`:
  the shipped model loaded, result.json, README and the recording written), exit 4; the first
  call also imports what the run needs lazily (Rerun, the model code);
- `controller_s`: the studio's Optimize (`StudioController.optimize`, recording on), i.e. what
  pressing the button costs before the headline says out_of_reach;
- `cli_process_s`: the same command as a fresh `python -m toolstudio.cli` process, of which
  `import_s` is Python importing the package (torch included) before any of it runs.

    nice python benchmarks/out_of_reach.py [--repeat 3]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from toolstudio.cli import main
from toolstudio.layout import Layout
from toolstudio.optimize.reach import _sweeps
from toolstudio.run import screen_reach
from toolstudio.studio.controller import StudioController

FAR = Path(__file__).resolve().parents[1] / "layouts" / "reach-far.toml"


def _timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def _screen(repeat: int) -> dict[str, float]:
    layout = Layout.load(FAR)
    _sweeps.cache_clear()
    cold = _timed(lambda: screen_reach(layout))
    warm = [_timed(lambda: screen_reach(layout)) for _ in range(repeat)]
    return {"cold": cold, "warm": statistics.median(warm)}


def _cli(tmp: Path, repeat: int) -> list[float]:
    times = []
    for k in range(repeat):
        out = tmp / f"cli-{k}"
        t0 = time.perf_counter()
        with contextlib.redirect_stdout(sys.stderr):  # stdout is the benchmark's JSON
            code = main(["optimize", str(FAR), "--out", str(out)])
        times.append(time.perf_counter() - t0)
        assert code == 4, code
    return times


def _controller(tmp: Path, repeat: int) -> list[float]:
    c = StudioController(layout=FAR, layouts_dir=tmp / "layouts", recordings_dir=tmp / "rec")
    try:
        times = []
        for _ in range(repeat):
            t0 = time.perf_counter()
            run = c.optimize(timeout=120)
            times.append(time.perf_counter() - t0)
            assert run.verdict == "out_of_reach", run.verdict
        return times
    finally:
        c.close()


def _process(tmp: Path) -> dict[str, float]:
    env = {**os.environ, "PYTHONPATH": str(FAR.parents[1])}
    imp = _timed(lambda: subprocess.run([sys.executable, "-c", "import toolstudio.run"], env=env))
    argv = [sys.executable, "-m", "toolstudio.cli", "optimize", str(FAR), "--out", str(tmp / "p")]
    done: list[int] = []
    wall = _timed(
        lambda: done.append(subprocess.run(argv, env=env, capture_output=True).returncode)
    )
    assert done == [4], done
    return {"import_s": imp, "cli_process_s": wall}


def run() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        out = {
            "layout": str(FAR.relative_to(FAR.parents[1])),
            "screen_s": _screen(args.repeat),
            "cli_s": _cli(tmp, args.repeat),
            "controller_s": _controller(tmp, args.repeat),
            **_process(tmp),
        }
    out |= {
        "machine": f"{platform.machine()}, {os.cpu_count()} CPUs",
        "loadavg_before": load_before,
        "loadavg_after": os.getloadavg(),
    }
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    run()
