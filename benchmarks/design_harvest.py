"""Designed moves for pre-training: the oracle's best moves on practice tasks; prints JSON.

    python benchmarks/design_harvest.py --out design.npz [--tasks 160] [--budget 1500]
                                        [--keep 24] [--seed 100] [--workers 2]
    toolstudio train --data recordings/sim-160.tsd --experience design.npz \
        --init toolstudio/models/toolnet-default.pt --noise light --epochs 3 --lr 3e-4 --out M.pt
    python benchmarks/hard_moves.py --suite benchmarks/suites/hard-seed11.json --model M.pt

Why: the shipped model scores the hard tier's solutions (hooks that pull an object towards the
arm base, blades that push it out) as if the object stayed put, because random pushes almost
never make such moves (docs/evaluation.md, "The hard tier"). Fine-tuned on the neighbourhoods of
the eight development solutions it predicts all eight below 100 px, so the network can represent
them; trained on seven, it scores the eighth better (e.g. 524 → 132 px) but not yet well. What it
lacks is *many* designed moves. This makes them on practice tasks: tasks drawn as the hard tier
draws them (anywhere the reach check admits, `task_suite.draw_anywhere`) but on their own random
stream, never a suite's, so no exam task is among them; radial ones are kept always, others one
time in three, since sideways moves are what collection already covers. The oracle (CMA-ES in
the simulator, `--budget` calls) searches each; its `--keep` best distinct candidates that ended
closer to the target than doing nothing are executed once more, recorded frame by frame, and
written with their tools to an experience file that `toolstudio train --experience` folds in.
No exam task is known to it, so by the hard tier's rules these executions are pre-training data.
"""

from __future__ import annotations

import argparse
import functools
import multiprocessing as mp
import sys
import time
from pathlib import Path

import numpy as np
from harvest_io import print_report, refuse_existing
from numpy.typing import NDArray

from toolstudio.config import DEFAULT_RIG as RIG
from toolstudio.evaluate.oracle import OracleConfig, run_oracle
from toolstudio.evaluate.regime import displacement
from toolstudio.evaluate.sim_objective import do_nothing_chamfer
from toolstudio.evaluate.task_suite import SuiteConfig, draw_anywhere
from toolstudio.execute import Perturbation, execute_task
from toolstudio.imaging import SUCCESS_CHAMFER
from toolstudio.layout import Task
from toolstudio.optimize.experience_file import ExecutedMove, ExperienceFile
from toolstudio.rig.base import MoveRecord
from toolstudio.rig.sim import SimRig
from toolstudio.wire import Wire, rasterize

STREAM = 0xDE516  # practice tasks' random stream: the suites draw theirs with 0x4A2D
SIDEWAYS_KEPT = 1 / 3  # chance that a non-radial practice task is kept
DISTINCT = 0.05  # [rad] L∞ gap in u between two kept candidates of one wire
RECORD_SEED = 0x5EED  # the re-execution's perturbation seed: never an evaluation's


def practice_task(seed: int, index: int) -> Task:
    """Practice task `index`: the hard tier's draw, its own stream, radial ones preferred."""
    rng = np.random.default_rng([seed, STREAM, index])
    cfg = SuiteConfig(seed=seed)
    while True:
        task = draw_anywhere(rng, cfg, RIG)
        if task is None:
            continue
        regime = displacement(RIG, task.start, task.target).regime
        if regime in ("pull", "push out") or rng.uniform() < SIDEWAYS_KEPT:
            return Task(f"practice-{index}", task.start, task.target)


def _distinct(
    found: list[tuple[float, Wire, NDArray]], keep: int
) -> list[tuple[float, Wire, NDArray]]:
    picked: list[tuple[float, Wire, NDArray]] = []
    for cand in sorted(found, key=lambda c: c[0]):
        same = [p for p in picked if np.array_equal(p[1].points, cand[1].points)]
        if all(np.max(np.abs(cand[2] - p[2])) >= DISTINCT for p in same):
            picked.append(cand)
            if len(picked) == keep:
                break
    return picked


