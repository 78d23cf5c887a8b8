"""Streamed vs in-RAM training data: peak memory and training samples/s; prints one JSON object.

    python benchmarks/train_stream.py DATA.tsd [DATA2.tsd ...] [--steps 60] [--threads 1]
                                      [--read-ahead 2] [--repeats 2] [--stream-only DATA ...]
                                      [--allocator kept|glibc]

Per dataset and per path ("ram": `load_split`, today's copy of the splits; "stream": samples
from the memory-mapped file, targets from the on-disk cache), one fresh process each: it opens
the dataset, prepares the training and validation splits as `toolstudio train` does, then runs
`--steps` real training steps (noise, batch, forward, backward, Adam) and reports samples/s of
those steps, the time to get ready (reading into RAM, or building / opening the target cache)
and its peak resident memory (VmHWM: file pages it mapped count too). Paths alternate and the
best of `--repeats` is kept, since the machine is shared (`load_avg` says how busy it was).
`--allocator glibc` leaves glibc's malloc thresholds at their defaults (which made streaming
≈ 20 % slower than in-RAM; `toolstudio/training/allocator.py`). A dataset named after
`--stream-only` is measured streamed only: the in-RAM copy of a set that outgrows RAM would be
killed (a 100× set needs ≈ 45 GB), which is the point of streaming.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path


def _peak_rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def one_run(
    data: str, mode: str, steps: int, threads: int, read_ahead: int, allocator: str = "kept"
) -> dict:
    import numpy as np
    import torch

    from toolstudio.data.dataset import Dataset
    from toolstudio.model import ToolNet
    from toolstudio.noise import ToolNoise
    from toolstudio.training.allocator import keep_freed_memory
    from toolstudio.training.config import TrainConfig
    from toolstudio.training.data import split_by_tool
    from toolstudio.training.epochs import train_step
    from toolstudio.training.loop import make_optimizer
    from toolstudio.training.stream import Prefetcher, open_split
    from toolstudio.training.targets import TargetCache

    torch.set_num_threads(threads)
    if allocator == "kept":  # as `toolstudio train` sets it up
        keep_freed_memory()
    cfg = TrainConfig(precision="fp32")
    cpu = torch.device("cpu")
    t0 = time.perf_counter()
    ds = Dataset.open(data)
    ids = ds.sample_tool_ids()
    tr, va = split_by_tool(ids, cfg.val_fraction, cfg.seed)
    tr_idx, va_idx = np.flatnonzero(np.isin(ids, tr)), np.flatnonzero(np.isin(ids, va))
    cache = None
    if mode == "stream":
        cache = TargetCache.open(ds, cfg.c_blur, ds.content_hash())
    train_split = open_split(ds, tr_idx, cache, cfg.c_blur)
    val_split = open_split(ds, va_idx, cache, cfg.c_blur)
    ready_s = time.perf_counter() - t0
    rng = np.random.default_rng(1)
    noise = ToolNoise(train_split.tools, "paper", 30, 30)
    model = ToolNet()
    opt = make_optimizer(model, 1e-3, cpu)
    bs = cfg.batch_size

    def jobs(n: int):
        for _ in range(n):
            idx = rng.integers(0, len(train_split), bs)
            yield idx, noise(train_split.tool_key[idx], rng)

    prefetch = Prefetcher(read_ahead if mode == "stream" else 0)
    read = lambda job: train_split.batch(job[0], job[1], cpu)  # noqa: E731
    for batch in prefetch.map(read, jobs(3)):  # warm-up
        train_step(model, opt, batch, "fp32")
    t1 = time.perf_counter()
    for batch in prefetch.map(read, jobs(steps)):
        train_step(model, opt, batch, "fp32")
    rate = steps * bs / (time.perf_counter() - t1)
    prefetch.close()
    return {
        "samples": len(ds),
        "ready_s": round(ready_s, 1),
        "samples_per_s": round(rate, 1),
        "peak_rss_mb": round(_peak_rss_mb()),
        "held_mb": round((train_split.nbytes + val_split.nbytes) / 1e6, 1),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", nargs="*")
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--read-ahead", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--stream-only", nargs="*", default=[], metavar="DATA")
    ap.add_argument(
        "--allocator",
        choices=("kept", "glibc"),
        default="kept",
        help="kept: glibc's thresholds fixed as `toolstudio train` does; glibc: its defaults",
    )
    ap.add_argument("--one", nargs=2, metavar=("DATA", "MODE"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one:
        data, mode = args.one
        one = one_run(data, mode, args.steps, args.threads, args.read_ahead, args.allocator)
        print(json.dumps(one))
        return
    result: dict = {
        "machine": f"{os.cpu_count()} CPUs",
        "steps": args.steps,
        "threads": args.threads,
        "read_ahead": args.read_ahead,
        "allocator": args.allocator,
        "load_avg_before": round(os.getloadavg()[0], 2),
        "datasets": {},
    }
    for data in [*args.data, *args.stream_only]:
        modes = ("stream",) if data in args.stream_only else ("stream", "ram")
        runs: dict[str, list[dict]] = {m: [] for m in modes}
        for _ in range(args.repeats):
            for mode in modes:
                cmd = [sys.executable, __file__, "--one", data, mode, "--steps", str(args.steps)]
                cmd += ["--threads", str(args.threads), "--read-ahead", str(args.read_ahead)]
                cmd += ["--allocator", args.allocator]
                out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
                runs[mode].append(json.loads(out.strip().splitlines()[-1]))
        best = {m: max(r, key=lambda x: x["samples_per_s"]) for m, r in runs.items()}
        for m in best:
            best[m]["samples_per_s_all"] = [r["samples_per_s"] for r in runs[m]]
        if "ram" in best:
            best["stream_vs_ram"] = round(
                best["stream"]["samples_per_s"] / best["ram"]["samples_per_s"], 3
            )
        result["datasets"][data] = best
    result["load_avg_after"] = round(os.getloadavg()[0], 2)
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
