"""An experience file (`optimize --experience`) as LeRobot episodes: one per executed push.

Each executed move is an episode like a collected move of the training set, with the same
features: every recorded frame's θ and object position (`observation.state`), its task image
(`observation.images.task`), the tool that pushed (`observation.images.tool`) and, as every
frame's action, the θ_end the arm was commanded to. Tool-Net's samples (s_current, tool, u,
s_next) are any two frames a < b of an episode, u = (θ_a, θ_b); frames 0 and F−1 are the whole
push. So a policy or world model trained on an exported training set reads the loop's executions
unchanged. Here rather than in `data.export`: reading the file is the optimiser's code.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from toolstudio.data.export.episodes import Episode, EpisodeSource
from toolstudio.data.export.source import ExportError
from toolstudio.optimize.experience_file import ExecutedMove, ExperienceError, ExperienceFile


def _run_of_each_move(runs: list[dict], n_moves: int) -> list[int]:
    """Which run (0-based, in the file's order) appended each move; -1 where the runs' counts
    do not cover it (a file whose runs table was edited)."""
    out: list[int] = []
    for r, run in enumerate(runs):
        count = run.get("moves") if isinstance(run, dict) else None
        if isinstance(count, int) and count > 0:
            out += [r] * min(count, n_moves - len(out))
    return out + [-1] * (n_moves - len(out))


def _episode(move: ExecutedMove, tool_id: int, run: int) -> Episode:
    rec = move.record
    n = min(len(rec.thetas), len(rec.images))  # as the file stores them: θ and s together
    thetas = np.stack([np.asarray(t, np.float64) for t in rec.thetas[:n]])
    xy = [np.full(2, np.nan) if p is None else np.asarray(p, np.float64) for p in rec.positions]
    name = move.task or "unknown"
    return Episode(
        thetas=thetas,
        object_xy=np.stack(xy[:n]),
        action=thetas[-1],
        task=f"push the object with the bent-wire tool: task '{name}'",
        meta={"task": move.task, "run": run, "tool_id": tool_id, "events": ",".join(rec.events)},
        frames=np.stack([np.asarray(s, np.uint8) for s in rec.images[:n]]),
        tool_image=np.asarray(move.tool, np.uint8),
    )


def experience_source(path: Path) -> EpisodeSource:
    """The executed moves of the experience file at `path`, on the rig it names."""
    try:
        file = ExperienceFile.read(path)
    except ExperienceError as exc:
        raise ExportError(str(exc)) from exc
    runs = _run_of_each_move(file.runs, len(file.moves))
    recorded = [
        (m, r)
        for m, r in zip(file.moves, runs, strict=True)
        if min(len(m.record.thetas), len(m.record.images)) > 0
    ]
    if not recorded:
        raise ExportError(f"experience file {path} holds no executed moves; nothing to export")
    tools: dict[bytes, int] = {}
    ids = [tools.setdefault(np.packbits(m.tool > 0).tobytes(), len(tools)) for m, _ in recorded]
    info = {
        "source": "experience",
        "file": path.name,
        "rig": file.rig.to_dict(),
        "runs": file.runs,
        "n_tools": len(tools),
    }
    return EpisodeSource(
        n_joints=file.rig.arm.n_joints,
        fps=float(file.rig.sim.frames_per_move),
        episodes=[_episode(m, t, r) for (m, r), t in zip(recorded, ids, strict=True)],
        info=info,
        image_size=file.rig.workspace.image_size,
        tool_image_size=file.rig.tool.image_size,
    )
