"""Two of issue 22's levers for the optimiser's hot path, measured: prints one JSON object.

    python benchmarks/levers.py [--only onednn_graph pinning] [--repeats 5] [--batch 1000]

- `onednn_graph`: one forward pass f(s, t, u) of Tool-Net over 128 rows (the optimiser's chunk,
  `frozen.CHUNK`) three ways: PyTorch eager, the same net traced and frozen with oneDNN graph
  fusion on (`torch.jit.enable_onednn_fusion`), and the frozen net on the hand-written kernels
  the optimiser runs (`optimize.frozen.freeze`). A traced graph has no input gradients, so
  oneDNN graph could serve only the optimiser's scoring pass, never its gradient steps.
- `pinning`: the paper variant, B × 50 iterations on two worker threads, as it runs (threads
  where the OS puts them) and with each worker thread pinned to its own core
  (`os.sched_setaffinity` in the pool's initializer), alternated; wall and CPU seconds.
Medians of --repeats; the load before and after.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import statistics
import sys
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from hot_path import LAYOUT

from toolstudio.layout import Layout
from toolstudio.model import ToolNet
from toolstudio.optimize import frozen, rows
from toolstudio.optimize.optimizer import (
    OptimizeConfig,
    Problem,
    optimize,
    random_tool_images,
)


def _median_ms(fn: Callable[[], object], repeats: int, calls: int = 20) -> dict[str, float]:
    fn()
    per_call, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        for _ in range(calls):
            fn()
        per_call.append((time.perf_counter() - t0) / calls * 1e3)
        cpu.append((time.process_time() - c0) / calls * 1e3)
    return {"ms": round(statistics.median(per_call), 2), "cpu_ms": round(statistics.median(cpu), 2)}


def onednn_graph(repeats: int) -> dict[str, object]:
    torch.manual_seed(0)
    model = ToolNet().eval()
    b = frozen.CHUNK
    s = (torch.rand(b, 1, 64, 64) > 0.9).float()
    t = (torch.rand(b, 1, 64, 64) > 0.9).float()
    u = torch.rand(b, 4)
    with torch.no_grad():
        eager = _median_ms(lambda: model(s, t, u), repeats)
        net = frozen.freeze(model)
        kernels = _median_ms(lambda: net(s, t, u), repeats)
        torch.jit.enable_onednn_fusion(True)
        try:
            traced = torch.jit.freeze(torch.jit.trace(model, (s, t, u)))
            for _ in range(3):  # the fuser profiles the first calls, then rewrites the graph
                traced(s, t, u)
            fused = _median_ms(lambda: traced(s, t, u), repeats)
            same = float((traced(s, t, u) - model(s, t, u)).abs().max())
        finally:
            torch.jit.enable_onednn_fusion(False)
    return {
        "rows": b,
        "threads": torch.get_num_threads(),
        "eager": eager,
        "onednn_graph": fused,
        "onednn_graph_max_abs_diff": same,
        "kernels": kernels,
    }


def _pinned_pool(workers: int) -> ThreadPoolExecutor:
    cores = itertools.cycle(sorted(os.sched_getaffinity(0)))

    def init() -> None:
        torch.set_num_threads(1)
        os.sched_setaffinity(0, {next(cores)})  # 0: the calling thread, on Linux

    return ThreadPoolExecutor(workers, thread_name_prefix="toolstudio-rows", initializer=init)


def pinning(repeats: int, batch: int) -> dict[str, object]:
    torch.manual_seed(0)
    model = ToolNet().eval()
    problem = Problem.from_layout(Layout.from_dict(LAYOUT))
    pool = random_tool_images(np.random.default_rng(0), problem.rig, 64)
    cfg = OptimizeConfig(mode="both", variant="paper", batch=batch, iters=50, threads=2)
    runs: dict[str, list[tuple[float, float]]] = {"free": [], "pinned": []}
    optimize(model, problem, OptimizeConfig(mode="both", variant="paper", batch=8, iters=1))
    for _ in range(repeats):
        for name in runs:
            rows._pools.clear()
            if name == "pinned":
                rows._pools[2] = _pinned_pool(2)
            t0, c0 = time.perf_counter(), time.process_time()
            optimize(model, problem, cfg, init_tools=pool)
            runs[name].append((time.perf_counter() - t0, time.process_time() - c0))
    rows._pools.clear()
    return {
        name: {
            "median_wall_s": round(statistics.median(w for w, _ in r), 3),
            "median_cpu_s": round(statistics.median(c for _, c in r), 3),
            "wall_s": [round(w, 3) for w, _ in r],
        }
        for name, r in runs.items()
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="+", choices=("onednn_graph", "pinning"))
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--batch", type=int, default=1000)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    wanted = args.only or ["onednn_graph", "pinning"]
    out: dict[str, object] = {
        "benchmark": "levers",
        "cpus": os.cpu_count(),
        "load_before": [round(x, 2) for x in os.getloadavg()],
    }
    if "onednn_graph" in wanted:
        out["onednn_graph"] = onednn_graph(args.repeats)
    if "pinning" in wanted:
        out["pinning"] = pinning(args.repeats, args.batch)
    out["load_after"] = [round(x, 2) for x in os.getloadavg()]
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
