"""The reality-gap exam: answers made in worlds the model never saw, against answers made in the
simulator and carried over without adaptation, the oracle given as many executions, and answers
made in a simulator fitted to the world.

    python benchmarks/worlds.py [--worlds all|slippery,heavy,...] [--seeds 0] [--fresh 20]
                                [--suites FILE.json ...] [--layouts FILE.toml ...]
                                [--fitted] [--fit-probes 12] [--fitted-dir DIR] [--limit N]
                                [--workers 2] [--out FILE.json]

For every shipped layout (the out-of-reach example left out; `--layouts` picks others, none:
`--layouts` with no file) and every task of the given hard suites, with each optimiser seed:
- *nominal*: the default optimiser in the simulator that trained the model (`run_layout`);
- for each world (`toolstudio/worlds/`): the nominal answer's made wire executed there on
  `--fresh` trials ("carried over": no adaptation); the default optimiser run *in* that world
  (its check, closed loop and confirmation execute there, as on a real rig), its made wire then
  executed on `--fresh` fresh trials there ("adapted"), with its verdict and executions; and the
  oracle (`evaluate.oracle`, CMA-ES with the world in the loop) given as many executions in that
  world as the adapted optimiser used, its answer executed on the same fresh trials;
- with `--fitted`, for each pymunk world: `worldfit.fit_world` from `--fit-probes` pushes with
  the world standing in for the rig (once per world per run, written to `--fitted-dir`), the
  default optimiser run in the *fitted* world (as a person with a real rig would: they optimise
  in the fitted simulator), and its made wire judged on the fresh trials of the *true* world.

A task succeeds on ≥ 60 % of its fresh trials (the calibration benchmark's bar); the verdict's
calibration in each world (`calibration.summarise`: the share of success verdicts that hold,
mean |stated − fresh|, Brier, the reliability table) is given for the shipped layouts and for
each suite apart, beside the targets (success ≥ the nominal world's − 1 in 8, ≤ 150 executions
per task). JSON on stdout.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import calibration
from calibration import FRESH_SEED, ROOT, jobs, load_job_layout, publish

NOMINAL = "nominal"
HOLDS = 0.6  # a task "succeeds" on this share of its fresh trials (as in calibration.py)
TARGET_EXECUTIONS = 150  # per task (the issue on worlds)
TARGET_DROP = 1 / 8  # success may fall by one task in eight from the nominal world's


def judge(layout, wire, moves, world, fresh: int, seed: int) -> list[float]:
    """`wire` with each task's (θ_start, θ_end) of `moves` on `fresh` trials per task in `world`
    (None: the simulator), from Execute's stream: the fresh trials every method is judged on."""
    from toolstudio.execute import Perturbation, Stream, execute_task
    from toolstudio.imaging import SUCCESS_CHAMFER
    from toolstudio.rig.backends import simulator
    from toolstudio.world import World

    rig = layout.rig if world is None else world.rig
    p = Perturbation() if world is None else world.perturbation
    sim = simulator(rig, World.engine_of(world))
    out = []
    for task, (theta_start, theta_end) in zip(layout.tasks, moves, strict=True):
        ex = execute_task(
            rig, wire, theta_start, theta_end, task, trials=fresh,
            seed=FRESH_SEED + seed, perturbation=p, rig=sim, stream=Stream.EXECUTE,
        )  # fmt: skip
        out.append(float(np.mean(ex.chamfers < SUCCESS_CHAMFER)))
    sim.close()
    return out


def fresh_rates(layout, outcome, world, fresh: int, seed: int) -> list[float]:
    """The made wire of `outcome` on `fresh` trials per task in `world` (None: the simulator)."""
    from toolstudio.run.confirm import fabricate_solution

    made = fabricate_solution(outcome.solution, layout)
    if made.wire is None:
        return [0.0] * len(layout.tasks)
    moves = [(tr.theta_start, tr.theta_end) for tr in outcome.result.tasks]
    return judge(layout, made.wire, moves, world, fresh, seed)


def oracle_cell(layout, world, executions: int, fresh: int, seed: int) -> dict:
    """The oracle allowed `executions` simulator calls in `world` (its rig, trial model and
    hardware errors; pymunk, when the world's engine is another), judged on the fresh trials."""
    from toolstudio.evaluate.oracle import OracleConfig, run_oracle
    from toolstudio.execute import Perturbation

    rig = layout.rig if world is None else world.rig
    p = Perturbation() if world is None else world.perturbation
    budget = max(executions, 1)
    found = run_oracle(rig, layout.tasks, OracleConfig(budget=budget, seed=seed), perturbation=p)
    n = found.u.shape[1] // 2
    moves = [(u[:n], u[n:]) for u in found.u]
    return {"budget": budget, "fresh": judge(layout, found.wire, moves, world, fresh, seed)}


