"""What `--ray` costs on top of the work: starting a cluster, a task's round trip, the model's trip.

Starts a local Ray cluster (or joins ADDRESS) and prints JSON: the seconds `ray.init` took, the
seconds per empty task through `RayPool.map` (N tasks, `--cpus` each, so the cluster's CPUs
run them side by side), and the seconds for a task that receives the shipped Tool-Net through
the object store (what every evaluate / suite task does once). With the CPU seconds a task's
real work takes, these give the cost model in docs/scale.md.

    python benchmarks/ray_overhead.py [--tasks 200] [--cpus 2] [--address HOST:PORT]
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import time

from toolstudio.checkpoint import load_model, shipped_model_path
from toolstudio.config import DEFAULT_RIG
from toolstudio.scale.ray_pool import LOCAL, RayPool, cluster


def _nothing(x: int) -> int:
    return x


def _model_size(x: int, model) -> int:
    return sum(p.numel() for p in model.parameters()) + x


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", type=int, default=200)
    ap.add_argument("--cpus", type=int, default=2, help="CPUs of the local cluster")
    ap.add_argument("--address", default=LOCAL)
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    with cluster(args.address, num_cpus=args.cpus) as ray:
        init_s = time.perf_counter() - t0
        pool = RayPool(ray, log=lambda _line: None)
        pool.map(_nothing, list(range(args.cpus)))  # the workers' start-up, once
        t1 = time.perf_counter()
        pool.map(_nothing, list(range(args.tasks)))
        per_task = (time.perf_counter() - t1) / args.tasks
        model = load_model(str(shipped_model_path()), rig=DEFAULT_RIG)[0]
        t2 = time.perf_counter()
        pool.map(functools.partial(_model_size, model=model), list(range(args.cpus)))
        model_s = time.perf_counter() - t2
        slots = pool.slots()
    print(
        json.dumps(
            {
                "ray_init_s": round(init_s, 2),
                "tasks": args.tasks,
                "slots": slots,
                "empty_task_s": round(per_task, 4),
                "empty_task_cpu_s": round(per_task * slots, 4),
                "model_to_workers_s": round(model_s, 3),
                "load_avg": os.getloadavg(),
            },
            indent=2,
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
