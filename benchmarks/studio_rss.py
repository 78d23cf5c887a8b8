"""Memory of a long-lived studio: many whole optimisations in one controller (JSON on stdout).

Each run is what the Optimize button does (`StudioController.optimize`: the run service, the
closed loop, the confirmation, fabrication and a Rerun recording) on a shipped layout with the
shipped model, at the panel's settings unless `--small`. RSS is /proc/self/statm after each run
and a garbage collection. Reported: every run's RSS, the growth over the whole run, and the
steady growth per run (a least-squares slope over the second half: what a process that runs all
day pays; one-off pools that torch and the allocator grow in the first runs are not a leak).

    nice python benchmarks/studio_rss.py [--runs 30] [--small] [--layout layouts/push-lateral.toml]
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np
from recording_rss import rss_mb  # the same /proc/self/statm reading (benchmarks/ is on the path)

from toolstudio.layout import Layout
from toolstudio.studio.controller import StudioController

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=30)
    ap.add_argument("--small", action="store_true", help="batch 8, 5 iterations, 2 rounds")
    ap.add_argument("--layout", type=Path, default=ROOT / "layouts" / "push-lateral.toml")
    args = ap.parse_args()
    t0 = time.perf_counter()
    samples: list[float] = []
    verdicts: list[str] = []
    with tempfile.TemporaryDirectory() as tmp:
        c = StudioController(layout=Layout.load(args.layout), recordings_dir=tmp)
        if args.small:
            c.set_settings(batch=8, iterations=5, rounds=2)
        try:
            for _ in range(args.runs):
                verdicts.append(str(c.optimize().verdict))
                gc.collect()
                samples.append(round(rss_mb(), 1))
        finally:
            c.close()
    half = np.asarray(samples[len(samples) // 2 :])
    slope = float(np.polyfit(np.arange(len(half)), half, 1)[0]) if len(half) > 1 else 0.0
    print(
        json.dumps(
            {
                "benchmark": "studio_rss",
                "machine": f"{platform.processor() or platform.machine()}, "
                f"{os.cpu_count()} cpus, load {os.getloadavg()[0]:.2f}",
                "layout": args.layout.name,
                "settings": "small" if args.small else "the panel's defaults",
                "runs": args.runs,
                "seconds": round(time.perf_counter() - t0, 1),
                "rss_first_mb": samples[0],
                "rss_last_mb": samples[-1],
                "steady_growth_mb_per_run": round(slope, 3),
                "rss_mb": samples,
                "verdicts": verdicts,
            },
            indent=1,
        )
    )


if __name__ == "__main__":
    main()
