"""Wall time of `evaluate` per task and of the oracle / random search; JSON on stdout.

    python benchmarks/evaluate.py [--layouts push-lateral,pull-hook] [--variant toolstudio]
                                  [--random-tools 4] [--trials 5] [--budget 400]
                                  [--batch N] [--iters 50] [--model PATH] [--out DIR]

Per layout: the whole protocol's wall time, and per task the wall time and simulator calls of
each method as recorded in evaluate.json (optimisation + fabrication + trajectory re-optimisation +
executions), plus the oracle's and random search's own search time at --budget calls. The
machine is shared, so rerun on a quiet one before quoting a figure. Without a shipped model and
without --model, a randomly initialised Tool-Net is timed (its weights do not change the cost).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import torch

from toolstudio.evaluate.protocol import EvaluateConfig, evaluate_layout
from toolstudio.layout import Layout
from toolstudio.model import ToolNet
from toolstudio.optimize.variants import VARIANTS, variant_of
from toolstudio.run import RunSettings

LAYOUTS = Path(__file__).resolve().parents[1] / "layouts"


def _model(path: str | None):
    from toolstudio.checkpoint import load_model, shipped_model_path

    if path or shipped_model_path().exists():
        model, _ = load_model(path)
        return model, path or "shipped default"
    torch.manual_seed(0)
    return ToolNet().eval(), "random weights"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--layouts", default="push-lateral,pull-hook")
    p.add_argument("--variant", choices=("toolstudio", "paper", "both"), default="toolstudio")
    p.add_argument("--random-tools", type=int, default=4)
    p.add_argument("--trials", type=int, default=5)
    p.add_argument("--budget", type=int, default=400)
    p.add_argument("--batch", type=int, default=None)
    p.add_argument("--iters", type=int, default=50)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--model")
    p.add_argument("--out", help="keep the evaluation directories here (default: a temp dir)")
    args = p.parse_args()
    model, model_name = _model(args.model)
    variants = VARIANTS if args.variant == "both" else (variant_of(args.variant).name,)
    cfg = EvaluateConfig(
        random_tools=args.random_tools,
        trials=args.trials,
        variants=variants,
        run=RunSettings(batch=args.batch, iters=args.iters, seed=args.seed, device="cpu"),
        oracle_budget=args.budget,
    )
    root = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="bench-evaluate-"))
    results = []
    for name in args.layouts.split(","):
        layout = Layout.load(LAYOUTS / f"{name}.toml")
        t0 = time.perf_counter()
        doc = evaluate_layout(model, layout, cfg, root / name, model_name)
        wall = time.perf_counter() - t0
        tasks = []
        for t in doc["tasks"]:
            per = {f"optimized:{v}": t["variants"][v] for v in variants}
            per |= {f"random:{e['label']}": e for e in t["random"]}
            per |= {k: t[k] for k in ("oracle", "random_search") if k in t}
            tasks.append(
                {
                    "task": t["name"],
                    "methods": {
                        k: {
                            "wall_s": round(e["wall_s"], 3),
                            "sim_calls": e["sim_calls"],
                            "mean_chamfer": round(e["mean"], 1),
                        }
                        for k, e in per.items()
                    },
                    "oracle_search_s": round(t["oracle"]["search"]["wall_s"], 3)
                    if "oracle" in t
                    else None,
                    "random_search_s": round(t["random_search"]["search"]["wall_s"], 3)
                    if "random_search" in t
                    else None,
                }
            )
        results.append(
            {
                "layout": name,
                "wall_s": round(wall, 2),
                "per_task_s": round(wall / len(tasks), 2),
                "tasks": tasks,
            }
        )
    print(
        json.dumps(
            {
                "benchmark": "evaluate",
                "model": model_name,
                "config": {
                    "variants": variants,
                    "random_tools": args.random_tools,
                    "trials": args.trials,
                    "oracle_budget": args.budget,
                    "batch": args.batch,
                    "iters": args.iters,
                },
                "machine": {
                    "cpus": os.cpu_count(),
                    "load_avg": os.getloadavg(),
                    "python": sys.version.split()[0],
                    "platform": platform.platform(),
                    "torch": torch.__version__,
                },
                "results": results,
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
