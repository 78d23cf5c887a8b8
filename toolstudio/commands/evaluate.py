"""The paper's evaluation, executed in the simulator: optimized vs random tools, and baselines.

For each task: optimize tool + trajectory, fabricate the wire, re-optimize the trajectory for the
fabricated wire, execute --trials times (perturbed) → d_chamfer mean / variance. Random tools
(a)–(d), drawn from --seed and the same for every task, get only their trajectory optimized; the
oracle (CMA-ES, simulator in the loop) and random search spend --oracle-budget simulator calls
each; do-nothing is d_chamfer(start, target). Multi-task layouts add the paper's cross table
(tool optimized for each task alone and for all, executed on every task).

Writes DIR/evaluate.json, DIR/report.md, DIR/optimize-eval.png (+ DIR/multitask.png) and every
artefact the numbers come from (tools/, tasks/<task>/<method>/wire.json + execution.json).
The last line is the verdict (a task succeeds when its optimized tool succeeds on more than half
of its trials): exit 0, or 3 (failed_check) / 4 (out_of_reach) unless --allow-failure.

--ray [ADDRESS] runs the protocol's independent steps as Ray tasks: each tool's optimization,
then each (task, method) — trajectory, execution, or the oracle's and random search's answer.
evaluate.json holds the same numbers as without it (only the wall times differ); --out must
be a folder every node can write.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from toolstudio import paper
from toolstudio.cli import (
    SETTINGS_FILE,
    WORLD_HELP,
    UserError,
    add_config_argument,
    check_writable,
    number,
    world_option,
    write_settings,
    writing,
)
from toolstudio.console import progress_log
from toolstudio.limits import BATCH, ITERATIONS, ROUNDS, SEED, TRIALS, VERIFY
from toolstudio.optimize.variants import (
    DEFAULT_VARIANT,
    TOOLSTUDIO,
    VARIANTS,
    VariantName,
    batch_defaults,
    variant_of,
)
from toolstudio.scale.ray_pool import (
    PoolError,
    RayUnavailable,
    add_ray_arguments,
    ray_settings,
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_config_argument(p)
    p.add_argument("layout", nargs="?", help="layout TOML (see layouts/) (required)")
    p.add_argument("--random-tools", type=int, default=paper.C_random_tools)
    p.add_argument(
        "--trials", type=number(TRIALS), default=paper.C_trials, help="executions per method"
    )
    p.add_argument("--seed", type=number(SEED), default=0)
    p.add_argument(
        "--variant",
        choices=(*VARIANTS, BOTH),
        default=DEFAULT_VARIANT,
        help="optimizer variant (both: toolstudio and paper side by side)",
    )
    p.add_argument(
        "--batch",
        type=number(BATCH),
        default=None,
        help=f"optimizer batch (default: {batch_defaults()})",
    )
    p.add_argument("--iters", type=number(ITERATIONS), default=paper.C_iter)
    p.add_argument(
        "--verify",
        type=number(VERIFY),
        default=TOOLSTUDIO.verify,
        help=f"toolstudio's simulator check (default {TOOLSTUDIO.verify})",
    )
    p.add_argument(
        "--rounds",
        type=number(ROUNDS),
        default=TOOLSTUDIO.rounds,
        help=f"toolstudio's closed-loop rounds (default {TOOLSTUDIO.rounds})",
    )
    p.add_argument(
        "--oracle-budget",
        type=int,
        default=None,
        help="simulator calls of the CMA-ES oracle and of random search (default 400; 0: off)",
    )
    p.add_argument("--model", help="Tool-Net checkpoint (default: the shipped model)")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto")
    p.add_argument(
        "--world", metavar="NAME|FILE", help=WORLD_HELP + ": every method executes there"
    )
    p.add_argument("--out", help="evaluation directory (required)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument(
        "--allow-failure",
        action="store_true",
        help="exit 0 even when a task's verdict is failed_check (3) or out_of_reach (4)",
    )
    add_ray_arguments(p, gpus=True)


BOTH = "both"  # --variant both: every variant side by side, the default one first


def variants_of(name: str) -> tuple[VariantName, ...]:
    return VARIANTS if name == BOTH else (variant_of(name).name,)


def run(args: argparse.Namespace) -> int:
    from toolstudio.commands.optimize import _device
    from toolstudio.evaluate.oracle import DEFAULT_BUDGET
    from toolstudio.evaluate.protocol import EvaluateConfig, EvaluateError
    from toolstudio.layout import Layout, LayoutError
    from toolstudio.optimize.optimizer import OptimizeError
    from toolstudio.run import RunSettings

    try:  # first: a layout path after a bare --ray is taken for its ADDRESS
        on_ray = ray_settings(args, _device(args.device))
    except (ValueError, RayUnavailable) as exc:
        raise UserError(str(exc)) from exc
    for name, flag in (("layout", "LAYOUT"), ("out", "--out")):
        if getattr(args, name) is None:
            raise UserError(f"{flag} is required (on the command line or in --config)")
    try:
        layout = Layout.load(args.layout)
    except LayoutError as exc:
        raise UserError(str(exc)) from exc
    out = check_writable(Path(args.out), "--out", folder=True)
    if args.random_tools < 0:
        raise UserError(f"--random-tools must be ≥ 0, got {args.random_tools}")
    if args.oracle_budget is not None and args.oracle_budget < 0:
        raise UserError(
            f"--oracle-budget must be ≥ 0 simulator calls (0: off), got {args.oracle_budget}"
        )
    try:
        run = RunSettings(
            batch=args.batch,
            iters=args.iters,
            seed=args.seed,
            verify=args.verify,
            rounds=args.rounds,
            device=_device(args.device),
            world=world_option(args.world, layout.rig),
        )
        config = EvaluateConfig(
            random_tools=args.random_tools,
            trials=args.trials,
            variants=variants_of(args.variant),
            run=run,
            oracle_budget=DEFAULT_BUDGET if args.oracle_budget is None else args.oracle_budget,
        )
    except (EvaluateError, OptimizeError) as exc:
        raise UserError(str(exc)) from exc
    with writing(out, "--out"):  # before any work: one evaluation into --out at a time
        return _evaluate(args, layout, config, out, on_ray)


def _evaluate(args: argparse.Namespace, layout, config, out: Path, on_ray) -> int:
    """The evaluation, once --out is this process's (`cli.writing`)."""
    from toolstudio.commands.optimize import load_model_for
    from toolstudio.describe import write_readme
    from toolstudio.evaluate.protocol import evaluate_layout
    from toolstudio.evaluate.report import write_report
    from toolstudio.run import exit_code

    model, model_name = load_model_for(args.model, layout.rig, config.device, config.primary)
    # --model serves every variant; without it each variant gets its own shipped model
    others = {
        v: load_model_for(None, layout.rig, config.device, v)
        for v in config.variants[1:]
        if args.model is None
    }
    write_settings(args, out / SETTINGS_FILE, exclude=("quiet",))
    with progress_log("evaluate", "step", quiet=args.quiet) as log:
        if on_ray is None:
            doc = evaluate_layout(model, layout, config, out, model_name, log, None, others)
        else:
            try:
                with on_ray.pool(log) as pool:
                    doc = evaluate_layout(
                        model, layout, config, out, model_name, log, pool.map, others
                    )
            except RayUnavailable as exc:
                raise UserError(str(exc)) from exc
            except PoolError as exc:
                print(f"toolstudio evaluate: error: {exc}", file=sys.stderr)
                return 1
    report = write_report(doc, out)
    write_readme(out, f"verdict: {doc['verdict']}", summary=[f"The report: `{report.name}`."])
    print(f"wrote {out / 'evaluate.json'} and {report} ({doc['wall_s']:.0f} s)")
    print(f"verdict: {doc['verdict']}")
    return exit_code(doc["verdict"], args.allow_failure)
