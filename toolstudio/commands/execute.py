"""Run an optimized tool and trajectory in the simulator, as it would run on the rig.

The tool is the *made* wire: the wire `fabricate` writes (for the toolstudio variant the very
wire its check executed), else the wire traced from the optimized image, or --wire (a wire.json
of `fabricate`). Each task: the arm goes to θ_start, the object is placed at the task's start (a
trial where the arm or wire already covers it is infeasible and counts as "object not moved"),
then the arm moves to θ_end. --trials executions per task differ by the robust perturbation
model (`execute.Perturbation`: placement, frictions, the object's mass and size, hand bending,
tracking), drawn from Execute's own random stream. Writes the execution record
(`execution.json`, default RESULT_DIR/execution.json), prints a table and, last, the verdict in
the optimizer's words: success (exit 0) when every task succeeds on ≥ 80 % of its trials, else
failed_check (exit 3; --allow-failure: 0). --as-given runs the result's wire exactly as stored
(no fabrication), for simulator studies.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from toolstudio.cli import (
    WORLD_HELP,
    UserError,
    check_writable,
    number,
    world_option,
    write_error,
    writing,
)
from toolstudio.limits import SEED, TRIALS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("result", metavar="RESULT_DIR", help="result directory of `optimize`")
    parser.add_argument(
        "--trials",
        type=number(TRIALS),
        default=None,
        help="executions per task (default 10, as confirmed)",
    )
    parser.add_argument(
        "--seed", type=number(SEED), default=0, help="seed of the trial perturbations"
    )
    parser.add_argument(
        "--out",
        metavar="FILE",
        help="where to write the record (default RESULT_DIR/execution.json)",
    )
    parser.add_argument(
        "--world",
        metavar="NAME|FILE",
        help=WORLD_HELP + ", with its trial model",
    )
    parser.add_argument(
        "--allow-failure",
        action="store_true",
        help="exit 0 even when the wire fails its trials (verdict failed_check, exit 3)",
    )
    parser.add_argument("--wire", metavar="WIRE.json", help="execute this fabricated wire instead")
    parser.add_argument(
        "--as-given", action="store_true", help="run the result's wire unchanged (no fabrication)"
    )
    parser.add_argument(
        "--backend",
        choices=("sim", "real", "twin"),
        default="sim",
        help="the rig: sim (default), real (a person attaches the wire and places the object), "
        "twin (the real code paths against the emulator and simulator)",
    )
    parser.add_argument(
        "--rig-config", metavar="TOML", help="--backend real: the real rig's config file"
    )


def run(args: argparse.Namespace) -> int:
    from toolstudio.describe import EXECUTION_FILE
    from toolstudio.outlock import recover
    from toolstudio.results import CONFIRM_TRIALS

    trials = CONFIRM_TRIALS if args.trials is None else args.trials
    if args.wire and args.as_given:
        raise UserError("--wire and --as-given exclude each other: pick the wire to run")
    result_dir = Path(args.result)
    recover(result_dir)  # a result a killed `optimize --force` left aside is put back first
    if not result_dir.is_dir():
        what = "is a file" if result_dir.exists() else "not found"
        raise UserError(
            f"RESULT_DIR {result_dir} {what}; give a result directory of `toolstudio optimize`"
        )
    out = check_writable(Path(args.out) if args.out else result_dir / EXECUTION_FILE, "--out")
    # The record goes into the result itself (the default): hold the result, so that no
    # `optimize --force` replaces it (and the record with it) meanwhile.
    inside = out.resolve().is_relative_to(result_dir.resolve())
    with writing(result_dir if inside else out, "RESULT_DIR" if inside else "--out"):
        return _execute(args, result_dir, out, trials)


def _execute(args: argparse.Namespace, result_dir: Path, out: Path, trials: int) -> int:
    """Execute and write the record (the output's lock held)."""
    from toolstudio.config import ConfigError
    from toolstudio.execution_record import execute_result, write_execution
    from toolstudio.fabricate import FabricationError
    from toolstudio.results import ResultError
    from toolstudio.rig.base import JointLimitError
    from toolstudio.rig.real import OperatorAbort, RealRigError
    from toolstudio.run.verdict import exit_code
    from toolstudio.wire import WireError
    from toolstudio.world import World

    world = _world(args, result_dir)
    rig = _open_rig(args, result_dir)
    try:
        report = execute_result(
            result_dir,
            trials,
            args.seed,
            args.wire,
            args.as_given,
            perturbation=None if world is None else world.perturbation,
            rig=rig,
            world_rig=None if world is None else world.rig,
            world=None if world is None else world.to_json(),
            engine=World.engine_of(world),
        )
    except (FabricationError, ResultError, ConfigError, WireError, JointLimitError) as exc:
        raise UserError(str(exc)) from exc
    except (RealRigError, OperatorAbort) as exc:
        raise UserError(str(exc)) from exc
    finally:
        if rig is not None:
            rig.close()
    try:
        write_execution(out, report)
    except OSError as exc:
        raise write_error(exc, args, out) from exc
    print(_table(report))
    print(f"wrote {out}")
    print(f"verdict: {report['verdict_text']}")
    return exit_code(report["verdict"], args.allow_failure)


def _world(args: argparse.Namespace, result_dir: Path):
    """--world against the result's rig (None: none); only the simulator can be a world."""
    if args.world is None:
        return None
    from toolstudio.config import ConfigError
    from toolstudio.results import OptimizeResult, ResultError

    if args.backend != "sim":
        raise UserError("--world is a simulated rig: drop --backend, or drop --world")
    try:
        rig = OptimizeResult.load(result_dir).rig_config()
    except (ResultError, ConfigError) as exc:  # ConfigError: the result's rig table is broken
        raise UserError(f"{result_dir}/result.json: {exc}") from exc
    return world_option(args.world, rig)


def _open_rig(args: argparse.Namespace, result_dir: Path):
    """The real or twin rig for the result's rig config (None: execute_result's simulator)."""
    if args.backend == "sim":
        return None
    from toolstudio.fabricate import write_wire_template
    from toolstudio.results import OptimizeResult, ResultError
    from toolstudio.rig.backends import make_rig
    from toolstudio.rig.real import RealRigError

    try:
        config = OptimizeResult.load(result_dir).rig_config()
        return make_rig(
            args.backend,
            config,
            real_config=args.rig_config,
            seed=args.seed,
            tool_template=write_wire_template,
        )
    except (ResultError, RealRigError) as exc:
        raise UserError(str(exc)) from exc


def _table(report: dict) -> str:
    w = report["wire"]
    lines = [
        f"wire: {w['source']}, {w['length_m'] * 1000:.0f} mm, {w['bends']} bend(s)"
        + (
            f", shape fidelity {w['fidelity_chamfer']:.0f} px (to the optimized tool image)"
            if w.get("fidelity_chamfer") is not None
            else ""
        ),
        f"{'task':<12} {'mean':>8} {'sd':>7} {'infeasible':>10}  success on fresh trials, events",
    ]
    for t in report["tasks"]:
        c = t["final_chamfer"]
        lines.append(
            f"{t['name']:<12} {c['mean']:8.1f} {c['sd']:7.1f} {t['infeasible']:>10}  "
            f"{t['success_text']}; {', '.join(c['events']) or '-'}"
        )
    lines.append(
        f"all tasks: mean distance to target {report['mean_chamfer'] or float('nan'):.1f} px, "
        "success "
        f"{report['success_rate']:.0%}, infeasible {report['infeasible']}/{report['runs']} "
        f"(success: distance to target, d_chamfer, < {report['success_chamfer']:.0f} px)"
    )
    return "\n".join(lines)
