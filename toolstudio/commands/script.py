"""Run a sequence of studio actions from a TOML file, headless (no browser; a server only on request).

Each `[[step]]` names a controller action and its arguments; the steps run in order, exactly as
the panel's buttons would run them, and write the same files (runs under recordings/runs/,
Rerun recordings, exports). The whole file is checked before the first step runs.

    [studio]                      # optional; command-line options win
    layout = "layouts/push.toml"
    world = "slippery"            # optional: execute in a world the model never saw

    [[step]]
    action = "settings"
    mode = "both"
    batch = 8
    iters = 10

    [[step]]
    action = "optimize"

    [[step]]
    action = "execute"

    [[step]]
    action = "export"
    path = "recordings/guide.zip"

Actions: see `ACTIONS` below (or `examples/script.toml`).

A START or TARGET outside the workspace is refused (exit 2), as `toolstudio optimize` refuses
such a layout, rather than clamped as a drag in the panel is. Each `optimize` step prints its
verdict; the script exits 3 (failed_check) or 4 (out_of_reach) after its last step when any
optimize step's verdict was that, unless --allow-failure (a `cancel_after` cancel is asked for,
not a failure).
"""

from __future__ import annotations

import argparse
import json
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from toolstudio.atomic import write_text
from toolstudio.cli import WORLD_HELP, UserError, read_toml
from toolstudio.console import progress


@dataclass(frozen=True)
class Action:
    required: tuple[str, ...] = ()
    optional: tuple[str, ...] = ()
    help: str = ""


