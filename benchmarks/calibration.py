"""Is the verdict calibrated? Optimisations judged by their confirmation, then executed afresh.

    python benchmarks/calibration.py [--seeds 0,1] [--fresh 20] [--workers 2] [--out FILE.json]
                                     [--layouts layouts/*.toml] [--suites benchmarks/suites/*.json]
                                     [--limit N]

For every shipped layout (the out-of-reach example left out: nothing is confirmed there) and
every task of the hard suites, with each optimiser seed, it runs the default optimiser through
the run service (`run_layout`: the check, the closed loop, the made wire and its confirmation
trials), then executes the made wire on `--fresh` trials per task from Execute's own random
stream (`execute.Stream.EXECUTE`, seed 10,000 + the optimiser seed): trials that neither chose
the answer nor decided its verdict, drawn from the same robust perturbation model, and as many
in the nominal world (`Perturbation.nominal()`: the simulator that trained the model). With
`--choose nominal` the check and the confirmation use the nominal world instead: the two runs
side by side say what robust choice costs (executions, nominal success) and what it buys. JSON
on stdout (and in --out), one row per answer and a summary against the targets:

- among answers called success, ≥ 90 % succeed on ≥ 60 % of the fresh trials (every task);
- mean |stated rate − fresh rate| ≤ 0.10 over every confirmed task;
- the Brier score of the stated rate against each fresh trial's outcome (stating 0.5: 0.25);
- a reliability table: bins of the stated rate, the fresh rate observed in each, with counts.
"""

from __future__ import annotations

import argparse
import glob
import itertools
import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
FRESH_SEED = 10_000  # + the optimiser seed: Execute's stream, never the check's or confirmation's
SKIP = {"reach-far"}  # out of reach on purpose: no confirmation to calibrate
BINS = (0.0, 0.5, 0.7, 0.8, 0.9, 1.0001)


def jobs(layouts: list[str], suites: list[str], seeds: list[int]) -> list[tuple[str, dict, int]]:
    from toolstudio.evaluate.task_suite import load_suite
    from toolstudio.layout import Layout

    out = []
    for path in layouts:
        layout = Layout.load(path)
        if layout.name not in SKIP:
            out += [(layout.name, {"path": path}, s) for s in seeds]
    for path in suites:
        tasks, _ = load_suite(Path(path))
        for i, t in enumerate(tasks):
            out += [(f"{Path(path).stem}/{t.name}", {"suite": path, "index": i}, s) for s in seeds]
    return out


def load_job_layout(spec: dict):
    """The layout of a job: a shipped layout file, or one task of a hard suite."""
    from toolstudio.config import DEFAULT_RIG
    from toolstudio.evaluate.task_suite import load_suite
    from toolstudio.layout import Layout

    if "path" in spec:
        return Layout.load(spec["path"])
    return load_suite(Path(spec["suite"]))[0][spec["index"]].layout(DEFAULT_RIG)


def run_one(job: tuple[str, dict, int], fresh: int, choose: str) -> dict:
    import torch

    from toolstudio.execute import Perturbation, Stream, execute_task
    from toolstudio.results import Confirmation
    from toolstudio.run import RunSettings, run_layout
    from toolstudio.run.confirm import fabricate_solution

    torch.set_num_threads(1)
    name, spec, seed = job
    layout = load_job_layout(spec)
    t0 = time.perf_counter()
    worlds = {"robust": Perturbation(), "nominal": Perturbation.nominal()}
    settings = RunSettings(seed=seed, device="cpu", perturbation=worlds[choose])
    outcome = run_layout(layout, settings)
    wall = time.perf_counter() - t0
    made = fabricate_solution(outcome.solution, layout)
    tasks = []
    for task, tr in zip(layout.tasks, outcome.result.tasks, strict=True):
        row: dict = {"task": task.name, "stated": tr.success_rate}
        for world, perturbation in worlds.items():  # "fresh": the robust world's trials
            if made.wire is None:
                continue
            ex = execute_task(
                layout.rig, made.wire, tr.theta_start, tr.theta_end, task, trials=fresh,
                seed=FRESH_SEED + seed, perturbation=perturbation, stream=Stream.EXECUTE,
            )  # fmt: skip
            c = Confirmation(tuple(float(v) for v in ex.chamfers))
            key = "fresh" if world == "robust" else "fresh_nominal"
            row |= {key: c.rate, f"{key}_successes": c.successes}
            row[f"{key}_text"] = c.describe("fresh trials")
        tasks.append(row)
    return {
        "layout": name,
        "seed": seed,
        "verdict": str(outcome.result.verdict),
        "verdict_text": outcome.result.sentence,
        "executions": int(outcome.solution.stats.get("executions", 0)),
        # the wire a person bends against the one that was checked: fabrication changed it?
        "fabrication_source": None if made.report is None else made.report.source,
        "repaired": bool(made.report is not None and made.report.adjustments),
        "same_sha256": made.sha256 == outcome.result.wire_sha256,
        "optimize_wall_s": round(wall, 1),
        "chosen_in": choose,
        "tasks": tasks,
    }