def optimised_cell(layout, seed: int, run_in, judged_in, fresh: int) -> dict:
    """The default optimiser run in world `run_in` (None: the simulator), its made wire judged on
    the fresh trials of `judged_in`; wall and CPU seconds of the whole cell."""
    from toolstudio.run import RunSettings, run_layout

    t0, c0 = time.perf_counter(), time.process_time()
    outcome = run_layout(layout, RunSettings(seed=seed, device="cpu", world=run_in))
    return {
        "verdict": str(outcome.result.verdict),
        "stated": [t.success_rate for t in outcome.result.tasks],
        "fresh": fresh_rates(layout, outcome, judged_in, fresh, seed),
        "executions": int(outcome.solution.stats.get("executions", 0)),
        "wall_s": round(time.perf_counter() - t0, 1),
        "cpu_s": round(time.process_time() - c0, 1),
        "_outcome": outcome,
    }


def run_one(job: tuple[str, dict, int], worlds: list[str], fresh: int, fitted: dict) -> dict:
    """One answer's row: nominal, then in each world adapted, carried over, the oracle beside,
    and (with `fitted`: world → fitted world file) the answer made in the fitted world."""
    import torch

    from toolstudio.world import load_world

    torch.set_num_threads(1)
    name, spec, seed = job
    layout = load_job_layout(spec)
    nominal = optimised_cell(layout, seed, None, None, fresh)
    answer = nominal.pop("_outcome")
    nominal["oracle"] = oracle_cell(layout, None, nominal["executions"], fresh, seed)
    row: dict = {"layout": name, "group": group_of(spec), "seed": seed, NOMINAL: nominal}
    for w in worlds:
        world = load_world(w, layout.rig)
        cell = optimised_cell(layout, seed, world, world, fresh)
        del cell["_outcome"]
        t0 = time.process_time()
        cell["carried_over"] = fresh_rates(layout, answer, world, fresh, seed)
        cell["oracle"] = oracle_cell(layout, world, cell["executions"], fresh, seed)
        cell["beside_cpu_s"] = round(time.process_time() - t0, 1)
        if w in fitted:
            made = optimised_cell(layout, seed, load_world(fitted[w], layout.rig), world, fresh)
            del made["_outcome"]
            cell["fitted"] = made
        row[w] = cell
    return row


def group_of(spec: dict) -> str:
    """The summary's group of a job: the shipped layouts, or its suite's file name."""
    return "layouts" if "path" in spec else Path(spec["suite"]).stem


def fit_one(world_name: str, probes: int, out_dir: Path) -> dict:
    """`fit-world` with `world_name` standing in for the rig: the fitted world file, its
    parameters beside the truth, and how close its pushes came to the stand-in's."""
    from toolstudio.config import DEFAULT_RIG
    from toolstudio.world import load_world
    from toolstudio.worldfit import (
        design_probes,
        fit_world,
        stand_in,
        true_value,
        with_shape,
        world_toml,
    )

    t0 = time.perf_counter()
    truth = load_world(world_name, DEFAULT_RIG)
    base = with_shape(DEFAULT_RIG, truth.rig.object.shape)
    found = design_probes(base, probes)
    fit = fit_world(base, found, stand_in(truth, found), f"fitted-{world_name}")
    path = out_dir / f"fitted-{world_name}.toml"
    path.write_text(world_toml(fit.world))
    return {
        "file": str(path),
        "probes": len(found),
        "fitted": fit.fitted,
        "truth": {k: true_value(truth, k) for k in fit.fitted},
        "cost_mm": round(fit.cost_m * 1000, 2),
        "nominal_cost_mm": round(fit.nominal_cost_m * 1000, 2),
        "replays": fit.evaluations,
        "wall_s": round(time.perf_counter() - t0, 1),
    }


def ok(rates: list[float]) -> bool:
    return all(r >= HOLDS for r in rates)


def calibration_of(cells: list[dict], fresh: int) -> dict:
    """The verdict's calibration over `cells` (one answer each), in calibration.py's terms."""
    rows = [
        {
            "verdict": c["verdict"],
            "executions": c["executions"],
            "repaired": False,
            "tasks": [
                {"stated": s, "fresh": f, "fresh_successes": round(f * fresh)}
                for s, f in zip(c["stated"], c["fresh"], strict=True)
            ],
        }
        for c in cells
    ]
    full = calibration.summarise(rows, fresh)
    keep = ("called_success", "success_that_hold", "share_holding", "mean_abs_gap", "brier")
    return {k: full[k] for k in (*keep, "reliability", "meets_targets")}


def cell_summary(cells: list[dict], fresh: int) -> dict:
    """Success, executions, CPU and calibration of one kind of answer over a group's rows."""
    executions = [c["executions"] for c in cells]
    return {
        "succeed": sum(ok(c["fresh"]) for c in cells),
        "executions_mean": float(np.mean(executions)),
        "executions_max": max(executions),
        "cpu_s_mean": float(np.mean([c["cpu_s"] for c in cells])),
        "calibration": calibration_of(cells, fresh),
    }


