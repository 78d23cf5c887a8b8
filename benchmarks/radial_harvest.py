"""Radial moves without a task: a lever tried for the hard tier; prints one JSON object.

    python benchmarks/radial_harvest.py --out radial.npz [--tools 200] [--budget 300]
                                        [--seed 1] [--workers 1]
    toolstudio train --data recordings/sim-160.tsd --experience radial.npz \
        --init toolstudio/models/toolnet-default.pt --noise light --epochs 3 --lr 3e-4 --out M.pt
    python benchmarks/hard_moves.py --suite benchmarks/suites/hard-seed11.json --model M.pt

Random collection almost never moves the object towards or away from the arm base (21 of 7,200
kept moves of a 10× paper set, `benchmarks/hard_regime.py`), and 6 of the 8 development hard
tasks ask for exactly that. This draws random tools and random moves as collection does (steps
(a)–(f), same placement); a move that carries the object ≥ 2 cm radially is refined by a local
search (θ ± 6°, object ± 1 cm, 40 tries) towards more radial and less sideways travel, and every
executed move whose regime is "pull" or "push out" (`toolstudio.evaluate.regime`) is written,
with its tool, to an experience file, which `toolstudio train --experience` folds into a
training. No task is known to it, so by the hard tier's rules its executions are pre-training
data, not executions of a task. What it bought is in docs/evaluation.md ("The hard tier").
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import time
from pathlib import Path

import numpy as np
from harvest_io import print_report, refuse_existing

from toolstudio import paper
from toolstudio.collision import clearance
from toolstudio.config import DEFAULT_RIG as RIG
from toolstudio.data.collect import PATHOLOGICAL
from toolstudio.data.sampling import PlacementConfig, place_object, random_theta, random_theta_end
from toolstudio.evaluate.regime import Displacement, displacement
from toolstudio.geometry import task_frame
from toolstudio.optimize.experience_file import ExecutedMove, ExperienceFile
from toolstudio.rig.base import MoveRecord
from toolstudio.rig.sim import SimRig
from toolstudio.wire import random_wire

SEED_RADIAL = 0.02  # [m] radial travel of a random move that starts a local search
SEARCH_STEPS = 40
STEP_THETA = np.radians(6.0)
STEP_XY = 0.01  # [m]
RADIAL = ("pull", "push out")


def _execute(
    rig: SimRig, theta_start: np.ndarray, theta_end: np.ndarray, xy: np.ndarray
) -> tuple[MoveRecord, Displacement] | None:
    rig.take_events()
    rig.go_to(theta_start)
    if "overlap" in rig.place_object(xy):
        rig.take_events()
        return None
    rec = rig.move(theta_end, record=True)
    known = [p for p in rec.positions if p is not None]
    if any(e in PATHOLOGICAL for e in rec.events) or len(known) < 2:
        return None
    if not task_frame(RIG).contains(np.array(known)):
        return None  # left the view: collection discards these too
    return rec, displacement(RIG, known[0], known[-1])


def harvest(job: tuple[int, int, int, int, int]) -> dict:
    """Tools part, part + parts, … of `tools`, `budget` executions each."""
    part, parts, tools, budget, seed = job
    rig = SimRig(RIG, seed=seed * 1000 + part)
    lim = np.asarray(RIG.arm.theta_max)
    kept: list[tuple[np.ndarray, MoveRecord, str]] = []
    executions = 0
    for tool in range(part, tools, parts):
        rng = np.random.default_rng([seed, tool, 11])
        wire = random_wire(rng, RIG)
        rig.remove_object()
        rig.go_to(np.zeros(RIG.arm.n_joints))
        rig.attach_tool(wire)
        image = rig.tool_image()
        used = 0
        while used < budget:
            ts = random_theta(rng, RIG)
            te = random_theta_end(rng, RIG, ts)
            rig.go_to(ts)
            xy = place_object(rng, RIG, wire, ts, te, PlacementConfig())
            used += 1
            if xy is None:
                continue
            got = _execute(rig, ts, te, xy)
            if got is None or abs(got[1].radial) < SEED_RADIAL:
                continue
            if got[1].regime in RADIAL:
                kept.append((image, got[0], got[1].regime))
            sign = np.sign(got[1].radial)
            best = sign * got[1].radial - got[1].sideways
            for _ in range(SEARCH_STEPS):
                if used >= budget:
                    break
                ts2 = np.clip(ts + rng.normal(0, STEP_THETA, ts.shape), -lim, lim)
                te2 = np.clip(te + rng.normal(0, STEP_THETA, te.shape), -lim, lim)
                xy2 = xy + rng.normal(0, STEP_XY, 2)
                if np.abs(te2 - ts2).sum() <= paper.theta_thre:
                    continue
                if not task_frame(RIG).contains(xy2, margin=RIG.object.radius):
                    continue
                if clearance(RIG, wire, ts2, xy2) < PlacementConfig().min_clearance:
                    continue
                used += 1
                got = _execute(rig, ts2, te2, xy2)
                if got is None:
                    continue
                if got[1].regime in RADIAL:
                    kept.append((image, got[0], got[1].regime))
                score = sign * got[1].radial - got[1].sideways
                if score > best:
                    best, ts, te, xy = score, ts2, te2, xy2
        executions += used
    return {"kept": kept, "executions": executions}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True, help="experience file to write (.npz)")
    ap.add_argument("--tools", type=int, default=200)
    ap.add_argument("--budget", type=int, default=300, help="simulator executions per tool")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--workers", type=int, default=1)
    args = ap.parse_args(argv)
    if refuse_existing(args.out, "radial_harvest"):
        return 2
    t0 = time.perf_counter()
    jobs = [(p, args.workers, args.tools, args.budget, args.seed) for p in range(args.workers)]
    with mp.get_context("spawn").Pool(args.workers) as pool:
        parts = pool.map(harvest, jobs)
    kept = [m for p in parts for m in p["kept"]]
    moves = [ExecutedMove(image, rec, "radial harvest") for image, rec, _ in kept]
    ExperienceFile.open(args.out, RIG).append(
        moves, {"layout": "radial harvest (no task)", "tools": args.tools, "seed": args.seed}
    )
    regimes = [regime for _, _, regime in kept]
    print_report(
        {
            "out": str(args.out),
            "tools": args.tools,
            "executions": sum(p["executions"] for p in parts),
            "radial_moves": len(kept),
            "pulls": regimes.count("pull"),
            "pushes_out": regimes.count("push out"),
        },
        t0,
        args.workers,
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
