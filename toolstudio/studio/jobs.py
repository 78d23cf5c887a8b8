"""What the studio's workers do for Optimize and Execute, apart from the controller's state.

Each job is a function of plain values (layout, settings, the model, the rig), so the controller
only decides *when* one runs and what its outcome means for the views. Optimisation never
touches the studio's rig (the optimiser checks candidates on its own simulator); execution only
runs on the rig worker (`RigWorker`), after whatever the rig was asked to do before it.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from toolstudio.execute import (
    EXECUTION_FILE,
    Perturbation,
    execution_record,
    task_record,
    wire_info,
    write_execution,
)
from toolstudio.layout import Layout
from toolstudio.optimize.reach import ReachScreen
from toolstudio.optimize.state import IterationState
from toolstudio.rig.base import Rig
from toolstudio.studio import runs
from toolstudio.studio.execution import perturbed_trials, replay_task
from toolstudio.studio.state import ExecutionReport, RunSummary, Settings
from toolstudio.wire import Wire
from toolstudio.world import World

Say = Callable[[str, str], None]  # (text, level)


@dataclass(frozen=True)
class OptimizeJob:
    """Everything one optimisation needs, fixed when Optimize is pressed."""

    layout: Layout
    settings: Settings
    tool: Wire | NDArray | None  # trajectory mode: the fixed tool
    trajectory: NDArray | None  # tool mode: the fixed trajectories
    runs_dir: Path
    model: Any  # None for a layout the screen refuses: nothing is optimised
    model_name: str
    world: World | None = None  # where the run's check, closed loop and confirmation happen
    screen: ReachScreen | None = None  # the run service's reach screen, made when pressed


def recording_path(layout: Layout, recordings_dir: Path) -> Path:
    """The run's .rrd, reserved before the run starts: the run directory takes its stem."""
    from toolstudio.record import default_recording_path

    return default_recording_path(layout.name, recordings_dir)


def make_recorder(
    layout: Layout,
    settings: Settings,
    path: Path,
    model_name: str,
    top_k: int,
    web: Any,
    images: Any,
) -> Any:
    """The Rerun recorder of one run, given the task images the run service rendered once."""
    from toolstudio.record import RunRecorder

    meta = {k: v for k, v in asdict(settings).items() if k not in ("tool_file", "trials")}
    meta["model"] = model_name
    return RunRecorder(
        layout,
        path,
        top_k=top_k,
        task_images=images,
        meta=meta,
        web=web,
    )


def optimize(
    job: OptimizeJob,
    rrd: Path | None,
    recorder: Callable[[Any], Any] | None,
    on_iteration: Callable[[IterationState], None],
    should_stop: Callable[[], bool],
    say: Say,
) -> RunSummary:
    """Optimise, write the run's files and fabricate, all through the run service.

    The run service also ends the recording with the run's verdict, so a run made here and one
    made by `toolstudio optimize` record the same events.
    """
    t0 = time.perf_counter()
    stem = rrd.stem if rrd is not None else runs.run_stem(job.layout.name)
    directory = runs.new_run_directory(job.runs_dir / stem)
    recorders: list[Any] = []

    def factory(images: Any) -> Any:
        assert recorder is not None
        recorders.append(recorder(images))
        return recorders[-1]

    def callback(state: IterationState) -> bool:
        on_iteration(state)
        return should_stop()

    outcome = runs.run_optimizer(
        job.model,
        job.model_name,
        job.layout,
        job.settings,
        job.tool,
        job.trajectory,
        callback,
        directory,
        recorder=factory if recorder is not None else None,
        should_stop=should_stop,
        world=job.world,
        screen=job.screen,
    )
    made = recorders[0] if recorders else None
    fab = outcome.fabrication
    if fab is not None and fab.summary:
        say(f"fabricated: {fab.summary}", "info")
    return RunSummary(
        directory=directory,
        result=outcome.result,
        tool=None if outcome.solution is None else np.asarray(outcome.solution.tool, np.uint8),
        cancelled=outcome.cancelled,
        seconds=time.perf_counter() - t0,
        recording=made.path if made is not None and made.enabled else None,
        wire=None if fab is None else fab.wire,
        fabrication=None if fab is None else fab.directory,
        warnings=tuple(outcome.warnings),
        layout=job.layout,
        settings=job.settings,
    )


def execute(
    rig: Rig, run: RunSummary, settings: Settings, lock: Any, world: World | None = None
) -> ExecutionReport:
    """The run's wire on the rig, each task replayed frame by frame, then the perturbed trials.

    Runs on the rig worker; `lock` is held around each use of the rig so the views can read
    it in between. In a `world` the rig is the world's (the controller made it so) and the
    trials draw from the world's trial model; the record names the world.
    """
    perturbation = Perturbation() if world is None else world.perturbation
    layout = run.result.layout_obj()
    wire = run.wire
    assert wire is not None
    with lock:
        rig.attach_tool(wire)
    replays, summaries, records = [], {}, []
    for task, tr in zip(layout.tasks, run.result.tasks, strict=True):
        with lock:
            replays.append(replay_task(rig, task, tr.theta_start, tr.theta_end))
        ex = perturbed_trials(
            rig, rig.config, wire, tr, task, settings.trials, settings.seed, perturbation
        )
        summaries[task.name] = {} if ex is None else ex.summary()
        if ex is not None:
            nominal = replays[-1]
            records.append(
                task_record(
                    task.name,
                    tr.theta_start,
                    tr.theta_end,
                    ex,
                    nominal={
                        "final_chamfer": nominal.final_chamfer,
                        "start_chamfer": nominal.start_chamfer,
                        "events": list(nominal.events),
                    },
                )
            )
    report = ExecutionReport(tuple(replays), summaries, wire, run.directory)
    if records:  # the one execution record, as `toolstudio execute` writes it
        record = execution_record(
            records,
            wire_info(
                wire,
                "fabricated" if run.fabrication is not None else "optimizer",
                run.result.wire_sha256 if run.fabrication is not None else None,
            ),
            settings.trials,
            settings.seed,
            perturbation,
            result=str(run.directory),
            result_verdict=run.sentence,
            world=None if world is None else world.to_json(),
        )
        write_execution(run.directory / EXECUTION_FILE, record)
    return report


def optimize_summary(run: RunSummary, counter: str) -> list[tuple[str, str]]:
    """The log lines of a finished run: its verdict and loss first, then what the loop did."""
    if run.loss is None:  # refused before optimising: the verdict says why, and where instead
        return [(f"optimization refused at once, nothing optimized: {run.sentence}", "warning")]
    lines = [
        (
            f"optimization {run.sentence} · L = {run.loss:.5f} · {counter} ({run.seconds:.1f} s); "
            f"files in {run.directory}",
            "info" if run.verdict == "success" else "warning",
        )
    ]
    loop = run.result.extra.get("stats", {}).get("loop")
    if loop and len(loop["rounds"]) > 1:
        lines.append(
            (
                f"closed loop: the simulator check failed, so Tool-Net learned from "
                f"{loop['executions']} executed moves over {len(loop['rounds'])} rounds; "
                f"the answer is from round {loop['best_round'] + 1}",
                "info",
            )
        )
    lines += [(w, "warning") for w in run.warnings]
    return lines
