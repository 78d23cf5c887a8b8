"""Does experience last? A later run of a layout with and without the earlier runs' executions.

    nice python benchmarks/experience.py [--layout layouts/pull-hook.toml] [--earlier 1]
        [--later 1,2] [--batch 8] [--iters 20] [--verify 4] [--rounds 3]

First `--earlier` runs (seeds 100, 101, …) append their executions to a fresh experience file.
Then each `--later` seed runs twice from the same start: without the file (as today) and with
a copy of it (fine-tuned on the earlier executions before round 1). Judged by executed results:
round 1's checked d_chamfer, the best checked one, the rounds and executions it took, and the
model's loss on the earlier moves before and after the fine-tuning. JSON on stdout.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import torch

from toolstudio.layout import Layout
from toolstudio.optimize.closed_loop import LoopConfig, learned_from
from toolstudio.optimize.experience_file import load
from toolstudio.run import RunSettings, run_layout
from toolstudio.run.models import load_run_model
from toolstudio.training.data import as_batch


def summary(outcome, wall: float) -> dict:
    stats = outcome.solution.stats
    rounds = (stats.get("loop") or {}).get("rounds") or []
    first = rounds[0]["verified_chamfer"] if rounds else stats.get("verified_chamfer")
    return {
        "verdict": outcome.verdict,
        "round1_checked_chamfer": first,
        "checked_chamfer": stats.get("verified_chamfer"),
        "rounds": max(1, len(rounds)),
        "executions": int(stats.get("executions", 0)),
        "experience": stats.get("experience"),
        "wall_s": round(wall, 1),
    }


def loss_on(model, arrays) -> float:
    with torch.no_grad():
        total = 0.0
        for start in range(0, len(arrays), 256):
            idx = torch.arange(start, min(start + 256, len(arrays))).numpy()
            s, t, u, y = as_batch(arrays, idx, None, torch.device("cpu"))
            total += float(torch.nn.functional.mse_loss(model(s, t, u), y, reduction="sum"))
        return total / (len(arrays) * arrays.s_initial[0].size)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--layout", default="layouts/pull-hook.toml")
    p.add_argument("--earlier", type=int, default=1, help="runs that fill the file")
    p.add_argument("--later", default="1,2", help="seeds of the later runs")
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--iters", type=int, default=20)
    p.add_argument("--verify", type=int, default=4)
    p.add_argument("--rounds", type=int, default=3)
    args = p.parse_args()
    layout = Layout.load(args.layout)
    base = dict(batch=args.batch, iters=args.iters, verify=args.verify, rounds=args.rounds)
    folder = Path(tempfile.mkdtemp(prefix="experience-bench-"))
    file = folder / "experience.npz"
    out: dict = {"layout": layout.name, "settings": base, "earlier": [], "later": []}
    try:
        for k in range(args.earlier):
            t0 = time.perf_counter()
            o = run_layout(layout, RunSettings(seed=100 + k, experience=file, device="cpu", **base))
            out["earlier"].append(summary(o, time.perf_counter() - t0))
            print(f"earlier run {k}: {out['earlier'][-1]}", file=sys.stderr, flush=True)
        shipped = load_run_model(None, layout.rig, "cpu", "toolstudio")
        earlier = load(file, layout.rig)
        tuned, _ = learned_from(shipped, earlier, LoopConfig(), 0, "cpu")
        arrays = earlier.arrays()
        out["earlier_moves"] = earlier.moves
        out["loss_on_earlier_moves"] = {
            "shipped": loss_on(shipped, arrays),
            "fine_tuned": loss_on(tuned, arrays),
        }
        for seed in (int(s) for s in args.later.split(",")):
            row = {"seed": seed}
            for name, exp in (("without", None), ("with", folder / f"copy-{seed}.npz")):
                if exp is not None:
                    shutil.copy(file, exp)
                t0 = time.perf_counter()
                o = run_layout(layout, RunSettings(seed=seed, experience=exp, device="cpu", **base))
                row[name] = summary(o, time.perf_counter() - t0)
                print(f"later seed {seed} {name}: {row[name]}", file=sys.stderr, flush=True)
            out["later"].append(row)
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
