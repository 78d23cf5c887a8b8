"""What the hard tasks ask for, what the data shows and what the model gets right; prints JSON.

    python benchmarks/hard_regime.py --suite benchmarks/suites/hard-seed11.json \
        --data recordings/sim-10x.tsd [--model M.pt] [--unseen-from 200] [--samples 3000]

- per suite task: the move it asks for, split into radial (towards / away from the arm base)
  and sideways travel, and its regime (`toolstudio.evaluate.regime`);
- per dataset: the regimes of its kept moves (first to last frame), i.e. how much of each the
  model trained on such data was shown;
- per suite task with a kept solution (`--narrowness N`): how often that move still succeeds
  with θ_start and θ_end perturbed (sd 1° and 3°) and with the wire's pieces changed (sd 3 mm,
  bends and heading 15 mrad), N single trials each: whether a model could find it at all;
- per model: on changed samples of tools ≥ `--unseen-from` (tools a model trained on the first
  tools of the same seed never saw), the share predicted within SUCCESS_CHAMFER of the real end
  state and the median predicted against true object travel, by true travel in pixels, also
  for objects near the image's edges, where the hard tasks lie.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import numpy as np
import torch

from toolstudio.checkpoint import load_model, shipped_model_path
from toolstudio.config import DEFAULT_RIG
from toolstudio.data.dataset import Dataset
from toolstudio.evaluate.regime import displacement, regime_counts
from toolstudio.evaluate.task_suite import load_suite
from toolstudio.imaging import SUCCESS_CHAMFER, centroid_px
from toolstudio.training.scoring import binarize_prediction, predicted_chamfer

BUCKETS_PX = ((0, 3), (3, 7), (7, 13), (13, 1000))
EDGE_PX = 14  # an object centre this close to the left, right or top edge, or in the near field


def suite_regimes(path: Path) -> list[dict]:
    tasks, _ = load_suite(path)
    out = []
    for t in tasks:
        d = displacement(DEFAULT_RIG, t.start, t.target)
        out.append(
            {
                "name": t.name,
                "radial_m": round(d.radial, 3),
                "sideways_m": round(d.sideways, 3),
                "regime": d.regime,
            }
        )
    return out


def narrowness(path: Path, runs: int) -> list[dict]:
    """Success rate of each kept solution under small changes of its move and of its wire."""
    from toolstudio.execute import execute_task
    from toolstudio.optimize.chain import Chain, chain_from_wire
    from toolstudio.wire import Wire, WireError

    tasks, _ = load_suite(path)
    rng = np.random.default_rng(0)
    lim = np.asarray(DEFAULT_RIG.arm.theta_max)
    out = []
    for t in tasks:
        if not t.solution:
            continue
        task = t.layout(DEFAULT_RIG).tasks[0]
        wire = Wire.from_json(t.solution["wire"])
        ts, te = np.asarray(t.solution["theta_start"]), np.asarray(t.solution["theta_end"])

        def ok(w: Wire, a: np.ndarray, b: np.ndarray, k: int, task=task) -> bool:
            trial = execute_task(DEFAULT_RIG, w, a, b, task, trials=1, seed=k)
            return bool(trial.chamfers[0] < SUCCESS_CHAMFER)

        row: dict = {"name": t.name}
        for deg in (1, 3):
            sd = np.radians(deg)
            hits = [
                ok(
                    wire,
                    np.clip(ts + rng.normal(0, sd, 2), -lim, lim),
                    np.clip(te + rng.normal(0, sd, 2), -lim, lim),
                    k,
                )
                for k in range(runs)
            ]
            row[f"theta_sd_{deg}deg"] = round(float(np.mean(hits)), 2)
        chain, hits = chain_from_wire(wire, DEFAULT_RIG), []
        for k in range(runs):
            bent = Chain(
                chain.heading + rng.normal(0, 0.015),
                tuple(max(0.01, x + rng.normal(0, 0.003)) for x in chain.lengths),
                tuple(x + rng.normal(0, 0.015) for x in chain.turns),
            )
            try:
                hits.append(ok(bent.wire(DEFAULT_RIG), ts, te, k))
            except WireError:  # a change the rig's rules refuse counts as a miss
                hits.append(False)
        row["wire_sd_3mm"] = round(float(np.mean(hits)), 2)
        out.append(row)
    return out


def data_regimes(ds: Dataset) -> dict:
    moves = []
    for m in range(ds.n_moves):
        xy = ds.move(m).object_xy
        known = xy[~np.isnan(xy).any(axis=1)]
        if len(known) >= 2:
            moves.append(displacement(DEFAULT_RIG, known[0], known[-1]))
    return {"moves": len(moves), "regimes": regime_counts(moves)}


def _centroids(images: np.ndarray) -> np.ndarray:
    """(col, row) per image; NaN where nothing is white (an empty binarised prediction)."""
    return np.array([centroid_px(a) or (np.nan, np.nan) for a in images])


def push_accuracy(model: torch.nn.Module, ds: Dataset, unseen_from: int, n: int) -> dict:
    ids, changed = ds.sample_tool_ids(), ds.sample_changed()
    pool = np.flatnonzero((ids >= unseen_from) & changed)
    if len(pool) == 0:
        return {"samples": 0, "note": f"no changed samples of tools ≥ {unseen_from}"}
    idx = np.sort(np.random.default_rng(0).choice(pool, min(n, len(pool)), replace=False))
    b = ds.get(idx)
    with torch.no_grad():
        pred = np.concatenate(
            [
                model(
                    torch.from_numpy(b.s_initial[i : i + 250, None]).float(),
                    torch.from_numpy(b.t[i : i + 250, None]).float(),
                    torch.from_numpy(b.u[i : i + 250]),
                )[:, 0].numpy()
                for i in range(0, len(idx), 250)
            ]
        )
    s0, s1 = b.s_initial.astype(np.float32), b.s_final.astype(np.float32)
    chamfer = np.asarray(predicted_chamfer(pred, s0, s1), dtype=np.float64).reshape(-1)
    c0, c1 = _centroids(s0), _centroids(s1)
    cp = _centroids(np.asarray(binarize_prediction(pred, s0), dtype=np.float32))
    travel, predicted_travel = np.linalg.norm(c1 - c0, axis=1), np.linalg.norm(cp - c0, axis=1)
    size = s0.shape[-1]
    edge = (np.minimum(c0[:, 0], size - 1 - c0[:, 0]) < EDGE_PX) | (c0[:, 1] < EDGE_PX)
    edge |= c0[:, 1] > size - 1 - EDGE_PX
    rows = []
    for lo, hi in BUCKETS_PX:
        for where, mask in (("all", np.ones_like(edge)), ("edge", edge)):
            k = (travel >= lo) & (travel < hi) & mask
            if k.sum() == 0:
                continue
            rows.append(
                {
                    "travel_px": [lo, hi],
                    "where": where,
                    "samples": int(k.sum()),
                    "predicted_success": round(float(np.mean(chamfer[k] < SUCCESS_CHAMFER)), 3),
                    "median_true_travel_px": round(float(np.median(travel[k])), 1),
                    "median_predicted_travel_px": round(
                        float(np.nanmedian(predicted_travel[k])), 1
                    ),
                }
            )
    return {"samples": len(idx), "unseen_from_tool": unseen_from, "by_travel": rows}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--suite", type=Path, action="append", default=[])
    ap.add_argument("--data", type=Path, action="append", default=[])
    ap.add_argument("--model", action="append", help="checkpoint(s); default: the shipped model")
    ap.add_argument("--unseen-from", type=int, default=200)
    ap.add_argument("--samples", type=int, default=3000)
    ap.add_argument("--narrowness", type=int, default=0, metavar="N", help="runs per change")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    out: dict = {"suites": {}, "data": {}, "models": {}}
    for path in args.suite:
        out["suites"][str(path)] = suite_regimes(path)
        if args.narrowness:
            out.setdefault("narrowness", {})[str(path)] = narrowness(path, args.narrowness)
    datasets = [Dataset.open(p) for p in args.data]
    for ds in datasets:
        out["data"][str(ds.path)] = data_regimes(ds)
    for model_path in (args.model or [str(shipped_model_path())]) if datasets else []:
        model = load_model(model_path, rig=DEFAULT_RIG)[0].eval()
        out["models"][Path(model_path).name] = {
            str(ds.path): push_accuracy(model, ds, args.unseen_from, args.samples)
            for ds in datasets
        }
    out["load_avg"] = [round(x, 2) for x in os.getloadavg()]
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
