"""Optimize the tool and/or the trajectory for a layout's tasks with Tool-Net.

Writes DIR/result.json (the schema of `toolstudio.results`), DIR/tool.png, one
DIR/task-<name>.png per task (current | predicted | target | overlay) and, when the answer is a
wire, DIR/wire.json. Tasks that no tool can reach, answers predicted to fail and infeasible starts
are printed as warnings and recorded in result.json, never presented as solutions.

The default variant ("toolstudio") searches manufacturable wires; "paper" is the paper's pixel
optimization exactly as written (`toolstudio.optimize.variants`). The flags are the fields of
`toolstudio.run.RunSettings`, with its defaults (each variant's own batch and model).

DIR/settings.toml records the run's effective settings: `--config DIR/settings.toml` replays it
(with --force into the same DIR, or with --out elsewhere; flags on the command line win). A bar
on a terminal shows the iterations of every round (--quiet: none).

The directory is written whole or not at all (an existing result needs --force); a second run
into the same DIR is refused at once, naming the first. The last line
is the verdict: success (exit 0), failed_check (3), out_of_reach (4); --allow-failure exits 0
for those two. Ctrl-C stops the optimization, writes the best answer so far marked cancelled
and exits 130; a second Ctrl-C aborts at once.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from toolstudio import paper
from toolstudio.cli import (
    SETTINGS_FILE,
    WORLD_HELP,
    UserError,
    add_config_argument,
    number,
    settings_text,
    world_option,
    write_error,
    writing,
)
from toolstudio.console import progress
from toolstudio.limits import BATCH, CONFIRM, ITERATIONS, ROUNDS, SEED, VERIFY
from toolstudio.optimize.variants import (
    DEFAULT_VARIANT,
    MODES,
    TOOLSTUDIO,
    VARIANTS,
    batch_defaults,
    variant_of,
)

# How this invocation treats an existing DIR or the terminal, not what the run is.
_NOT_SETTINGS = ("force", "quiet")


# long: a flat list of the command's flags, one add_argument each, read top to bottom as --help
def add_arguments(p: argparse.ArgumentParser) -> None:
    add_config_argument(p)
    p.add_argument("layout", nargs="?", help="layout TOML (see layouts/) (required)")
    p.add_argument("--mode", choices=MODES, default="both")
    p.add_argument(
        "--variant",
        choices=VARIANTS,
        default=DEFAULT_VARIANT,
        help="; ".join(f"{v}: {variant_of(v).summary}" for v in VARIANTS),
    )
    p.add_argument("--tool", help="fixed tool for --mode trajectory: a 64×64 PNG or a WIRE.json")
    p.add_argument(
        "--trajectory",
        help="fixed trajectory for --mode tool: θ1s,θ2s,θ1e,θ2e in radians "
        "(one for all tasks, or one per task separated by ';')",
    )
    p.add_argument(
        "--batch",
        type=number(BATCH),
        default=None,
        help=f"candidates per iteration (default: {batch_defaults()})",
    )
    p.add_argument(
        "--population",
        type=number(BATCH),
        default=None,
        help="toolstudio, --mode trajectory: candidates per iteration, each with its own "
        f"trajectories (default: the batch / {TOOLSTUDIO.trajectory_share})",
    )
    p.add_argument("--iters", type=number(ITERATIONS), default=paper.C_iter)
    p.add_argument("--seed", type=number(SEED), default=0)
    p.add_argument(
        "--model",
        help="Tool-Net checkpoint, or several comma-separated for their ensemble "
        "(default: the shipped model)",
    )
    p.add_argument("--data", help="dataset to draw the paper variant's initial tools from")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto")
    p.add_argument(
        "--verify",
        type=number(VERIFY),
        default=TOOLSTUDIO.verify,
        help="toolstudio: best candidates executed once in the simulator to pick the answer "
        f"(default {TOOLSTUDIO.verify}; 0 trusts the model alone)",
    )
    p.add_argument(
        "--rounds",
        type=number(ROUNDS),
        default=TOOLSTUDIO.rounds,
        help="toolstudio: closed-loop rounds; when the simulator check fails, fine-tune on what "
        f"the checked candidates did and optimize again (default {TOOLSTUDIO.rounds}; 1: off)",
    )
    p.add_argument(
        "--world",
        metavar="NAME|FILE",
        help=WORLD_HELP + "; the check, the closed loop and the confirmation happen there",
    )
    p.add_argument(
        "--confirm",
        type=number(CONFIRM),
        default=None,
        metavar="N",
        help="confirmation trials per task of the made wire, fresh perturbations that decide "
        f"the verdict and its stated success rate (default and least {CONFIRM.low:g})",
    )
    p.add_argument(
        "--experience",
        metavar="FILE",
        help="toolstudio: experience file; start from the model fine-tuned on its earlier "
        "executions and append this run's (created if missing; docs/optimizer.md)",
    )
    p.add_argument(
        "--rrd",
        metavar="FILE",
        help="record the run to this Rerun .rrd file (default: recording.rrd in --out; "
        "open it with toolstudio view DIR)",
    )
    p.add_argument("--no-record", action="store_true", help="write no Rerun recording")
    p.add_argument("--out", help="result directory, written whole or not at all (required)")
    p.add_argument("--force", action="store_true", help="replace an existing result in --out")
    p.add_argument(
        "--allow-failure",
        action="store_true",
        help="exit 0 even when the verdict is failed_check (3) or out_of_reach (4)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _device(name: str) -> str:
    from toolstudio.run.models import ModelError, resolve_device

    try:
        return resolve_device(name)
    except ModelError as exc:
        raise UserError(f"--device {exc}") from exc


def load_tool(path: str, rig):
    """A fixed tool from a 64×64 PNG (white = wire) or a wire JSON."""
    from toolstudio.wire import WireError, load_tool_file

    try:
        return load_tool_file(path, rig)
    except WireError as exc:
        raise UserError(f"--tool {exc}") from exc


def load_model_for(path: str | None, rig, device: str, variant: str = "toolstudio"):
    """--model, or the shipped model of the variant (the paper's noise for --variant paper)."""
    from toolstudio.run.models import ModelError, load_run_model, model_name

    try:
        return load_run_model(path, rig, device, variant), model_name(path, variant)
    except ModelError as exc:
        raise UserError(str(exc)) from exc


def check_experience(path: str, rig, variant: str) -> None:
    """Refuse a foreign, corrupt or unwritable experience file before anything runs."""
    from toolstudio.cli import check_writable
    from toolstudio.optimize.experience_file import ExperienceError, ExperienceFile

    if not variant_of(variant).closed_loop:
        raise UserError("--experience learns from executed wires: use it with --variant toolstudio")
    check_writable(path, "--experience")
    try:
        ExperienceFile.open(path, rig)
    except ExperienceError as exc:
        raise UserError(str(exc)) from exc


def init_tools_from(path: str | None):
    if path is None:
        return None
    from toolstudio.data.dataset import Dataset

    try:
        with Dataset.open(path) as ds:
            return ds.tool_images()
    except (OSError, ValueError) as exc:
        raise UserError(f"--data {path}: {exc}") from exc


def run(args: argparse.Namespace) -> int:
    from toolstudio.cli import check_writable as check_output
    from toolstudio.layout import Layout, LayoutError

    for name, flag in (("layout", "LAYOUT"), ("out", "--out")):
        if getattr(args, name) is None:
            raise UserError(f"{flag} is required (on the command line or in --config)")
    try:
        layout = Layout.load(args.layout)
    except LayoutError as exc:
        raise UserError(str(exc)) from exc
    check_output(args.out, "--out", folder=True)
    if args.rrd and args.no_record:
        raise UserError("--rrd FILE and --no-record contradict each other; give one of them")
    if args.rrd:
        check_output(args.rrd, "--rrd")
    if args.experience:
        check_experience(args.experience, layout.rig, args.variant)
    world = world_option(args.world, layout.rig)
    if args.mode == "trajectory" and not args.tool:
        raise UserError("--mode trajectory needs --tool PNG|WIRE.json (the fixed tool)")
    if args.mode == "tool" and not args.trajectory:
        raise UserError("--mode tool needs --trajectory θ1s,θ2s,θ1e,θ2e (radians)")
    if args.mode != "trajectory" and args.tool:
        raise UserError("--tool is only used with --mode trajectory")
    if args.mode != "tool" and args.trajectory:
        raise UserError("--trajectory is only used with --mode tool")
    with writing(args.out, "--out"):  # before any work: one run into --out at a time
        return _run_locked(args, layout, world)


def _run_locked(args: argparse.Namespace, layout, world) -> int:
    """The run, once --out is this process's (`cli.writing`)."""
    from toolstudio.run import exit_code, run_layout, screen_reach, verdict_line

    settings, trajectory, tool, init_tools = _inputs(args, layout, world)
    model, model_name = load_model_for(args.model, layout.rig, settings.device, args.variant)
    rrd = _recording_path(args)
    recorder = None if rrd is None else _recorder_factory(args, rrd, layout, settings, model_name)
    screen = screen_reach(layout)  # a task out of reach: refused at once, nothing optimised
    if not screen.refused:
        print(
            f"optimizing {layout.name} ({args.variant}, mode {args.mode}, batch "
            f"{settings.batch_size}, {args.iters} iterations); Ctrl-C keeps the best so far",
            file=sys.stderr,
            flush=True,
        )
    recorded = {SETTINGS_FILE: settings_text(args, SETTINGS_FILE, exclude=_NOT_SETTINGS)}
    outcome = None
    quiet = args.quiet or screen.refused
    with _ctrl_c_stops() as stop, progress("optimize", "it", quiet=quiet) as bar:
        try:
            outcome = run_layout(
                layout,
                settings,
                args.out,
                model=model,
                name=model_name,
                recorder=recorder,
                should_stop=stop.is_set,
                on_iteration=lambda state: bar.at(*_position(state)),
                on_warning=lambda w: bar.say(f"warning: {w}", err=True),
                log=lambda line: bar.say(f"  closed loop {line}", err=True),
                tool=tool,
                trajectory=trajectory,
                init_tools=init_tools,
                force=args.force,
                files=recorded,
                screen=screen,
            )
        except ValueError as exc:  # OptimizeError, ResultError, ModelError, a bad tool
            raise UserError(str(exc)) from exc
        except OSError as exc:  # the result directory is written whole or not at all
            raise write_error(exc, args, args.out) from exc
        finally:
            if rrd is not None and not args.rrd:
                _move_recording(rrd, None if outcome is None else Path(args.out), outcome)
        if not outcome.cancelled and not outcome.refused:
            bar.finish()
    (_report_refusal if outcome.refused else _report)(outcome, args)
    print(verdict_line(outcome.result))
    return exit_code(outcome.verdict, args.allow_failure)


def _inputs(args: argparse.Namespace, layout, world) -> tuple:
    """The run's settings, given trajectory, fixed tool and initial tools, each checked (one
    `UserError` line) before any model loads."""
    from toolstudio.optimize.optimizer import OptimizeError, parse_trajectory
    from toolstudio.results import ResultError, check_output_dir

    rig = layout.rig
    try:
        check_output_dir(args.out, args.force)
        settings = settings_of(args, device=_device(args.device), world=world)
        trajectory = (
            parse_trajectory(args.trajectory, len(layout.tasks), rig.arm.n_joints)
            if args.trajectory
            else None
        )
    except (OptimizeError, ResultError) as exc:
        raise UserError(str(exc)) from exc
    tool = load_tool(args.tool, rig) if args.tool else None
    init_tools = init_tools_from(args.data)
    if init_tools is not None and settings.optimize_config("cpu").strategy.wires:
        print("note: --data only seeds the paper variant's initial tools; ignored", file=sys.stderr)
    return settings, trajectory, tool, init_tools


def settings_of(args: argparse.Namespace, **given: object):
    """The run's `RunSettings` from the flags named as its fields: a flag left out (None) keeps
    RunSettings' default, so a default lives there and nowhere else; `given` wins."""
    from dataclasses import fields

    from toolstudio.run import RunSettings

    flags = {f.name: getattr(args, f.name, None) for f in fields(RunSettings)}
    return RunSettings(**{k: v for k, v in flags.items() if v is not None} | given)


def _recording_path(args: argparse.Namespace) -> Path | None:
    """--rrd, or by default a pending sibling that becomes DIR/recording.rrd (None: --no-record)."""
    from toolstudio.record.paths import pending_recording

    if args.no_record:
        return None
    return Path(args.rrd) if args.rrd else pending_recording(args.out)


def _move_recording(pending: Path, out: Path | None, outcome=None) -> None:
    """Into the result directory the run wrote (None: it wrote none, and nothing is kept); its
    README.md is written again so that it lists the recording too."""
    from toolstudio.describe import write_result_readme
    from toolstudio.record.paths import RUN_RECORDING

    if not pending.exists():
        return
    if out is not None:
        os.replace(pending, out / RUN_RECORDING)
        if outcome is not None:
            result = outcome.result
            write_result_readme(out, result.sentence, result.extra.get("command"))
    else:
        pending.unlink()


def _recorder_factory(args: argparse.Namespace, rrd: Path, layout, settings, model_name: str):
    from toolstudio.record import RunRecorder

    meta = {
        "mode": args.mode,
        "variant": args.variant,
        "batch": settings.batch_size,
        "iters": args.iters,
        "seed": args.seed,
        "model": model_name,
    }

    def lost(line: str) -> None:  # the run goes on: its result is what the user asked for
        print(f"toolstudio optimize: warning: {line}", file=sys.stderr, flush=True)

    return lambda images: RunRecorder(layout, rrd, task_images=images, meta=meta, on_lost=lost)


def _position(state) -> tuple[int, int, str]:
    """The bar's steps done and in all (iteration 0, the start, is a step), and its note."""
    rounds = f"round {state.round + 1} · " if state.round else ""
    return state.iteration + 1, state.iterations + 1, f"{rounds}best L {state.best.loss:.5f}"


@contextmanager
def _ctrl_c_stops() -> Iterator[threading.Event]:
    """The first Ctrl-C sets the event (the optimiser stops and the answer so far is written);
    the second one interrupts as usual."""
    stop = threading.Event()

    def handler(signum: int, frame: object) -> None:
        if stop.is_set():
            raise KeyboardInterrupt
        stop.set()
        print("\ninterrupted: stopping and writing the best answer so far", file=sys.stderr)

    previous = signal.signal(signal.SIGINT, handler)
    try:
        yield stop
    finally:
        signal.signal(signal.SIGINT, previous)


def _report_refusal(outcome, args: argparse.Namespace) -> None:
    """A layout refused before optimising: each reason and nearest target went out as a
    warning already; say that nothing ran and where the result and recording are."""
    from toolstudio.record.paths import RUN_RECORDING

    print(
        f"refused {outcome.result.layout.get('name', 'the layout')}: a task is out of reach, so "
        "nothing was optimized (move the target, e.g. to the nearest reachable one)"
    )
    print(f"wrote {Path(args.out) / 'result.json'} (no tool)")
    if not args.no_record:
        print(f"recording: {args.rrd or Path(args.out) / RUN_RECORDING}")


def _report(outcome, args: argparse.Namespace) -> None:
    import numpy as np

    from toolstudio.record.paths import RUN_RECORDING

    result, solution = outcome.result, outcome.solution
    print(
        f"{args.variant} optimization, mode {args.mode}: L = {result.loss:.5f} "
        f"(iteration {solution.iteration}, candidate {solution.index}, "
        f"{solution.stats.get('wall_s', 0):.1f} s)"
    )
    loop = solution.stats.get("loop")
    if loop and len(loop["rounds"]) > 1:
        print(
            f"  closed loop: answer from round {loop['best_round'] + 1} of "
            f"{len(loop['rounds'])}, {loop['executions']} simulator executions in all"
        )
    for t in result.tasks:
        deg = np.degrees(t.theta_start + t.theta_end).round(1).tolist()
        verdict = "predicted success" if t.predicted_success else "PREDICTED TO FAIL"
        checked = t.checked_chamfer
        print(
            f"  task {t.name}: θ_start→θ_end {deg}°, loss {t.loss:.5f}, predicted d_chamfer "
            f"{t.predicted_chamfer:.0f} px — {verdict}"
            + ("" if checked is None else f"; simulator check {checked:.0f} px")
            + ("" if t.reachable else " (out of reach)")
            + ("" if t.feasible else " (infeasible start)")
        )
    for w in result.warnings:
        print(f"warning: {w}", file=sys.stderr)
    print(f"wrote {Path(args.out) / 'result.json'}")
    if not args.no_record:
        print(
            f"recording: {args.rrd or Path(args.out) / RUN_RECORDING} (toolstudio view "
            f"{args.rrd or args.out})"
        )
