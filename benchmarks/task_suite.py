"""The optimiser's exam on unseen tasks: a seeded suite of shape, push and hard tasks, executed.

Builds a suite (`toolstudio.evaluate.task_suite`: random start → target pushes classified by
brute force in the simulator) or loads one, then runs the evaluation protocol on every task
(optimise, fabricate, re-optimise the trajectory, execute 5 perturbed trials; the same 4 random
tools with optimised trajectories) and prints JSON: per task and per kind, with the
project's targets:

- push tasks (many random tools can do them): the optimised, fabricated tool succeeds;
- shape tasks (random tools almost never do, a designed tool does): it beats the best of the 4
  random tools on ≥ 3 in 4 tasks and succeeds on ≥ half of them.

- hard tasks (anywhere in reach; only a long search in the simulator does them): it succeeds on
  ≥ 5 of 8 with ≤ 150 executions per task in the world and ≤ 90 s per task. Beside it: the
  oracle given the same number of executions, the large-budget oracle that admitted the task,
  the best of the 4 random tools, and the paper's variant.

A task "succeeds" by the run's one rule: its evaluation verdict is success (≥ 80 % of its
executed trials below 100 px, 4 of 5; `evaluate.document.task_verdict`; before the confirmation
round: at least half, 3 of 5). An
execution is every push in the world the optimiser asks for (its checks and closed-loop rounds,
the trajectory step's checks); the 5 trials that judge the answer are not counted.

    python benchmarks/task_suite.py [--seed 3] [--shape 8] [--push 4] [--hard 0] [--kind all]
                                    [--rounds 3] [--suite FILE.json] [--out DIR] [--model PATH]
                                    [--workers N] [--build-only] [--ray [ADDRESS]]
                                    [--world NAME|FILE]

--ray [ADDRESS] (a local Ray cluster, or the one at ADDRESS): each task's evaluation is one Ray
task, and the hard candidates are Ray tasks too (--workers of them ahead, default one per
cluster CPU); the numbers are those of the run without it.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

from toolstudio.checkpoint import load_model, shipped_model_path
from toolstudio.config import DEFAULT_RIG
from toolstudio.evaluate.protocol import EvaluateConfig, evaluate_layout
from toolstudio.evaluate.task_suite import (
    SuiteConfig,
    SuiteTask,
    build_suite,
    load_suite,
    oracle_success,
    save_suite,
)
from toolstudio.model import ToolNet
from toolstudio.optimize.variants import PAPER, VARIANTS
from toolstudio.run import RunSettings
from toolstudio.scale.ray_pool import (
    PoolError,
    RayPool,
    RayUnavailable,
    add_ray_arguments,
    ray_settings,
)
from toolstudio.world import load_world

HARD_TARGET = {"succeeds": 5 / 8, "executions": 150, "wall_s": 90.0}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=SuiteConfig.seed)
    ap.add_argument("--shape", type=int, default=SuiteConfig.shape)
    ap.add_argument("--push", type=int, default=SuiteConfig.push)
    ap.add_argument("--hard", type=int, default=SuiteConfig.hard, help="hard tasks wanted")
    ap.add_argument(
        "--kind",
        choices=("all", "shape", "push", "hard"),
        default="all",
        help="build only this kind (with --kind hard and no --hard: 8 hard tasks)",
    )
    ap.add_argument("--rounds", type=int, default=3, help="closed-loop rounds (1: loop off)")
    ap.add_argument(
        "--world", metavar="NAME|FILE", help="run every task in this world (docs/worlds.md)"
    )
    ap.add_argument(
        "--build-only", action="store_true", help="build and save the suite, evaluate nothing"
    )
    ap.add_argument("--suite", type=Path, help="a suite.json to run instead of building one")
    ap.add_argument("--out", type=Path)
    ap.add_argument("--model")
    ap.add_argument(
        "--workers", type=int, default=1, help="processes classifying hard candidates side by side"
    )
    add_ray_arguments(ap)
    args = ap.parse_args(argv)
    try:
        on_ray = ray_settings(args)
    except (ValueError, RayUnavailable) as exc:
        ap.error(str(exc))
    if on_ray is None:
        return run(args, None)
    with on_ray.pool() as pool:
        return run(args, pool)


def run(args: argparse.Namespace, pool: RayPool | None) -> int:
    """The suite built (hard candidates: --workers at a time) and evaluated, on `pool` if any."""
    out = args.out or Path(tempfile.mkdtemp(prefix="task-suite-"))
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    if args.suite:
        tasks, cfg = load_suite(args.suite)
    else:
        want = {"shape": args.shape, "push": args.push, "hard": args.hard}
        if args.kind != "all":
            want = {k: (v if k == args.kind else 0) for k, v in want.items()}
            want[args.kind] = want[args.kind] or 8
        cfg = SuiteConfig(seed=args.seed, **want)
        # The journal in --out keeps each verdict: the same command again resumes a stopped build.
        tasks = build_suite(
            DEFAULT_RIG,
            cfg,
            log=lambda m: print(m, file=sys.stderr, flush=True),
            journal=out / "suite.journal.jsonl",
            workers=args.workers if pool is None or args.workers > 1 else pool.slots(),
            ray=pool,
        )
        save_suite(tasks, cfg, out / "suite.json")
        if args.build_only:
            print(json.dumps({"suite_file": str(out / "suite.json"), "tasks": len(tasks)}))
            return 0
    build_s = time.perf_counter() - t0
    model_path = args.model or str(shipped_model_path())
    model = load_model(model_path, rig=DEFAULT_RIG)[0]
    world = None if args.world is None else load_world(args.world, DEFAULT_RIG)
    ecfg = EvaluateConfig(
        random_tools=4,
        trials=5,
        oracle_budget=0,
        run=RunSettings(seed=0, rounds=args.rounds, world=world, device="cpu"),
    )
    hard_cfg = replace(ecfg, variants=VARIANTS)
    # The paper variant's row uses its own shipped model, as `optimize --variant paper` does.
    paper_model = None
    if args.model is None:
        paper_path = shipped_model_path(PAPER.model)
        paper_model = (load_model(paper_path, rig=DEFAULT_RIG)[0], paper_path.name)
    row_of = functools.partial(
        task_row,
        model=model,
        paper_model=paper_model,
        model_name=Path(model_path).name,
        out=out,
        ecfg=ecfg,
        hard_cfg=hard_cfg,
    )
    if pool is None:
        rows = []
        for st in tasks:
            rows.append(row_of(st))
            print(json.dumps(rows[-1]), file=sys.stderr)
    else:
        try:
            rows = pool.map(row_of, tasks, [st.name for st in tasks])
        except PoolError as exc:
            print(f"task_suite: {exc}", file=sys.stderr)
            return 1
    summary = {}
    for kind in ("shape", "push", "hard"):
        k = [r for r in rows if r["kind"] == kind]
        summary[kind] = {
            "requested": getattr(cfg, kind),
            "tasks": len(k),
            "beats_random": sum(r["beats_random"] for r in k),
            "succeeds": sum(r["succeeds"] for r in k),
            "random_succeeds": sum(r["any_random_succeeds"] for r in k),
        }
    s, p = summary["shape"], summary["push"]
    # A kind with fewer tasks than asked for (or none) is no evidence: the target is then not met.
    s["target_met"] = bool(
        s["tasks"] >= max(s["requested"], 1)
        and s["beats_random"] >= 0.75 * s["tasks"]
        and s["succeeds"] >= s["tasks"] / 2
    )
    p["target_met"] = bool(p["tasks"] >= max(p["requested"], 1) and p["succeeds"] == p["tasks"])
    h = summary["hard"]
    hard_rows = [r for r in rows if r["kind"] == "hard"]
    h["max_executions"] = max((r["executions"] for r in hard_rows), default=None)
    h["max_optimize_wall_s"] = max((r["optimize_wall_s"] for r in hard_rows), default=None)
    h["target_met"] = bool(
        h["tasks"] >= max(h["requested"], 1)
        and h["succeeds"] >= HARD_TARGET["succeeds"] * h["tasks"]
        and h["max_executions"] <= HARD_TARGET["executions"]
        and h["max_optimize_wall_s"] <= HARD_TARGET["wall_s"]
    )
    print(
        json.dumps(
            {
                "suite_seed": cfg.seed,
                "suite_file": str(args.suite or out / "suite.json"),
                "rounds": args.rounds,
                "world": None if world is None else world.to_json(),
                "model": Path(model_path).name,
                "summary": summary,
                "tasks": rows,
                "suite_build_s": round(build_s, 1),
                "wall_s": round(time.perf_counter() - t0, 1),
                "out": str(out),
                "ray": None if pool is None else {"address": args.ray, "slots": pool.slots()},
                "load_avg": os.getloadavg(),
            },
            indent=2,
        )
    )
    return 0


def task_row(
    st: SuiteTask,
    *,
    model: ToolNet,
    paper_model: tuple[ToolNet, str] | None,
    model_name: str,
    out: Path,
    ecfg: EvaluateConfig,
    hard_cfg: EvaluateConfig,
) -> dict:
    """One suite task's evaluation and row (a Ray task with --ray: it depends on nothing else)."""
    t1 = time.perf_counter()
    doc = evaluate_layout(
        model,
        st.layout(DEFAULT_RIG),
        hard_cfg if st.kind == "hard" else ecfg,
        out / st.name,
        model_name,
        log=lambda _m: None,
        variant_models=None if paper_model is None else {"paper": paper_model},
    )
    t = doc["tasks"][0]
    opt, rand = t["optimized"], t["random"]
    executions = int(opt["sim_calls"]) - ecfg.trials
    extra = {}
    if st.kind == "hard":
        # The fair black-box rival: the oracle allowed exactly as many pushes as we used.
        rig = DEFAULT_RIG if ecfg.world is None else ecfg.world.rig
        same, same_chamfer, _ = oracle_success(rig, st.task, max(executions, 1), ecfg.seed)
        paper_row = t["variants"].get("paper")
        extra = {
            "oracle_same_executions": round(same_chamfer, 1),
            "oracle_same_executions_success": same,
            "oracle_large_budget": round(st.oracle_chamfer, 1),
            "paper": None if paper_row is None else round(paper_row["mean"], 1),
        }
    best_random = min(rand, key=lambda r: r["mean"])
    return {
        "name": st.name,
        "kind": st.kind,
        "start": st.start,
        "target": st.target,
        "p_random_tool": st.p_tool,
        "oracle": round(st.oracle_chamfer, 1),
        "optimized": round(opt["mean"], 1),
        "optimized_success": opt["success"],
        "best_random": round(best_random["mean"], 1),
        "best_random_success": best_random["success"],
        "any_random_succeeds": any(r["success"] >= 0.5 for r in rand),
        "beats_random": opt["mean"] < best_random["mean"],
        "succeeds": t["verdict"] == "success",
        "sim_calls": opt.get("sim_calls"),
        "executions": executions,
        "optimize_wall_s": round(float(opt["wall_s"]), 1),
        "wall_s": round(time.perf_counter() - t1, 1),
        **extra,
    }


if __name__ == "__main__":
    raise SystemExit(main())