def _keep(moves: list, image: NDArray[np.uint8], record: MoveRecord) -> None:
    moves.append((image, record))


def harvest(job: tuple[int, int, int, int]) -> dict:
    """One practice task: the oracle's search, then its best distinct moves recorded."""
    seed, index, budget, keep = job
    task = practice_task(seed, index)
    nothing = do_nothing_chamfer(RIG, task)
    found: list[tuple[float, Wire, NDArray]] = []
    result = run_oracle(
        RIG,
        (task,),
        OracleConfig(budget=budget, seed=seed * 100_000 + index),
        on_call=lambda wire, u, value: found.append((value, wire, np.array(u))),
    )
    better = [c for c in found if c[0] < nothing]
    sim = SimRig(RIG)
    moves: list[tuple[NDArray[np.uint8], MoveRecord]] = []
    picked = _distinct(better, keep)
    for _, wire, u in picked:
        image = rasterize(wire, RIG)
        execute_task(
            RIG,
            wire,
            u[0, :2],
            u[0, 2:],
            task,
            trials=1,
            seed=RECORD_SEED + index,
            perturbation=Perturbation(),
            rig=sim,
            on_move=functools.partial(_keep, moves, image),
        )
    return {
        "task": task.name,
        "regime": displacement(RIG, task.start, task.target).regime,
        "do_nothing": round(nothing, 1),
        "best": round(result.best, 1),
        "moves": moves,
        "executions": result.calls + len(picked),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True, help="experience file to write (.npz)")
    ap.add_argument("--tasks", type=int, default=160, help="practice tasks")
    ap.add_argument("--budget", type=int, default=1500, help="oracle simulator calls per task")
    ap.add_argument("--keep", type=int, default=24, help="best distinct moves kept per task")
    ap.add_argument("--seed", type=int, default=100)
    ap.add_argument("--workers", type=int, default=1)
    args = ap.parse_args(argv)
    if refuse_existing(args.out, "design_harvest"):
        return 2
    if min(args.tasks, args.budget, args.keep, args.workers) < 1:
        print(
            "design_harvest: --tasks, --budget, --keep and --workers must be ≥ 1", file=sys.stderr
        )
        return 2
    t0 = time.perf_counter()
    jobs = [(args.seed, i, args.budget, args.keep) for i in range(args.tasks)]
    done: list[dict] = []
    with mp.get_context("spawn").Pool(args.workers) as pool:
        for got in pool.imap_unordered(harvest, jobs):
            done.append(got)
            print(
                f"{got['task']} ({got['regime']}): oracle {got['best']:.0f} px against "
                f"{got['do_nothing']:.0f} px for doing nothing, {len(got['moves'])} moves kept "
                f"[{len(done)}/{args.tasks}, {time.perf_counter() - t0:.0f} s]",
                file=sys.stderr,
                flush=True,
            )
    done.sort(key=lambda d: int(d["task"].split("-")[1]))
    moves = [ExecutedMove(img, rec, d["task"]) for d in done for img, rec in d["moves"]]
    ExperienceFile.open(args.out, RIG).append(
        moves,
        {"layout": "design harvest (practice tasks)", "tasks": args.tasks, "seed": args.seed},
    )
    best = np.array([d["best"] for d in done])
    print_report(
        {
            "out": str(args.out),
            "tasks": args.tasks,
            "budget": args.budget,
            "moves": len(moves),
            "executions": sum(d["executions"] for d in done),
            "oracle_success": int(np.sum(best < SUCCESS_CHAMFER)),
            "oracle_median_px": round(float(np.median(best)), 1),
            "regimes": {
                r: sum(d["regime"] == r for d in done)
                for r in ("pull", "push out", "sideways", "small")
            },
        },
        t0,
        args.workers,
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
