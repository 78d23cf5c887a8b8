"""Executed comparison: the paper's optimiser vs toolstudio's vs random tools, in the simulator.

    nice python benchmarks/optimize_executed.py [--seeds 0,1] [--trials 5] [--model PATH]
                                                [--tasks all|shipped|unseen] [--iters 50]

For every task and seed it runs, then executes with `execute_task` (5 perturbed trials):
- paper: `--variant paper --mode both` (B = 10, 50 iterations), the pixels fabricated into a wire
  (`toolstudio.fabricate.image_to_wire`), then the trajectory re-optimised for that wire (paper
  variant, mode trajectory) as in the paper's evaluation;
- toolstudio: the default variant, mode both (its candidates are wires: executed as they are);
- toolstudio-model-only: the same with `verify = 0` (no simulator check: the model alone);
- random: 4 random tools of the collection distribution, each with its trajectory optimised
  (paper variant, mode trajectory); "best of 4" is the one with the lowest executed mean.

Tasks: the shipped layouts, plus "unseen" tasks drawn with a seed the optimiser was never tuned
on; each is labelled by how often random tool + contact-aware trajectory pairs succeed in the
simulator (≥ 2 %: "push", below: "shape"; tasks where no pair of the probe succeeds are labelled
"shape?" — achievability unproven). Success = executed d_chamfer < 100 px. JSON on stdout.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from toolstudio.config import DEFAULT_RIG, RigConfig
from toolstudio.evaluate.reproduce import layout_file
from toolstudio.execute import SUCCESS_CHAMFER, Perturbation, execute_task
from toolstudio.layout import Layout, Task
from toolstudio.optimize.chain import random_chain
from toolstudio.optimize.geometry_checks import ToolShape, penalties
from toolstudio.optimize.optimizer import OptimizeConfig, Problem, optimize
from toolstudio.optimize.reach import check_task
from toolstudio.optimize.trajectory import random_trajectories
from toolstudio.rig.sim import SimRig
from toolstudio.wire import Wire, random_wire

SHIPPED = ("push-lateral", "push-far", "pull-hook", "push-away", "reversed-pushes")


def unseen_tasks(rig: RigConfig, n: int, seed: int = 12345) -> list[Layout]:
    """Reachable sideways-and-back tasks at random places (drawn, never hand-picked)."""
    rng = np.random.default_rng(seed)
    out: list[Layout] = []
    while len(out) < n:
        start = np.array([rng.uniform(-0.12, 0.12), rng.uniform(0.34, 0.46)])
        ang = rng.uniform(0, 2 * np.pi)
        dist = rng.uniform(0.08, 0.15)
        target = start + dist * np.array([np.cos(ang), np.sin(ang)])
        data = {
            "name": f"unseen-{len(out)}",
            "task": [
                {"name": "a", "start": start.round(3).tolist(), "target": target.round(3).tolist()}
            ],
        }
        try:
            layout = Layout.from_dict(data, rig)
        except ValueError:
            continue
        if check_task(rig, layout.tasks[0]).reachable:
            out.append(layout)
    return out


def probe(rig: RigConfig, task: Task, wires: int = 150, per_wire: int = 4, seed: int = 99) -> float:
    """Fraction of random wire + contact-aware trajectory pairs that succeed (nominal run)."""
    rng = np.random.default_rng(seed)
    sim = SimRig(rig)
    hits = n = 0
    for _ in range(wires):
        w = random_chain(rng, rig).wire(rig)
        u = random_trajectories(rng, rig, (100,))
        pen, _, _ = penalties(ToolShape(rig, wire=w), u, np.asarray(task.start), True, 0.003, 1.0)
        for uu in u[pen == 0][:per_wire]:
            ex = execute_task(
                rig, w, uu[:2], uu[2:], task, 1, perturbation=Perturbation(0, 0), rig=sim
            )
            hits += int(ex.chamfers[0] < SUCCESS_CHAMFER)
            n += 1
    return hits / max(n, 1)


def execute(problem: Problem, wire: Wire | None, u: np.ndarray, trials: int) -> dict:
    """Executed figures of one tool over all tasks of a layout (mean over tasks and trials)."""
    rig = SimRig(problem.rig)
    per_task = []
    for k, task in enumerate(problem.tasks):
        if wire is None:  # fabrication failed: nothing to attach, the object is not moved
            from toolstudio.imaging import chamfer

            c = chamfer(problem.images.s_current[k], problem.images.s_target[k])
            per_task.append({"mean": c, "success": 0.0, "infeasible": 0, "trials": [c] * trials})
            continue
        n = u.shape[-1] // 2
        ex = execute_task(problem.rig, wire, u[k, :n], u[k, n:], task, trials, seed=0, rig=rig)
        per_task.append(ex.summary())
    return {
        "mean": float(np.mean([t["mean"] for t in per_task])),
        "success": float(np.mean([t["success"] for t in per_task])),
        "infeasible": int(sum(t["infeasible"] for t in per_task)),
        "per_task": [round(t["mean"], 1) for t in per_task],
    }


def fabricate(tool: np.ndarray, rig: RigConfig) -> tuple[Wire | None, str]:
    try:
        from toolstudio.fabricate.pipeline import image_to_wire
    except ImportError:
        return None, "no toolstudio.fabricate.pipeline.image_to_wire"
    try:
        wire, report = image_to_wire(tool, rig)
    except ValueError as exc:
        return None, f"fabrication failed: {exc}"
    return wire, str(getattr(report, "fidelity_chamfer", ""))


def run_task(
    model, layout: Layout, seed: int, trials: int, iters: int, keep_object: float = 0.1
) -> dict:
    problem = Problem.from_layout(layout)
    rig = layout.rig
    out: dict = {}
    t0 = time.perf_counter()
    paper = optimize(model, problem, OptimizeConfig(variant="paper", iters=iters, seed=seed))
    wire, note = fabricate(paper.tool, rig)
    u = paper.u
    if wire is not None:
        cfg = OptimizeConfig(mode="trajectory", variant="paper", iters=iters, seed=seed)
        u = optimize(model, problem, cfg, tool=wire).u
    out["paper"] = execute(problem, wire, u, trials) | {
        "fabrication": note,
        "s": time.perf_counter() - t0,
    }
    for name, verify in (("toolstudio", OptimizeConfig.verify), ("toolstudio-model-only", 0)):
        t0 = time.perf_counter()
        cfg = OptimizeConfig(iters=iters, seed=seed, verify=verify, keep_object=keep_object)
        sol = optimize(model, problem, cfg)
        out[name] = execute(problem, sol.wire, sol.u, trials) | {
            "s": time.perf_counter() - t0,
            "sim_checks": sol.stats.get("executions", 0),
            "infeasible_fraction": sol.stats.get("infeasible_fraction"),
        }
    rng = np.random.default_rng([seed, 4])
    randoms = []
    t0 = time.perf_counter()
    for _ in range(4):
        w = random_wire(rng, rig)
        cfg = OptimizeConfig(mode="trajectory", variant="paper", iters=iters, seed=seed)
        randoms.append(execute(problem, w, optimize(model, problem, cfg, tool=w).u, trials))
    best = min(randoms, key=lambda r: r["mean"])
    out["random-best-of-4"] = best | {"s": time.perf_counter() - t0}
    out["random-any-success"] = float(np.mean([r["success"] for r in randoms]))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0,1")
    ap.add_argument("--trials", type=int, default=5)
    ap.add_argument("--iters", type=int, default=50)
    ap.add_argument("--model", help="checkpoint, or several comma-separated: their ensemble")
    ap.add_argument("--tasks", choices=("all", "shipped", "unseen"), default="all")
    ap.add_argument("--unseen", type=int, default=6)
    ap.add_argument("--keep-object", type=float, default=OptimizeConfig.keep_object)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    from toolstudio.checkpoint import load_model

    if args.model and "," in args.model:  # an ensemble: mean prediction of the models
        from toolstudio.optimize.ensemble import load_ensemble

        model, model_name = load_ensemble(args.model.split(","), rig=DEFAULT_RIG), args.model
    else:
        model, info = load_model(args.model, rig=DEFAULT_RIG)
        model_name = str(info.path)
    layouts: list[Layout] = []
    if args.tasks in ("all", "shipped"):
        layouts += [Layout.load(layout_file(Path("layouts"), n)) for n in SHIPPED]
    if args.tasks in ("all", "unseen"):
        layouts += unseen_tasks(DEFAULT_RIG, args.unseen)
    rows = []
    for layout in layouts:
        rate = float(np.mean([probe(layout.rig, t) for t in layout.tasks]))
        kind = "push" if rate >= 0.02 else ("shape" if rate > 0 else "shape?")
        for seed in (int(s) for s in args.seeds.split(",")):
            res = run_task(model, layout, seed, args.trials, args.iters, args.keep_object)
            row = {
                "layout": layout.name,
                "tasks": [replace(t).__dict__ for t in layout.tasks],
                "kind": kind,
                "random_pair_success": rate,
                "seed": seed,
                **res,
            }
            rows.append(row)
            brief = {
                k: (round(v["mean"], 1), v["success"])
                for k, v in res.items()
                if isinstance(v, dict)
            }
            print(
                json.dumps({"layout": layout.name, "seed": seed, "kind": kind, **brief}),
                file=sys.stderr,
            )
    methods = ("paper", "toolstudio", "toolstudio-model-only", "random-best-of-4")
    summary = {}
    for kind in ("push", "shape", "shape?"):
        sel = [r for r in rows if r["kind"] == kind]
        if not sel:
            continue
        s = {
            m: {
                "success": float(np.mean([r[m]["success"] for r in sel])),
                "mean_chamfer": float(np.mean([r[m]["mean"] for r in sel])),
                "infeasible_trials": int(sum(r[m]["infeasible"] for r in sel)),
            }
            for m in methods
        }
        for m in ("paper", "toolstudio", "toolstudio-model-only"):
            s[m]["beats_best_of_4"] = float(
                np.mean([r[m]["mean"] < r["random-best-of-4"]["mean"] for r in sel])
            )
        summary[kind] = {"runs": len(sel), **s}
    print(
        json.dumps(
            {
                "benchmark": "optimize_executed",
                "model": model_name,
                "success_chamfer": SUCCESS_CHAMFER,
                "summary": summary,
                "rows": rows,
            },
            indent=1,
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
