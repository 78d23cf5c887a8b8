"""Collection speed: the paper-sized dataset (48 tools, 36,000 samples) on 1 and 2 workers.

Prints JSON: wall time including crash-safe writing (every kept move flushed, fsync at least
every second and at the end), moves/s, samples/s, and the same for `--scale` × the paper's size
on 2 workers; then reading: open time, random-batch `get` throughput and peak RSS after reading
every sample of the largest file (it is memory-mapped, not loaded). The machine's load average
is printed too: on a shared 2-core machine the wall times are only comparable between runs at
similar load; `cpu_ms_per_move` (parent + workers) much less depends on it.

Goal on a 2-core machine: the paper size in ≤ 3 s and 10× in ≤ 30 s wall on 2 workers.
Workers are forked (spawning them costs ≈0.5 s of imports each); the dataset is bit-identical
for the same seed whatever the number of workers (`content_hash`). Across versions it changed
once: since tool records carry the wire JSON's `schema_version`, the same seed hashes differently
from files collected before (the move records themselves are byte-identical).

    python benchmarks/collect.py            # 48 tools on 1 and 2 workers, then 10× on 2
    python benchmarks/collect.py --scale 0  # skip the 10× run
    python benchmarks/collect.py --prototype [--tools 48 --repeats 3]
        # `toolstudio collect` as a whole CLI process beside benchmarks/collect_prototype.py
        # (the same moves without crash safety), alternating, medians; target ≤ 1.5×
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from toolstudio.data.collect import CollectConfig
from toolstudio.data.dataset import Dataset
from toolstudio.data.session import collect_dataset


def _cpu() -> float:
    own, kids = (
        resource.getrusage(resource.RUSAGE_SELF),
        resource.getrusage(resource.RUSAGE_CHILDREN),
    )
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def run(tools: int, workers: int, out: Path) -> dict:
    t0, c0 = time.perf_counter(), _cpu()
    s = collect_dataset(out, tools=tools, seed=0, workers=workers, force=True, progress=False)
    total, cpu = time.perf_counter() - t0, _cpu() - c0
    return {
        # CPU seconds of parent + workers: what the run costs independent of other load; on an
        # otherwise idle machine the wall time is about cpu_s / workers.
        "cpu_s": round(cpu, 3),
        "cpu_ms_per_move": round(cpu / s.moves_tried * 1000, 2),
        "tools": tools,
        "workers": workers,
        "samples": s.samples,
        "moves_tried": s.moves_tried,
        "kept_moves": s.moves,
        "wall_s": s.wall_s,  # collection + writing, until the file is synced
        "wall_with_verify_s": round(total, 3),  # + reopening, CRC check and content hash
        "moves_per_s": round(s.moves_tried / s.wall_s, 1),
        "samples_per_s": round(s.samples / s.wall_s, 1),
        "file_mb": round(out.stat().st_size / 1e6, 2),
        "content_hash": s.content_hash[:16],
    }


def read_speed_in_subprocess(path: Path) -> dict:
    """`read_speed` in a fresh process, so its peak RSS is reading alone."""
    out = subprocess.run(
        [sys.executable, __file__, "--read", str(path)], capture_output=True, text=True, check=True
    )
    return json.loads(out.stdout)


def read_speed(path: Path, batch: int = 100, batches: int = 200) -> dict:
    """Opening (scan + CRC of every record), random training batches, RSS after all samples."""
    t0 = time.perf_counter()
    ds = Dataset.open(path)
    open_s = time.perf_counter() - t0
    rng = np.random.default_rng(0)
    idx = rng.integers(0, len(ds), (batches, batch))
    t0 = time.perf_counter()
    for b in idx:
        ds.get(b)
    get_s = time.perf_counter() - t0
    for start in range(0, len(ds), 4096):  # touch every sample once
        ds.get(np.arange(start, min(start + 4096, len(ds))))
    return {
        "samples": len(ds),
        "open_s": round(open_s, 3),
        "random_batch": batch,
        "get_samples_per_s": round(batches * batch / get_s),
        "max_rss_mb_after_reading_all": round(
            resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        ),
    }


_CFG = CollectConfig()
_SAMPLES_PER_TOOL = _CFG.moves_per_tool * 2 * _CFG.pairs_per_move  # paper: 15 × 50


def _process(argv: list[str]) -> tuple[float, float]:
    """(wall s, CPU s of it and its children) of one whole process."""
    c0, t0 = resource.getrusage(resource.RUSAGE_CHILDREN), time.perf_counter()
    subprocess.run(argv, check=True, capture_output=True)
    wall, c1 = time.perf_counter() - t0, resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, c1.ru_utime + c1.ru_stime - c0.ru_utime - c0.ru_stime


def versus_prototype(tools: int, repeats: int) -> dict:
    """The CLI and the prototype as whole processes, alternating, so both see the same load."""
    here = Path(__file__).resolve().parent
    runs: dict[str, list[tuple[float, float]]] = {"cli": [], "prototype": []}
    with tempfile.TemporaryDirectory() as tmp:
        cli = [sys.executable, "-m", "toolstudio.cli", "collect", "--out", f"{tmp}/d.tsd"]
        cli += ["--tools", str(tools), "--force"]
        proto = [sys.executable, str(here / "collect_prototype.py"), "--tools", str(tools)]
        for _ in range(repeats):
            runs["prototype"].append(_process(proto))
            runs["cli"].append(_process(cli))
    out: dict = {"tools": tools, "samples": tools * _SAMPLES_PER_TOOL, "repeats": repeats}
    for name, rs in runs.items():
        out[f"{name}_wall_s"] = round(float(np.median([r[0] for r in rs])), 3)
        out[f"{name}_cpu_s"] = round(float(np.median([r[1] for r in rs])), 3)
        out[f"{name}_wall_all_s"] = [round(r[0], 2) for r in rs]
    out["wall_ratio"] = round(out["cli_wall_s"] / out["prototype_wall_s"], 3)
    out["cpu_ratio"] = round(out["cli_cpu_s"] / out["prototype_cpu_s"], 3)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tools", type=int, default=48)
    parser.add_argument("--scale", type=int, default=10, help="also run scale × tools (0: skip)")
    parser.add_argument("--read", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--prototype", action="store_true", help="CLI vs the prototype")
    parser.add_argument("--repeats", type=int, default=3, help="with --prototype")
    args = parser.parse_args()
    if args.prototype:
        before = os.getloadavg()
        result = versus_prototype(args.tools, args.repeats)
        result.update(
            cpu_count=os.cpu_count(), loadavg_before=before, loadavg_after=os.getloadavg()
        )
        print(json.dumps(result, indent=2))
        return
    if args.read:
        print(json.dumps(read_speed(args.read)))
        return
    result: dict = {"cpu_count": os.cpu_count(), "loadavg_before": os.getloadavg()}
    with tempfile.TemporaryDirectory() as tmp:
        for workers in (1, 2):
            result[f"paper_{workers}_workers"] = run(
                args.tools, workers, Path(tmp) / f"w{workers}.tsd"
            )
        same = (
            result["paper_1_workers"]["content_hash"] == result["paper_2_workers"]["content_hash"]
        )
        result["identical_for_1_and_2_workers"] = same
        if args.scale > 1:
            big = run(args.tools * args.scale, 2, Path(tmp) / "big.tsd")
            result[f"x{args.scale}_2_workers"] = big
            result[f"read_x{args.scale}"] = read_speed_in_subprocess(Path(tmp) / "big.tsd")
        else:
            result["read_paper"] = read_speed_in_subprocess(Path(tmp) / "w2.tsd")
    result["loadavg_after"] = os.getloadavg()
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
