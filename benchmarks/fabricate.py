"""Fabrication speed and fidelity, printed as JSON.

    python benchmarks/fabricate.py [--per-family 8] [--seed 0] [--layout 6] [RESULT_DIR ...]

Random tools of every family are rasterised (as the connected toolstudio variant's tools look)
and, separately, put through the paper's tool noise (Algorithm 1, 30 + 30 pixels: a stand-in
for the paper variant's fragmented pixels), then traced. Per family and condition: seconds per
image, d_chamfer of the fabricated wire against the image (median, p90, share under the paper's
150 px), coverage, bends, and how far the wire is from the tool that made the image (Hausdorff,
mm). RESULT_DIRs of `toolstudio optimize` (e.g. one per variant on the same layout) are
fabricated and executed too, so both variants can be compared on what fabrication loses.
`layout`: random wires of every family (120–250 mm, traced back from their rasters), guides laid
out on a 220 × 220 and a 200 × 200 mm bed (seconds, how many fit whole / rotated / in pieces /
scaled) and their templates tiled on A4 and Letter (pages per template).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from toolstudio import paper
from toolstudio.config import DEFAULT_RIG
from toolstudio.fabricate import FabricationError, image_to_wire
from toolstudio.fabricate.rules import deviation
from toolstudio.noise import add_noise_to_tool
from toolstudio.wire import FAMILY_MIX, random_wire, rasterize


def families(per_family: int, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    out: dict = {}
    for family in FAMILY_MIX:
        for noisy in (False, True):
            rows, errors, seconds = [], 0, []
            for _ in range(per_family):
                wire = random_wire(rng, DEFAULT_RIG, family)
                image = rasterize(wire, DEFAULT_RIG)
                if noisy:
                    image = add_noise_to_tool(image, rng)
                t0 = time.perf_counter()
                try:
                    fab, report = image_to_wire(image, DEFAULT_RIG)
                except FabricationError:
                    errors += 1
                    continue
                finally:
                    seconds.append(time.perf_counter() - t0)
                rows.append(
                    (
                        report.fidelity_chamfer,
                        report.coverage,
                        report.bends,
                        deviation(fab.points, wire.points) * 1000,
                    )
                )
            a = np.array(rows) if rows else np.zeros((0, 4))
            out[f"{family}/{'noisy' if noisy else 'clean'}"] = {
                "images": per_family,
                "refused": errors,
                "seconds_per_image": float(np.mean(seconds)),
                "chamfer_median": float(np.median(a[:, 0])) if len(a) else None,
                "chamfer_p90": float(np.percentile(a[:, 0], 90)) if len(a) else None,
                "accepted": float(np.mean(a[:, 0] < paper.d_chamfer_same_tool)) if len(a) else None,
                "coverage_mean": float(a[:, 1].mean()) if len(a) else None,
                "bends_mean": float(a[:, 2].mean()) if len(a) else None,
                "deviation_mm_median": float(np.median(a[:, 3])) if len(a) else None,
            }
    return out


def layouts(per_family: int, seed: int) -> dict:
    from toolstudio.fabricate import BendPlan, lay_out
    from toolstudio.fabricate.bed_layout import Bed
    from toolstudio.fabricate.guide_mesh import build_guide
    from toolstudio.fabricate.template_svg import template_pages

    rng = np.random.default_rng(seed)
    plans = []
    for family in FAMILY_MIX:
        for _ in range(per_family):
            wire = random_wire(rng, DEFAULT_RIG, family)
            try:
                plans.append(image_to_wire(rasterize(wire, DEFAULT_RIG), DEFAULT_RIG)[1].plan)
            except FabricationError:
                continue
    out: dict = {"wires": len(plans)}
    guides = [build_guide(BendPlan(p.points, p.rules)) for p in plans]
    out["guide_extent_mm_max"] = float(max(max(g.mesh.extents[:2]) for g in guides))
    for bed in (Bed(), Bed(200, 200)):
        kinds = {"as_designed": 0, "rotated": 0, "pieces": 0, "scaled": 0}
        seconds = []
        for guide in guides:
            t0 = time.perf_counter()
            layout = lay_out(guide, bed)
            seconds.append(time.perf_counter() - t0)
            if layout.scale < 1:
                kinds["scaled"] += 1
            elif len(layout.pieces) > 1:
                kinds["pieces"] += 1
            else:
                kinds["rotated" if layout.pieces[0].rotation_deg else "as_designed"] += 1
        out[f"bed_{bed.width:g}x{bed.depth:g}"] = kinds | {
            "seconds_mean": float(np.mean(seconds)),
            "seconds_max": float(np.max(seconds)),
        }
    for sheet in ("a4", "letter"):
        pages = [len(template_pages(p, paper=sheet)) for p in plans]
        out[f"pages_{sheet}"] = {"mean": float(np.mean(pages)), "max": int(np.max(pages))}
    return out


def results(dirs: list[str], trials: int, seed: int) -> dict:
    from toolstudio.execution_record import execute_result

    out = {}
    for d in dirs:
        t0 = time.perf_counter()
        try:
            ex = execute_result(d, trials=trials, seed=seed)
        except (FabricationError, ValueError) as exc:
            out[d] = {"error": str(exc)}
            continue
        out[d] = {
            "variant": ex["variant"],
            "fidelity_chamfer": ex["wire"].get("fidelity_chamfer"),
            "wire_source": ex["wire"]["source"],
            "executed_chamfer_mean": ex["mean_chamfer"],
            "success_rate": ex["success_rate"],
            "infeasible": ex["infeasible"],
            "seconds": time.perf_counter() - t0,
        }
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("results", nargs="*", metavar="RESULT_DIR")
    parser.add_argument("--per-family", type=int, default=8)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--trials", type=int, default=paper.C_trials)
    parser.add_argument("--layout", type=int, default=6, help="wires per family for `layout`")
    args = parser.parse_args()
    report = {"families": families(args.per_family, args.seed)}
    if args.layout:
        report["layout"] = layouts(args.layout, args.seed)
    if args.results:
        report["results"] = results(args.results, args.trials, args.seed)
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