def summarise(rows: list[dict], fresh: int) -> dict:
    confirmed = [t for r in rows for t in r["tasks"] if t["stated"] is not None and "fresh" in t]
    called = [r for r in rows if r["verdict"] == "success"]
    holds = [r for r in called if all(t.get("fresh", 0.0) >= 0.6 for t in r["tasks"])]
    gaps = [abs(t["stated"] - t["fresh"]) for t in confirmed]
    brier = [
        (t["stated"] - outcome) ** 2
        for t in confirmed
        for outcome in [1.0] * t["fresh_successes"] + [0.0] * (fresh - t["fresh_successes"])
    ]
    table = []
    for lo, hi in itertools.pairwise(BINS):
        inside = [t for t in confirmed if lo <= t["stated"] < hi]
        table.append(
            {
                "stated": f"{lo:.1f}–{min(hi, 1.0):.1f}",
                "tasks": len(inside),
                "mean_stated": round(float(np.mean([t["stated"] for t in inside])), 3) if inside else None,
                "fresh_rate": round(float(np.mean([t["fresh"] for t in inside])), 3) if inside else None,
            }
        )  # fmt: skip
    share = len(holds) / len(called) if called else None
    mean_gap = float(np.mean(gaps)) if gaps else None
    return {
        "answers": len(rows),
        "repaired_answers": sum(r["repaired"] for r in rows),
        # success (every task ≥ 60 % of its fresh trials) in the robust and the nominal world
        "succeed_robust_world": sum(all(t.get("fresh", 0) >= 0.6 for t in r["tasks"]) for r in rows),
        "succeed_nominal_world": sum(
            all(t.get("fresh_nominal", 0) >= 0.6 for t in r["tasks"]) for r in rows
        ),
        "executions_mean": float(np.mean([r["executions"] for r in rows])) if rows else None,
        "called_success": len(called),
        "success_that_hold": len(holds),
        "share_holding": share,
        "target_share_holding": 0.9,
        "mean_abs_gap": mean_gap,
        "target_mean_abs_gap": 0.10,
        "brier": float(np.mean(brier)) if brier else None,
        "reliability": table,
        "verdicts": {v: sum(r["verdict"] == v for r in rows) for v in sorted({r["verdict"] for r in rows})},
        "meets_targets": bool(share is not None and share >= 0.9 and mean_gap is not None and mean_gap <= 0.10),
    }  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--seeds", default="0,1")
    p.add_argument("--fresh", type=int, default=20)
    p.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    p.add_argument(
        "--layouts", nargs="*", default=sorted(glob.glob(str(ROOT / "layouts" / "*.toml")))
    )
    p.add_argument(
        "--suites",
        nargs="*",
        default=sorted(glob.glob(str(ROOT / "benchmarks" / "suites" / "*.json"))),
    )
    p.add_argument(
        "--limit", type=int, default=0, help="only the first N optimisations (a smoke run)"
    )
    p.add_argument("--out", type=Path, default=None)
    p.add_argument(
        "--choose",
        choices=("robust", "nominal"),
        default="robust",
        help="the trial model the check and confirmation use (nominal: what robustness costs)",
    )
    args = p.parse_args(argv)  # fmt: skip
    seeds = [int(s) for s in args.seeds.split(",")]
    todo = jobs(args.layouts, args.suites, seeds)
    if args.limit:
        todo = todo[: args.limit]
    t0 = time.perf_counter()
    rows: list[dict] = []
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        futures = [pool.submit(run_one, job, args.fresh, args.choose) for job in todo]
        for f in futures:
            rows.append(f.result())
            r = rows[-1]
            print(f"{r['layout']} seed {r['seed']}: {r['verdict_text']}; fresh "
                  + ", ".join(t.get("fresh_text", "-") for t in r["tasks"]), file=sys.stderr)  # fmt: skip
    doc = {
        "benchmark": "calibration",
        "fresh_trials": args.fresh,
        "seeds": seeds,
        "wall_s": round(time.perf_counter() - t0, 1),
        "load_avg": os.getloadavg(),
        "summary": summarise(rows, args.fresh),
        "rows": rows,
    }
    publish(doc, args.out)
    return 0


def publish(doc: dict, out: Path | None) -> None:
    """The benchmark's JSON on stdout, and in `out` when given."""
    text = json.dumps(doc, indent=2)
    if out is not None:
        out.write_text(text)
    print(text)


if __name__ == "__main__":
    raise SystemExit(main())
