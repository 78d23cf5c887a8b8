"""A round-end check over the trial pool against one process, and what its moves cost (JSON).

The closed loop learns from every move its check executes; in the studio those trials run in
the trial pool's worker processes (`optimize.trial_pool`), which pickle each feasible trial's
move (`rig.base.MoveRecord`: θ, the 64×64 uint8 task image and the object's position at every
frame) back to the optimiser. This runs one real check per layout (the shipped model, the
studio's settings but one round, in this process) and measures its heard moves: frames per move,
pickled bytes per move and per frame, and the thread CPU time of pickling and unpickling one
(what the workers and the optimiser pay), beside the check's own CPU time per trial.

    nice python benchmarks/pool_moves.py [--layouts layouts/push-lateral.toml ...]
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import platform
import statistics
import time
from types import SimpleNamespace
from typing import Any

from toolstudio.layout import Layout
from toolstudio.optimize.check import CheckRun
from toolstudio.optimize.experience import Experience
from toolstudio.optimize.final_pick import FINALIST_TRIALS, VERIFY_TRIALS
from toolstudio.optimize.problem import Problem
from toolstudio.optimize.trial_pool import TrialPool
from toolstudio.rig.base import MoveRecord
from toolstudio.run import RunSettings, run_layout
from toolstudio.wire import rasterize


def _median(values: list[float], digits: int = 3) -> float:
    return round(statistics.median(values), digits)


def _moves(layout: Layout) -> tuple[list[MoveRecord], Any]:
    """The moves one round's check heard, and the answer (with its checked candidates)."""
    moves: list[MoveRecord] = []
    outcome = run_layout(layout, RunSettings(rounds=1), on_execution=lambda _i, m: moves.append(m))
    return moves, outcome.answer


def _check(problem: Problem, recs: list[Any], pool: TrialPool | None) -> tuple[float, float]:
    """The check's trials of `recs`, every move learned: wall and this thread's CPU seconds."""
    experience = Experience(seed=0)
    run = CheckRun(problem, 7919, experience.add, pool=pool)
    t0, c0 = time.perf_counter(), time.thread_time()
    run.trials_of(recs, VERIFY_TRIALS)
    run.trials_of(recs[:2], FINALIST_TRIALS, first=VERIFY_TRIALS)
    return time.perf_counter() - t0, time.thread_time() - c0


def _versus(layout: Layout, answer: Any, pool: TrialPool, repeats: int) -> dict:
    """The same check alternated, one process / the pool, `repeats` times each."""
    problem = Problem.from_layout(layout)
    recs = []
    for c in answer.checked:
        wire = c.chain.wire(problem.rig)
        recs.append(
            SimpleNamespace(
                member=SimpleNamespace(wire=wire, image=rasterize(wire, problem.rig)), u=c.u
            )
        )
    times: dict[str, list[tuple[float, float]]] = {"one_process": [], "pool": []}
    for _ in range(repeats):
        times["one_process"].append(_check(problem, recs, None))
        times["pool"].append(_check(problem, recs, pool))
    trials = (len(recs) * VERIFY_TRIALS + min(2, len(recs)) * FINALIST_TRIALS) * problem.n_tasks
    out: dict[str, Any] = {"candidates": len(recs), "trials": trials}
    for way, runs in times.items():
        out[way] = {
            "wall_s": _median([w for w, _ in runs]),
            "thread_cpu_s": _median([c for _, c in runs]),
            "wall_runs_s": [round(w, 3) for w, _ in runs],
        }
    return out


def measure(path: str, pool: TrialPool, repeats: int) -> dict:
    layout = Layout.load(path)
    moves, answer = _moves(layout)
    sizes, dump_ms, load_ms = [], [], []
    for move in moves:
        t0 = time.thread_time()
        blob = pickle.dumps(move, protocol=pickle.HIGHEST_PROTOCOL)
        t1 = time.thread_time()
        pickle.loads(blob)
        t2 = time.thread_time()
        sizes.append(len(blob))
        dump_ms.append((t1 - t0) * 1e3)
        load_ms.append((t2 - t1) * 1e3)
    frames = [len(m.images) for m in moves]
    return {
        "layout": path,
        "moves_heard": len(moves),
        "frames_per_move": {"min": min(frames), "median": _median(frames), "max": max(frames)},
        "bytes_per_move": {"median": int(statistics.median(sizes)), "max": max(sizes)},
        "bytes_per_frame": round(sum(sizes) / sum(frames), 1),
        "check_bytes": sum(sizes),
        "pickle_ms_per_move": _median(dump_ms),
        "unpickle_ms_per_move": _median(load_ms),
        "check": _versus(layout, answer, pool, repeats),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--layouts", nargs="+", default=["layouts/push-lateral.toml"])
    p.add_argument("--repeats", type=int, default=5)
    args = p.parse_args()
    load_before = os.getloadavg()
    pool = TrialPool(2)
    pool.start()  # loading beside the first run
    try:
        results = [measure(layout, pool, args.repeats) for layout in args.layouts]
    finally:
        pool.close()
    print(
        json.dumps(
            {
                "machine": f"{platform.machine()} {os.cpu_count()} CPUs",
                "load_before": [round(x, 2) for x in load_before],
                "load_after": [round(x, 2) for x in os.getloadavg()],
                "results": results,
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
