"""What the studio's workers do apart from the controller's state: Execute, and the pieces of
an Optimize around its one call into the run service (its recorder, what is kept of it).

Each is a function of plain values (layout, settings, the rig), so the controller only decides
*when* one runs and what its outcome means for the views. Optimisation never touches the
studio's rig (the optimiser checks candidates on its own simulator); execution only runs on the
rig worker (`RigWorker`), after whatever the rig was asked to do before it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any, cast

import numpy as np

from toolstudio.describe import EXECUTION_FILE
from toolstudio.execute import Perturbation
from toolstudio.execution_record import execution_record, task_record, wire_info, write_execution
from toolstudio.layout import Layout
from toolstudio.rig.base import Rig
from toolstudio.run import RunOutcome
from toolstudio.studio.execution import perturbed_trials, replay_task
from toolstudio.studio.state import ExecutionReport, RunSummary, Settings
from toolstudio.world import World

Say = Callable[[str, str], None]  # (text, level)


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


def run_summary(
    outcome: RunOutcome,
    layout: Layout,
    settings: Settings,
    seconds: float,
    recording: Path | None,
) -> RunSummary:
    """What the studio keeps of a run the run service made (`run_layout`'s outcome)."""
    fab = outcome.fabrication
    return RunSummary(
        directory=cast(Path, outcome.directory),  # the studio always gives one
        result=outcome.result,
        tool=None if outcome.solution is None else np.asarray(outcome.solution.tool, np.uint8),
        cancelled=outcome.cancelled,
        seconds=seconds,
        recording=recording,
        wire=None if fab is None else fab.wire,
        fabrication=None if fab is None else fab.directory,
        warnings=tuple(outcome.warnings),
        layout=layout,
        settings=settings,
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
