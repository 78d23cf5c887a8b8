"""One optimisation run of the studio: the call into the optimiser, its files, fabrication, export.

The studio owns no step of the data flow: the optimiser (`toolstudio.optimize.optimizer`) writes
result.json, fabrication (`toolstudio.fabricate`) writes the bend template; this module only
strings them together the way `toolstudio optimize` and `toolstudio fabricate` would, into one
directory per run, so a run made in the studio can be picked up by any later command.
"""

from __future__ import annotations

import io
import time
import zipfile
from collections.abc import Callable
from contextlib import suppress
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from toolstudio.layout import Layout
from toolstudio.optimize.state import IterationState
from toolstudio.results import OptimizeResult
from toolstudio.studio.state import RunSummary, Settings, StudioError
from toolstudio.wire import Wire, WireError


@dataclass
class Fabricated:
    wire: Wire | None  # what Execute mounts: the fabricated wire, else the optimiser's own
    directory: Path | None  # the fabrication outputs, None when there are none
    warnings: list[str] = field(default_factory=list)
    summary: str = ""  # the fabrication report's one-line summary


def run_optimiser(
    model: Any,
    model_name: str,
    layout: Layout,
    settings: Settings,
    tool: Wire | NDArray | None,
    trajectory: NDArray | None,
    callback: Callable[[IterationState], bool],
    directory: Path,
    should_stop: Callable[[], bool] | None = None,
) -> tuple[OptimizeResult, NDArray[np.uint8], bool]:
    """The one call into the optimiser; writes result.json etc. into `directory`.

    Returns the result, the best tool image and whether the run was cancelled.
    """
    from toolstudio.optimize.optimizer import OptimizeConfig, Problem, optimize, write_result

    problem = Problem.from_layout(layout)
    config = OptimizeConfig(
        mode=settings.mode,
        variant=settings.variant,
        batch=settings.batch,
        iters=settings.iterations,
        seed=settings.seed,
        rounds=settings.rounds,
    )
    sol = optimize(
        model,
        problem,
        config,
        tool=tool,
        trajectory=trajectory,
        callback=callback,
        should_stop=should_stop,
    )
    result = write_result(directory, problem, layout, config, sol, model_name)
    return result, np.asarray(sol.tool, dtype=np.uint8), bool(sol.cancelled)


def fabricate_run(directory: Path, result: OptimizeResult) -> Fabricated:
    """Fabrication outputs of a run (in `directory/fabrication`) and the wire Execute mounts.

    The fabricated wire (what a person bends from the template) is preferred; when fabrication
    fails, a wire the optimiser produced itself is used, and the warnings say why.
    """
    from toolstudio.fabricate import fabricate

    out = directory / "fabrication"
    done = Fabricated(None, None)
    try:
        report = fabricate(directory, out)
        done.wire, done.summary = report.wire, report.summary()
        done.warnings += [f"fabrication: {w}" for w in report.warnings]
    except Exception as exc:  # the run's files stay; only the template is missing
        done.warnings.append(f"fabrication failed: {exc}")
    if done.wire is None and result.wire:
        with suppress(WireError):
            done.wire = Wire.load(directory / result.wire)
    done.directory = out if out.is_dir() else None
    return done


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


def slug(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "-" for c in name).strip("-.") or "layout"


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
