"""The model metric that tracks the hard-task bottleneck: predicted vs executed d_chamfer on
held-out successful hard moves (each hard suite task keeps the move the large-budget oracle found).

    python benchmarks/hard_moves.py --suite SUITE.json [--suite ...] [--model PATH ...]

Prints JSON: per model, every move's predicted and executed d_chamfer, and a summary (median
predicted, median executed, how many moves the model predicts to succeed). See docs/model.md.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

from toolstudio.checkpoint import load_model, shipped_model_path
from toolstudio.config import DEFAULT_RIG
from toolstudio.evaluate.move_metric import score_move, summarize
from toolstudio.evaluate.task_suite import load_suite


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--suite", type=Path, action="append", required=True)
    ap.add_argument("--model", action="append", help="checkpoint(s); default: the shipped model")
    args = ap.parse_args(argv)
    moves = []
    for path in args.suite:
        tasks, cfg = load_suite(path)
        moves += [(f"seed{cfg.seed}/{t.name}", t) for t in tasks if t.solution]
    out = {}
    for model_path in args.model or [str(shipped_model_path())]:
        model = load_model(model_path, rig=DEFAULT_RIG)[0]
        scores = [score_move(model, DEFAULT_RIG, t.task, t.solution, name) for name, t in moves]
        out[Path(model_path).name] = {
            "summary": summarize(scores),
            "moves": [
                {
                    "name": s.name,
                    "predicted": round(s.predicted, 1),
                    "executed": round(s.executed, 1),
                }
                for s in scores
            ],
        }
    print(json.dumps({"models": out, "load_avg": os.getloadavg()}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