ACTIONS: dict[str, Action] = {
    "load_layout": Action(("path",), (), "load a layout file (or a name in the layouts folder)"),
    "new_layout": Action(
        ("name",), ("task",), "start a layout: task = [{name, start, target}, ...]"
    ),
    "save_layout": Action((), ("name",), "save the layout to the layouts folder"),
    "add_task": Action((), ("name", "start", "target"), "add a task (multi-task)"),
    "remove_task": Action(("name",), (), "remove a task"),
    "select_task": Action(("name",), (), "select the task the scene shows"),
    "set_start": Action(("xy",), ("task",), "move a task's START [x, y] m"),
    "set_target": Action(("xy",), ("task",), "move a task's TARGET [x, y] m"),
    "settings": Action(
        (),
        (
            # `studio.state.Settings.settable()` and its aliases (tests/test_settings.py)
            "mode",
            "variant",
            "batch",
            "population",
            "iters",
            "iterations",
            "seed",
            "verify",
            "rounds",
            "confirm",
            "experience",
            "fixed_tool",
            "tool_file",
            "trials",
        ),
        "change optimization settings",
    ),
    "mount_tool": Action((), ("file", "random"), "mount a wire .json, or a random tool (seed)"),
    "optimize": Action(
        (), ("cancel_after",), "optimize (cancel_after = N stops after iteration N)"
    ),
    "execute": Action((), (), "execute the last run's fabricated tool and trajectories"),
    "export": Action(("path",), (), "write the bend-template zip of the last run"),
    "snapshot": Action(("path",), (), "write the camera frame (PNG) and the task image beside it"),
}
SUMMARY_SCHEMA_VERSION = 1  # of the --summary JSON: {"schema_version", "steps": [...]}
ALIASES = {"optimise": "optimize"}  # the British spelling, accepted as older scripts use it
_STUDIO_KEYS = {"layout", "backend", "model", "record", "world"}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", type=Path, help="the script (TOML with [[step]] tables)")
    p.add_argument(
        "--backend",
        choices=("sim", "real", "twin"),
        help="which rig (default: the file's, or sim); see `toolstudio studio --help`",
    )
    p.add_argument("--rig-config", type=Path, help="--backend real: the real rig's TOML")
    p.add_argument(
        "--world",
        metavar="NAME|FILE",
        help=WORLD_HELP + " (default: the file's [studio] world, else none); every run's check "
        "and confirmation and every execute step happen there",
    )
    p.add_argument("--model", type=Path, help="Tool-Net checkpoint (default: the shipped model)")
    p.add_argument("--layouts", type=Path, default=Path("layouts"), help="layout folder")
    p.add_argument(
        "--recordings", type=Path, default=Path("recordings"), help="runs and .rrd folder"
    )
    p.add_argument("--no-record", action="store_true", help="do not write Rerun recordings")
    p.add_argument("--summary", type=Path, help="also write what every step returned as JSON here")
    p.add_argument(
        "--output-dir",
        type=Path,
        default=Path("."),
        help="the folder that export, snapshot, experience and --summary paths must stay inside",
    )
    p.add_argument(
        "--serve", action="store_true", help="also serve the studio to watch the script run"
    )
    p.add_argument("--port", type=int, default=8080, help="port for --serve (default 8080)")
    p.add_argument(
        "--allow-failure",
        action="store_true",
        help="exit 0 even when an optimize step's verdict is failed_check or out_of_reach",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar for optimize steps")


def load_script(path: Path) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """The [studio] table and the steps, checked; every mistake names the step and the fix."""
    data = read_toml(path, "script")
    unknown = sorted(set(data) - {"studio", "step"})
    if unknown:
        raise UserError(
            f"{path}: unknown table(s) {', '.join(unknown)}; a script has [studio] and [[step]]"
        )
    studio = data.get("studio", {})
    if not isinstance(studio, dict):
        raise UserError(f"{path}: [studio] must be a table, got {studio!r}")
    bad = sorted(set(studio) - _STUDIO_KEYS)
    if bad:
        raise UserError(
            f"{path} [studio]: unknown key(s) {', '.join(bad)}; known: {', '.join(sorted(_STUDIO_KEYS))}"
        )
    steps = data.get("step", [])
    if not steps:
        raise UserError(f'{path}: no [[step]]; add e.g. [[step]] action = "optimize"')
    if not isinstance(steps, list) or not all(isinstance(step, dict) for step in steps):
        raise UserError(f'{path}: steps must be [[step]] tables like action = "optimize"')
    for i, step in enumerate(steps, 1):
        name = step.get("action")
        if name in ALIASES:
            name = step["action"] = ALIASES[name]
        if name not in ACTIONS:
            raise UserError(
                f"{path} step {i}: action {name!r} is unknown; actions: {', '.join(ACTIONS)}"
            )
        spec = ACTIONS[name]
        keys = set(step) - {"action"}
        missing = [k for k in spec.required if k not in keys]
        extra = sorted(keys - set(spec.required) - set(spec.optional))
        if missing:
            raise UserError(f"{path} step {i} ({name}): missing {', '.join(missing)}")
        if extra:
            allowed = ", ".join((*spec.required, *spec.optional)) or "nothing"
            raise UserError(
                f"{path} step {i} ({name}): unknown key(s) {', '.join(extra)}; it takes {allowed}"
            )
    return studio, steps


def run(args: argparse.Namespace) -> int:
    studio, steps = load_script(args.file)
    confine_outputs(args, steps)
    controller = _controller(args, studio)
    app = None
    results: list[dict[str, Any]] = []
    try:
        if args.serve:
            from toolstudio.studio.app import StudioApp

            app = StudioApp(controller, port=args.port)
            print(f"toolstudio script: watch at {app.url}", flush=True)
        _run_steps(controller, steps, args.quiet, results)
    finally:
        if args.summary is not None:
            args.summary.parent.mkdir(parents=True, exist_ok=True)
            summary = {"schema_version": SUMMARY_SCHEMA_VERSION, "steps": results}
            write_text(args.summary, json.dumps(summary, indent=2))
        if app is not None:
            app.stop()
        controller.close()
    return _verdict(results, args.allow_failure)


def _controller(args: argparse.Namespace, studio: dict[str, Any]) -> Any:
    """The studio the script drives, from its [studio] table and the flags (flags win)."""
    from toolstudio.studio.controller import StudioController
    from toolstudio.studio.state import StudioError

    model = args.model or (Path(studio["model"]) if "model" in studio else None)
    if model is not None and not Path(model).is_file():
        raise UserError(
            f"model {model} does not exist (a checkpoint written by `toolstudio train`)"
        )
    try:
        backend = args.backend or studio.get("backend", "sim")
        return StudioController(
            backend=backend,
            rig_options={"real_config": args.rig_config} if backend == "real" else None,
            model=model,
            layout=studio.get("layout"),
            layouts_dir=args.layouts,
            recordings_dir=args.recordings,
            record=not args.no_record and bool(studio.get("record", True)),
            world=_world(args, studio),
        )
    except StudioError as exc:
        raise UserError(str(exc)) from exc


def _run_steps(
    controller: Any, steps: list[dict[str, Any]], quiet: bool, results: list[dict[str, Any]]
) -> None:
    """Every step in order, each one JSON line as it ends (kept in `results` for the summary,
    which is written even when a step fails)."""
    from toolstudio.studio.state import StudioError

    for i, step in enumerate(steps, 1):
        t0 = time.perf_counter()
        try:
            out = run_step(controller, step, quiet)
        except StudioError as exc:
            raise UserError(f"step {i} ({step['action']}): {exc}") from exc
        out = {
            "step": i,
            "action": step["action"],
            "seconds": round(time.perf_counter() - t0, 3),
            **out,
        }
        results.append(out)
        print(json.dumps(out), flush=True)


def _verdict(results: list[dict[str, Any]], allow_failure: bool) -> int:
    """The exit code of the worst run's verdict, said in its own words as the CLI's (0 when
    the script ran nothing, or only cancelled runs)."""
    runs = [r for r in results if "verdict" in r and r["verdict"] != "cancelled"]
    if not runs:
        return 0
    from toolstudio.run.verdict import exit_code, worst_verdict

    verdict = worst_verdict([r["verdict"] for r in runs])
    worst = next(r for r in reversed(runs) if r["verdict"] == verdict)
    print(
        f"verdict: {worst['verdict_text']}"
        if len(runs) == 1
        else f"verdict: {verdict} (worst of {len(runs)} runs: {worst['verdict_text']})"
    )
    return exit_code(verdict, allow_failure)


def _world(args: argparse.Namespace, studio: dict[str, Any]) -> str | None:
    """--world, else the file's [studio] world (a shipped name, or a file as `layout` is one)."""
    world = args.world if args.world is not None else studio.get("world")
    if world is not None and (not isinstance(world, str) or not world):
        raise UserError(f'{args.file} [studio]: world must be a name or a file, like "slippery"')
    return world


# The step keys that name a file the step writes (a settings step's experience file is
# appended to by every later optimize step): confined to --output-dir.
WRITTEN_PATHS = {"export": "path", "snapshot": "path", "settings": "experience"}


def confine_outputs(args: argparse.Namespace, steps: list[dict[str, Any]]) -> None:
    """Every path a script writes (export, snapshot, a settings step's experience file,
    --summary) stays inside --output-dir.

    A script is a file one may get from someone else: it must not be able to write anywhere the
    user can (`../`, absolute paths, symlinks out), so paths are resolved, then checked.
    """
    root = Path(args.output_dir).resolve()
    named = [(f"--summary {args.summary}", args.summary)] if args.summary is not None else []
    for i, step in enumerate(steps, 1):
        key = WRITTEN_PATHS.get(step["action"])
        if key is None or key not in step or (key == "experience" and step[key] == ""):
            continue  # a settings step without experience; "" turns it off
        if not isinstance(step[key], str) or not step[key]:
            raise UserError(f"{args.file} step {i} ({step['action']}): {key} must be a string")
        named.append((f"{args.file} step {i} ({step['action']}) {key}", Path(step[key])))
    for what, path in named:
        if not Path(path).resolve().is_relative_to(root):
            raise UserError(
                f"{what} is outside the output folder {args.output_dir}; "
                "give a path inside it (or pass --output-dir)"
            )


def run_step(c: Any, step: dict[str, Any], quiet: bool = False) -> dict[str, Any]:
    """One action on the controller; returns what a person would want to read about it."""
    kw = {k: v for k, v in step.items() if k != "action"}
    handlers: dict[str, Callable[[], dict[str, Any]]] = {
        "load_layout": lambda: _layout_info(c.load_layout(kw["path"])),
        "new_layout": lambda: _layout_info(c.new_layout(kw["name"], kw.get("task"))),
        "save_layout": lambda: {"path": str(c.save_layout(kw.get("name")))},
        "add_task": lambda: {
            "task": c.add_task(
                kw.get("name"),
                _inside(c, kw.get("start"), "start"),
                _inside(c, kw.get("target"), "target"),
            ).name
        },
        "remove_task": lambda: (
            c.remove_task(kw["name"]),
            {"tasks": [t.name for t in c.layout.tasks]},
        )[1],
        "select_task": lambda: {"task": c.select_task(kw["name"]).name},
        "set_start": lambda: {
            "start": list(c.set_start(_inside(c, kw["xy"], "xy"), kw.get("task")))
        },
        "set_target": lambda: {
            "target": list(c.set_target(_inside(c, kw["xy"], "xy"), kw.get("task")))
        },
        "settings": lambda: {"settings": asdict(c.set_settings(**kw))},
        "mount_tool": lambda: _mount(c, kw),
        "optimize": lambda: _optimize(c, kw.get("cancel_after"), quiet),
        "execute": lambda: {"tasks": c.execute().summary()},
        "export": lambda: {"path": str(c.export_to(kw["path"]))},
        "snapshot": lambda: _snapshot(c, Path(kw["path"])),
    }
    return handlers[step["action"]]()


def _inside(c: Any, xy: Any, key: str) -> Any:
    """`xy` unchanged when the object fits there; the panel clamps a drag, a script is refused."""
    from toolstudio.studio.state import StudioError

    if xy is None:
        return None
    (x0, x1), (y0, y1) = c.workspace_limits()
    try:
        x, y = (float(v) for v in xy)
    except (TypeError, ValueError) as exc:
        raise StudioError(f"{key} = {xy!r}: give [x, y] in metres") from exc
    if not (x0 <= x <= x1 and y0 <= y <= y1):
        clamped = [round(min(max(x, x0), x1), 4), round(min(max(y, y0), y1), 4)]
        raise StudioError(
            f"{key} = {[x, y]} m lies outside the workspace (the object's centre must stay "
            f"within x {x0:.3f}..{x1:.3f}, y {y0:.3f}..{y1:.3f} m); the nearest inside is "
            f"{clamped}"
        )
    return xy


def _layout_info(layout: Any) -> dict[str, Any]:
    return {
        "layout": layout.name,
        "tasks": [
            {"name": t.name, "start": list(t.start), "target": list(t.target)} for t in layout.tasks
        ],
    }


def _mount(c: Any, kw: dict[str, Any]) -> dict[str, Any]:
    from toolstudio.studio.state import StudioError

    if ("file" in kw) == ("random" in kw):
        raise StudioError('mount_tool takes either file = "wire.json" or random = SEED')
    wire = c.load_tool(kw["file"]) if "file" in kw else c.random_tool(int(kw["random"]))
    return {"wire": wire.family, "length_m": round(wire.length, 4)}


def _optimize(c: Any, cancel_after: int | None, quiet: bool = False) -> dict[str, Any]:
    """One optimisation on the controller, its iterations on a bar (a terminal, not --quiet)."""
    cancel_at = None if cancel_after is None else int(cancel_after)
    done = threading.Event()
    with progress("optimize", "it", quiet=quiet) as bar:

        def watch(topic: str) -> None:
            if topic != "progress":
                return
            p = c.progress
            note = "" if p.best_loss is None else f"best L {p.best_loss:.5f}"
            bar.at(p.iteration + 1, p.iterations + 1, note)
            if cancel_at is not None and p.iteration >= cancel_at and not done.is_set():
                done.set()
                c.cancel()

        stop = c.subscribe(watch)
        try:
            run = c.optimize()
        finally:
            stop()
        if not run.cancelled:
            bar.finish()
    return {
        "directory": str(run.directory),
        "loss": run.loss,
        "first_loss": c.progress.best_losses[0] if c.progress.best_losses else None,
        "iterations_run": c.progress.iteration,
        "cancelled": run.cancelled,
        "verdict": run.result.verdict,
        "verdict_text": run.result.sentence,
        "recording": str(run.recording) if run.recording else None,
        "fabricated": run.fabrication is not None,
        "warnings": list(run.warnings),
        "tasks": [
            {
                "name": t.name,
                "theta_start": t.theta_start,
                "theta_end": t.theta_end,
                "predicted_chamfer": t.predicted_chamfer,
            }
            for t in run.result.tasks
        ],
    }


def _snapshot(c: Any, path: Path) -> dict[str, Any]:
    import cv2

    from toolstudio.results import write_image
    from toolstudio.studio.state import StudioError

    frame = c.camera_frame()
    task_path = path.with_name(f"{path.stem}-task.png")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        write_image(path, cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
        write_image(task_path, c.task_image() * 255)
    except OSError as exc:
        raise StudioError(f"snapshot {path}: {exc}; give a writable .png path") from exc
    except cv2.error:
        raise StudioError(
            f"snapshot {path} failed: not an image file type; give a .png path"
        ) from None
    return {"camera": str(path), "task_image": str(task_path)}
