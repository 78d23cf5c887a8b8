"""The baseline for collection speed: the same moves, no crash safety, plain numpy arrays.

What a first prototype of the paper's collection does: fork a pool of worker processes, run each
tool's steps (a)–(h) (`collect_tool`, the same pymunk world and the same seeds as
`toolstudio collect`, so the same moves), send each tool's kept moves back whole (pickled numpy
arrays), and stack them in memory. Nothing is written while it runs, nothing is flushed or
fsync'ed, there is no resume, no progress bar, no summary, no reopening or content hash: a crash
loses everything. `benchmarks/collect.py --prototype` times this script as a whole process beside
the `toolstudio collect` CLI process.

    python benchmarks/collect_prototype.py --tools 48 --workers 2   # prints JSON
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import time

import numpy as np
from numpy.typing import NDArray

from toolstudio.config import RigConfig
from toolstudio.data.collect import CollectConfig, SimRigFactory, ToolJob, collect_tool
from toolstudio.data.records import MoveEntry

SEED = 0


def tool_moves(tool: int) -> list[tuple[NDArray, NDArray, NDArray, NDArray]]:
    """One tool's kept moves as (frames, thetas, pairs, pair_changed) arrays."""
    rig = SimRigFactory(RigConfig(), SEED)(tool)
    try:
        return [
            (e.frames, e.thetas, e.pairs, e.pair_changed)
            for e in collect_tool(rig, ToolJob(tool), SEED, CollectConfig())
            if isinstance(e, MoveEntry)
        ]
    finally:
        rig.close()


def collect(tools: int, workers: int) -> dict[str, NDArray]:
    """Every tool's moves on a forked pool, stacked into arrays in tool order."""
    with mp.get_context("fork").Pool(workers) as pool:
        per_tool = pool.map(tool_moves, range(tools), chunksize=1)
    moves = [m for ms in per_tool for m in ms]
    return {
        "frames": np.concatenate([m[0] for m in moves]),
        "thetas": np.concatenate([m[1] for m in moves]),
        "pairs": np.stack([m[2] for m in moves]),
        "pair_changed": np.stack([m[3] for m in moves]),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tools", type=int, default=48)
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    t0 = time.perf_counter()
    data = collect(args.tools, args.workers)
    moves = len(data["pairs"])
    samples = moves * 2 * data["pairs"].shape[1]
    print(json.dumps({"moves": moves, "samples": samples, "s": time.perf_counter() - t0}))


if __name__ == "__main__":
    main()
