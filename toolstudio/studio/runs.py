"""The studio's runs on disk: the panel's settings for the run service, each run's directory,
and the export.

The studio owns no step of the data flow: `toolstudio.run.run_layout` (called once per Optimize,
`RunActions._run`) renders, screens reach, optimises, fabricates and writes result.json exactly
as `toolstudio optimize` does, into one directory per run, so a run made in the studio gives the
CLI's answer for the same layout and settings and can be picked up by any later command.
"""

from __future__ import annotations

import io
import time
import zipfile
from pathlib import Path

from toolstudio.layout import slug
from toolstudio.run import RunSettings
from toolstudio.studio.state import RunSummary, Settings, StudioError
from toolstudio.world import World


def run_settings(settings: Settings, world: World | None = None) -> RunSettings:
    """The run service's settings for the panel's (the rest keep the defaults every face
    shares), in the studio's `world` (None: the layout's rig)."""
    return settings.run_settings(world=world)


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
