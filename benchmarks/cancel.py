"""How long a Cancel takes to end an optimisation at a large batch (JSON on stdout).

A real optimisation (an untrained seeded ToolNet: speed does not depend on the weights) is
cancelled the way the studio does it: another thread sets an event halfway through an
iteration (`--at` × the second iteration's duration after iteration 2 ends), and the optimiser's
`should_stop` reads it. Reported: seconds from the set to `optimize` returning, and the
iteration's own length for comparison (what a cancel seen only between iterations waits for).
The toolstudio variant runs with `--verify 0 --rounds 1` by default: its simulator check of the
answer, which still runs after a cancel, is measured separately with `--verify 12`.
`--written` runs it as the studio does (`run_layout`, fabrication included) and reports the
seconds from the cancel to the answer written, result directory and all.

    nice python benchmarks/cancel.py [--variant toolstudio] [--batch 4096] [--at 0.5] [--written]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import threading
import time
from pathlib import Path

import torch

from toolstudio.layout import Layout
from toolstudio.model import ToolNet
from toolstudio.optimize.optimizer import OptimizeConfig, Problem, optimize
from toolstudio.optimize.state import IterationState
from toolstudio.run import RunSettings, run_layout


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variant", default="toolstudio", choices=["toolstudio", "paper"])
    ap.add_argument("--batch", type=int, default=4096)
    ap.add_argument("--at", type=float, default=0.5, help="fraction of an iteration to wait")
    ap.add_argument("--verify", type=int, default=0)
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--written", action="store_true", help="through run_layout, as the studio")
    args = ap.parse_args()

    layout = Layout.from_dict(
        {"name": "cancel", "task": [{"name": "a", "start": [0.10, 0.40], "target": [0.0, 0.30]}]}
    )
    problem = Problem.from_layout(layout)
    torch.manual_seed(0)
    model = ToolNet()
    cfg = OptimizeConfig(
        variant=args.variant, batch=args.batch, iters=50, verify=args.verify, rounds=args.rounds
    )
    cancel = threading.Event()
    ends: list[float] = []
    set_at: list[float] = []

    def on_iteration(state: IterationState) -> bool:
        ends.append(time.perf_counter())
        if state.iteration == 2 and not cancel.is_set():  # iteration 2 ended: cancel mid-3
            wait = args.at * (ends[-1] - ends[-2])

            def later() -> None:
                time.sleep(wait)
                set_at.append(time.perf_counter())
                cancel.set()

            threading.Thread(target=later, daemon=True).start()
        return False

    t0 = time.perf_counter()
    if args.written:
        with tempfile.TemporaryDirectory() as tmp:
            settings = RunSettings(
                variant=args.variant,
                batch=args.batch,
                iters=50,
                verify=args.verify,
                rounds=args.rounds,
            )
            sol = run_layout(
                layout,
                settings,
                Path(tmp) / "run",
                model=model,
                name="untrained",
                on_iteration=on_iteration,
                should_stop=cancel.is_set,
                fabricate=True,
                force=True,
            ).solution
            done = time.perf_counter()
    else:
        sol = optimize(model, problem, cfg, callback=on_iteration, should_stop=cancel.is_set)
        done = time.perf_counter()
    print(
        json.dumps(
            {
                "benchmark": "cancel",
                "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} "
                f"cpus, load {os.getloadavg()[0]:.2f}, torch threads {torch.get_num_threads()}",
                "variant": args.variant,
                "batch": args.batch,
                "verify": args.verify,
                "rounds": args.rounds,
                "iteration_s": round(ends[2] - ends[1], 3),
                "written": args.written,
                "cancel_to_return_s": round(done - set_at[0], 3) if set_at else None,
                "iterations_run": sol.stats.get("iterations_run"),
                "cancelled": sol.cancelled,
                "total_s": round(done - t0, 1),
            },
            indent=1,
        )
    )


if __name__ == "__main__":
    main()
