"""The reality-gap exam: answers made in worlds the model never saw, against answers made in the
simulator and carried over without adaptation.

    python benchmarks/worlds.py [--worlds all|slippery,heavy,...] [--seeds 0] [--fresh 20]
                                [--suites FILE.json ...] [--workers 2] [--out FILE.json]

For every shipped layout (the out-of-reach example left out), and every task of the given hard
suites, with each optimiser seed:
- *nominal*: the default optimiser in the simulator that trained the model (`run_layout`);
- for each world (`toolstudio/worlds/`): the nominal answer's made wire executed there on
  `--fresh` trials ("no adaptation"), and the default optimiser run *in* that world (its check,
  closed loop and confirmation execute there, as on a real rig), its made wire then executed on
  `--fresh` fresh trials there ("adapted"), with its verdict and executions.

A task succeeds on ≥ 60 % of its fresh trials (the calibration benchmark's bar); the verdict's
calibration in each world is read as in `benchmarks/calibration.py`. JSON on stdout.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from calibration import FRESH_SEED, ROOT, jobs, load_job_layout, publish

NOMINAL = "nominal"


def fresh_rates(layout, outcome, world, fresh: int, seed: int) -> list[float]:
    """The made wire of `outcome` on `fresh` trials per task in `world` (None: the simulator)."""
    from toolstudio.execute import Perturbation, Stream, execute_task
    from toolstudio.imaging import SUCCESS_CHAMFER
    from toolstudio.rig.backends import simulator
    from toolstudio.run.confirm import fabricate_solution
    from toolstudio.world import World

    made = fabricate_solution(outcome.solution, layout)
    if made.wire is None:
        return [0.0] * len(layout.tasks)
    rig = layout.rig if world is None else world.rig
    p = Perturbation() if world is None else world.perturbation
    sim = simulator(rig, World.engine_of(world))
    out = []
    for task, tr in zip(layout.tasks, outcome.result.tasks, strict=True):
        ex = execute_task(
            rig, made.wire, tr.theta_start, tr.theta_end, task, trials=fresh,
            seed=FRESH_SEED + seed, perturbation=p, rig=sim, stream=Stream.EXECUTE,
        )  # fmt: skip
        out.append(float(np.mean(ex.chamfers < SUCCESS_CHAMFER)))
    return out


def run_one(job: tuple[str, dict, int], worlds: list[str], fresh: int) -> dict:
    import torch

    from toolstudio.run import RunSettings, run_layout
    from toolstudio.world import load_world

    torch.set_num_threads(1)
    name, spec, seed = job
    layout = load_job_layout(spec)
    nominal = run_layout(layout, RunSettings(seed=seed, device="cpu"))
    row: dict = {
        "layout": name,
        "seed": seed,
        NOMINAL: {
            "verdict": str(nominal.result.verdict),
            "fresh": fresh_rates(layout, nominal, None, fresh, seed),
        },
    }
    for w in worlds:
        world = load_world(w, layout.rig)
        t0 = time.perf_counter()
        adapted = run_layout(layout, RunSettings(seed=seed, device="cpu", world=world))
        row[w] = {
            "carried_over": fresh_rates(layout, nominal, world, fresh, seed),
            "verdict": str(adapted.result.verdict),
            "stated": [t.success_rate for t in adapted.result.tasks],
            "fresh": fresh_rates(layout, adapted, world, fresh, seed),
            "executions": int(adapted.solution.stats.get("executions", 0)),
            "wall_s": round(time.perf_counter() - t0, 1),
        }
    return row


HOLDS = 0.6  # a task "succeeds" on this share of its fresh trials (as in calibration.py)


def ok(rates: list[float]) -> bool:
    return all(r >= HOLDS for r in rates)


def summarise(rows: list[dict], worlds: list[str]) -> dict:
    out = {
        NOMINAL: {
            "succeed": sum(ok(r[NOMINAL]["fresh"]) for r in rows),
            "called_success": sum(r[NOMINAL]["verdict"] == "success" for r in rows),
        }
    }
    for w in worlds:
        cells = [r[w] for r in rows]
        called = [c for c in cells if c["verdict"] == "success"]
        gaps = [
            abs(s - f) for c in cells for s, f in zip(c["stated"], c["fresh"], strict=True)
            if s is not None
        ]  # fmt: skip
        out[w] = {
            "adapted_succeed": sum(ok(c["fresh"]) for c in cells),
            "carried_over_succeed": sum(ok(c["carried_over"]) for c in cells),
            "called_success": len(called),
            "success_that_hold": sum(ok(c["fresh"]) for c in called),
            "mean_abs_gap": float(np.mean(gaps)) if gaps else None,
            "executions_max": max(c["executions"] for c in cells),
            "executions_mean": float(np.mean([c["executions"] for c in cells])),
        }
    return {"answers": len(rows), **out}


def main(argv: list[str] | None = None) -> int:
    import glob

    from toolstudio.world import shipped_worlds

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--worlds", default="all")
    p.add_argument("--seeds", default="0")
    p.add_argument("--fresh", type=int, default=20)
    p.add_argument("--suites", nargs="*", default=[])
    p.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args(argv)
    worlds = shipped_worlds() if args.worlds == "all" else args.worlds.split(",")
    layouts = sorted(glob.glob(str(ROOT / "layouts" / "*.toml")))
    todo = jobs(layouts, args.suites, [int(s) for s in args.seeds.split(",")])
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        futures = [pool.submit(run_one, job, worlds, args.fresh) for job in todo]
        rows = []
        for f in futures:
            rows.append(f.result())
            r = rows[-1]
            cells = ", ".join(f"{w} {r[w]['verdict']} {r[w]['fresh']}" for w in worlds)
            print(f"{r['layout']} seed {r['seed']}: nominal {r[NOMINAL]}; {cells}", file=sys.stderr)
    doc = {
        "benchmark": "worlds",
        "worlds": worlds,
        "fresh_trials": args.fresh,
        "wall_s": round(time.perf_counter() - t0, 1),
        "load_avg": os.getloadavg(),
        "summary": summarise(rows, worlds),
        "rows": rows,
    }
    publish(doc, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