def world_summary(rows: list[dict], w: str, fresh: int, nominal_succeed: int) -> dict:
    cells = [r[w] for r in rows]
    out = cell_summary(cells, fresh)
    out |= {
        "carried_over_succeed": sum(ok(c["carried_over"]) for c in cells),
        "oracle_same_executions_succeed": sum(ok(c["oracle"]["fresh"]) for c in cells),
        "target_succeed": nominal_succeed - TARGET_DROP * len(rows),
        "target_executions_max": TARGET_EXECUTIONS,
    }
    out["meets_targets"] = bool(
        out["succeed"] >= out["target_succeed"]
        and out["executions_max"] <= TARGET_EXECUTIONS
        and out["calibration"]["meets_targets"]
    )
    fitted = [c["fitted"] for c in cells if "fitted" in c]
    if fitted:
        out["fitted"] = cell_summary(fitted, fresh)
    return out


def summarise(rows: list[dict], worlds: list[str], fresh: int) -> dict:
    """One summary per group (the shipped layouts, each suite) and for all rows together."""
    groups = {"all": rows} | {g: [r for r in rows if r["group"] == g] for g in _groups(rows)}
    out = {}
    for g, members in groups.items():
        nominal = cell_summary([r[NOMINAL] for r in members], fresh)
        nominal["oracle_same_executions_succeed"] = sum(
            ok(r[NOMINAL]["oracle"]["fresh"]) for r in members
        )
        out[g] = {"answers": len(members), NOMINAL: nominal} | {
            w: world_summary(members, w, fresh, nominal["succeed"]) for w in worlds
        }
    return out


def _groups(rows: list[dict]) -> list[str]:
    return sorted({r["group"] for r in rows})


def main(argv: list[str] | None = None) -> int:
    import glob

    from toolstudio.world import shipped_worlds

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--worlds", default="all")
    p.add_argument("--seeds", default="0")
    p.add_argument("--fresh", type=int, default=20)
    p.add_argument("--suites", nargs="*", default=[])
    p.add_argument(
        "--layouts", nargs="*", default=sorted(glob.glob(str(ROOT / "layouts" / "*.toml")))
    )
    p.add_argument("--limit", type=int, default=0, help="only the first N answers (a smoke run)")
    p.add_argument("--fitted", action="store_true", help="also optimise in a fitted world")
    p.add_argument("--fit-probes", type=int, default=12, help="fit-world's pushes (≤ 20)")
    p.add_argument("--fitted-dir", type=Path, default=None, help="where the fitted worlds go")
    p.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args(argv)
    worlds = shipped_worlds() if args.worlds == "all" else args.worlds.split(",")
    todo = jobs(args.layouts, args.suites, [int(s) for s in args.seeds.split(",")])
    todo = todo[: args.limit] if args.limit else todo
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        fits = fit_worlds(pool, worlds, args) if args.fitted else {}
        files = {w: f["file"] for w, f in fits.items()}
        futures = [pool.submit(run_one, job, worlds, args.fresh, files) for job in todo]
        rows = []
        for f in futures:
            rows.append(f.result())
            print(progress(rows[-1], worlds), file=sys.stderr)
    doc = {
        "benchmark": "worlds",
        "worlds": worlds,
        "fresh_trials": args.fresh,
        "wall_s": round(time.perf_counter() - t0, 1),
        "load_avg": os.getloadavg(),
        "fits": fits,
        "summary": summarise(rows, worlds, args.fresh),
        "rows": rows,
    }
    publish(doc, args.out)
    return 0


def fit_worlds(pool: ProcessPoolExecutor, worlds: list[str], args: argparse.Namespace) -> dict:
    """One fit per pymunk world of the run (MuJoCo's is not fitted: the fit searches pymunk)."""
    from toolstudio.config import DEFAULT_RIG
    from toolstudio.world import load_world

    out_dir = args.fitted_dir or Path(tempfile.mkdtemp(prefix="fitted-worlds-"))
    out_dir.mkdir(parents=True, exist_ok=True)
    fitted = [w for w in worlds if load_world(w, DEFAULT_RIG).engine == "pymunk"]
    futures = {w: pool.submit(fit_one, w, args.fit_probes, out_dir) for w in fitted}
    fits = {w: f.result() for w, f in futures.items()}
    for w, f in fits.items():
        print(f"fit {w}: {f['fitted']} (truth {f['truth']}), {f['cost_mm']} mm", file=sys.stderr)
    return fits


def progress(r: dict, worlds: list[str]) -> str:
    def rates(c: dict) -> str:
        extra = f" fitted {c['fitted']['fresh']}" if "fitted" in c else ""
        return f"{c['verdict']} {c['fresh']} oracle {c['oracle']['fresh']}{extra}"

    cells = "; ".join(f"{w} {rates(r[w])}" for w in worlds)
    return f"{r['layout']} seed {r['seed']}: nominal {rates(r[NOMINAL])}; {cells}"


if __name__ == "__main__":
    raise SystemExit(main())
