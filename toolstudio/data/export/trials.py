"""Executed trials (an execution record, `execution.json`) as state-only LeRobot episodes.

One episode per trial, two frames: the start (θ_start, the object where it was placed) and the
end (θ_end, the object where it came to rest); the action of both is the task's θ_end, what the
arm was commanded to. An infeasible trial (the start was covered, the arm never moved) ends
where it started. `fps` 1: the frames are the move's two ends, one second apart.

Why no images: the record keeps none, and the intermediate frames are not recorded at all. A
re-render of the object at the recorded positions would be the simulator's nominal object, not
what the camera saw (the trial's diameter, the camera's noise; on a real rig the image is
simply gone), so presenting it as an observation would pass synthetic pictures off as data.
The positions are what was measured; the images are left to whoever needs them (the rig
config, in the result directory, renders them). Records written before the placed start was
kept (`start_xy`) give NaN there, LeRobot's and the `.tsd`'s "not known".
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from toolstudio.data.export.episodes import Episode, EpisodeSource
from toolstudio.data.export.source import ExportError
from toolstudio.describe import EXECUTION_SCHEMA_VERSION
from toolstudio.inputs import parse_json, read_input_text

FIX = "give the execution.json that toolstudio execute (or the studio's Execute) wrote"
TRIAL_FPS = 1.0


def _xy(value: Any) -> list[float]:
    """A recorded position; None (not recorded) is NaN, anything else must be two numbers."""
    if value is None:
        return [math.nan, math.nan]
    if not (isinstance(value, list) and len(value) == 2):
        raise ValueError(f"a position is {str(value)[:40]}, not [x, y]")
    return [float(v) for v in value]


def _thetas(task: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    start = np.asarray(task["theta_start"], dtype=float)
    end = np.asarray(task["theta_end"], dtype=float)
    if start.ndim != 1 or start.shape != end.shape or not len(start):
        raise ValueError(f"task {task.get('name')!r} has no θ_start / θ_end of one length")
    return start, end


def _trial_episode(task: dict[str, Any], k: int, trial: dict[str, Any], ok: float) -> Episode:
    start, end = _thetas(task)
    infeasible = bool(trial["infeasible"])
    final = _xy(trial["final_xy"])
    placed = final if infeasible else _xy(trial.get("start_xy"))
    chamfer = float(trial["chamfer"])
    events = trial.get("events", [])
    if not isinstance(events, list):
        raise ValueError("a trial's events are not a list")
    return Episode(
        thetas=np.stack([start, start if infeasible else end]),
        object_xy=np.array([placed, final]),
        action=end,
        task=f"push the object with the bent-wire tool: task '{task['name']}'",
        meta={
            "task": str(task["name"]),
            "trial": k,
            "infeasible": infeasible,
            "chamfer": chamfer,
            "success": bool(chamfer < ok),
            "events": ",".join(map(str, events)),
        },
    )


def _episodes(record: dict[str, Any]) -> list[Episode]:
    ok = float(record["success_chamfer"])
    out = []
    for task in record["tasks"]:
        if not isinstance(task, dict):
            raise ValueError("a task is not a table")
        for k, trial in enumerate(task["details"]):
            if not isinstance(trial, dict):
                raise ValueError("a trial is not a table")
            out.append(_trial_episode(task, k, trial, ok))
    if len({ep.thetas.shape[1] for ep in out}) > 1:
        raise ValueError("its tasks have different numbers of joints")
    return out


def execution_source(path: Path) -> EpisodeSource:
    """The trials of the execution record at `path`, every one checked before any is written."""
    text = read_input_text(path, "execution record", ExportError, FIX)
    record = parse_json(text, f"execution record {path}", ExportError)
    if not isinstance(record, dict) or "tasks" not in record:
        raise ExportError(f"{path} is not an execution record (no tasks); {FIX}")
    version = record.get("schema_version")
    if version != EXECUTION_SCHEMA_VERSION:
        raise ExportError(
            f"{path} is an execution record of schema {version!r}; this toolstudio exports "
            f"schema {EXECUTION_SCHEMA_VERSION}: execute the result again"
        )
    try:
        episodes = _episodes(record)
    except (KeyError, TypeError, ValueError, OverflowError) as exc:
        why = f"no {exc}" if isinstance(exc, KeyError) else f"{exc!s:.80}"
        raise ExportError(f"{path} is not an execution record ({why}); {FIX}") from None
    if not episodes:
        raise ExportError(f"{path} holds no trials; nothing to export")
    keep = ("verdict", "verdict_text", "result", "mode", "variant", "seed", "trials", "stream")
    info = {k: record.get(k) for k in keep} | {
        "source": "execution",
        "record": path.name,
        "perturbation": record.get("perturbation"),
        "success_chamfer": record.get("success_chamfer"),
        "wire": record.get("wire"),
        "world": record.get("world"),
    }
    return EpisodeSource(
        n_joints=episodes[0].thetas.shape[1], fps=TRIAL_FPS, episodes=episodes, info=info
    )
