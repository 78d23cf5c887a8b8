"""One optimisation run of the studio: the panel's settings into the run service, and the export.

The studio owns no step of the data flow: `toolstudio.run.run_layout` renders, screens reach,
optimises, fabricates and writes result.json exactly as `toolstudio optimize` does, into one
directory per run, so a run made in the studio gives the CLI's answer for the same layout and
settings and can be picked up by any later command.
"""

from __future__ import annotations

import io
import time
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

from numpy.typing import NDArray

from toolstudio.layout import Layout, slug
from toolstudio.optimize.reach import ReachScreen
from toolstudio.optimize.state import IterationState
from toolstudio.run import RunOutcome, RunSettings, run_layout
from toolstudio.run.service import RecorderFactory
from toolstudio.studio.state import RunSummary, Settings, StudioError
from toolstudio.wire import Wire
from toolstudio.world import World


def run_settings(settings: Settings, world: World | None = None) -> RunSettings:
    """The run service's settings for the panel's (the rest keep the defaults every face
    shares), in the studio's `world` (None: the layout's rig)."""
    return RunSettings(
        mode=settings.mode,
        variant=settings.variant,
        batch=settings.batch,
        iters=settings.iterations,
        seed=settings.seed,
        rounds=settings.rounds,
        experience=settings.experience or None,
        world=world,
    )


def run_optimizer(
    model: Any,
    model_name: str,
    layout: Layout,
    settings: Settings,
    tool: Wire | NDArray | None,
    trajectory: NDArray | None,
    on_iteration: Callable[[IterationState], bool],
    directory: Path,
    recorder: RecorderFactory | None = None,
    should_stop: Callable[[], bool] | None = None,
    world: World | None = None,
    screen: ReachScreen | None = None,
) -> RunOutcome:
    """The studio's one call into the run service: result and fabrication into `directory`."""
    return run_layout(
        layout,
        run_settings(settings, world),
        directory,
        model=model,
        name=model_name,
        recorder=recorder,
        should_stop=should_stop,
        on_iteration=on_iteration,
        tool=tool,
        trajectory=trajectory,
        fabricate=True,
        force=True,  # `new_run_directory` reserved it, empty
        screen=screen,
    )


def export_zip(run: RunSummary) -> bytes:
    """The fabrication outputs of a run and its result.json, as one zip."""
    if run.fabrication is None or not run.fabrication.is_dir():
        reasons = "; ".join(w for w in run.warnings if "fabricat" in w) or "no outputs"
        raise StudioError(f"the last run has no fabrication outputs ({reasons})")
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
        for path in sorted(run.fabrication.rglob("*")):
            if path.is_file():
                z.write(path, path.relative_to(run.fabrication).as_posix())
        z.write(run.directory / "result.json", "result.json")
    return buf.getvalue()


def run_stem(layout_name: str) -> str:
    """`<YYYYmmdd-HHMMSS>-<layout>`, the same stem as the run's Rerun recording."""
    return f"{time.strftime('%Y%m%d-%H%M%S')}-{slug(layout_name)}"


def new_run_directory(path: Path) -> Path:
    """Create `path`, or `path-2`, `path-3`, ... if taken: no run overwrites another."""
    for n in range(1, 10_000):
        candidate = path if n == 1 else path.with_name(f"{path.name}-{n}")
        try:
            candidate.mkdir(parents=True, exist_ok=False)
        except FileExistsError:
            continue
        return candidate
    raise StudioError(f"{path}: too many runs of that name; clean up {path.parent}")
