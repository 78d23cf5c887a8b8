"""Rerun the paper's experiments on the shipped layouts into one report (DIR/report.md).

Fig. "predict" (from a small dataset collected now), Samples 1–5 optimized tool only /
trajectory only / both (Fig. "optimize"), the best tool's transition over the iterations, Tasks
1–3 (+ a push away from the base and an out-of-reach pull) against random tools (a)–(d), the
oracle, random search and do-nothing, and the reversed tasks (a), (b) and both. --quick runs
tiny sizes (a smoke test: minutes, numbers not meaningful).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from toolstudio.cli import UserError, check_writable, number, writing
from toolstudio.limits import SEED


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, help="report directory")
    p.add_argument("--quick", action="store_true", help="tiny sizes for a smoke run")
    p.add_argument("--seed", type=number(SEED), default=0)
    p.add_argument("--model", help="Tool-Net checkpoint (default: the shipped model)")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto")


def run(args: argparse.Namespace) -> int:
    out = check_writable(Path(args.out), "--out", folder=True)
    with writing(out, "--out"):  # before any work: one run into --out at a time
        return _reproduce(args, out)


def _reproduce(args: argparse.Namespace, out: Path) -> int:
    from toolstudio.commands.optimize import _device, load_model_for
    from toolstudio.config import DEFAULT_RIG
    from toolstudio.evaluate.reproduce import ReproduceConfig, reproduce

    device = _device(args.device)
    cfg = ReproduceConfig.make(args.quick, args.seed, device)
    model, name = load_model_for(args.model, DEFAULT_RIG, device)
    try:
        path = reproduce(model, out, cfg, name, log=print)
    except ValueError as exc:
        raise UserError(str(exc)) from exc
    print(f"wrote {path}")
    return 0
