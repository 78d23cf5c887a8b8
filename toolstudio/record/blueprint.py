"""The Rerun layout (blueprint) of an optimisation recording, built by code.

The Python here is the source of truth; `layouts/optimization.rbl` is generated from it
(`python -m toolstudio.record.blueprint`) and the same blueprint is embedded in every recording as
its default, so `rerun recordings/<run>.rrd` opens these views in a stock viewer and
`rerun layouts/optimization.rbl <run>.rrd` does too. A blueprint applies to recordings of the same
application id, hence `APPLICATION_ID` is shared with `toolstudio.record.recorder`.

The views name entity paths only (never task names or batch sizes), so one committed `.rbl` fits
every layout: per-task images are tiled side by side inside one image, all tasks share the table.

Rerun gives every view and container a random id; here the ids are derived from the view names
(uuid5) so regenerating the file gives the same content and a diff shows real layout changes.
`.rbl` files are tied to the pinned rerun-sdk version (adjacent minor versions at best): after a
rerun upgrade, regenerate the file; `blueprint_contents` compares two files structurally.
"""

from __future__ import annotations

import argparse
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import rerun.blueprint as rrb
import rerun_bindings

APPLICATION_ID = "toolstudio"
DEFAULT_PATH = Path("layouts/optimization.rbl")

# Entity paths written by `RunRecorder` (kept here because the views are built on them). Few
# drawn entities on purpose: Rerun's web viewer draws every view each frame while it loads, so a
# layout of many views and entities takes many slow frames on software WebGL (docs/recording.md).
TABLE = "/table"  # static: the workspace, the reach, the objects (one entity)
TABLE_BEST = f"{TABLE}/best"  # the best's arm and tool at θ_start / θ_end, the tip paths
EVENTS = "/events"
CONFIG = "/config"
TOOLS = "/optim/tools"  # one mosaic per iteration: the best so far, then the batch's top-k
TASKS = "/optim/tasks"  # one mosaic per iteration: s_current | predicted | s_target per task
BEST_TOOL = "/optim/best/tool"  # data for readers (tile 0 of TOOLS), not drawn
BEST_THETA = "/optim/best/theta"  # data for readers (the arm on the table draws it), not drawn
# log10 L of the best so far, and of the batch's best, median and worst candidate, one entity:
# readable at any batch size (the viewer has no log axis, and a batch's L spans decades once
# penalties are added).
LOSS = "/optim/loss"
LOSS_SERIES = ("best so far", "best of the batch", "median", "worst")
# Every candidate's L, the best's L and the round, as data for readers, on an entity of their
# own: inside LOSS the viewer drew each candidate's L as one more line ("worst[4]", ...).
LOSS_DATA = "/data/loss"
LOSS_CANDIDATES = "candidates"  # LOSS_DATA's AnyValues: L of all B candidates
LOSS_BEST = "best"  # LOSS_DATA's AnyValues: the best so far's L
LOSS_ROUND = "round"  # LOSS_DATA's AnyValues: the closed loop's round (0 when there is one)

_ID_NAMESPACE = uuid.UUID("6f1c7d0e-5b0a-4e57-9f43-2d1f0b6a8c11")


def _table_view() -> rrb.Spatial3DView:
    # The table is drawn in metres at z = 0 (x right, y forward); a 3D view looking straight down
    # shows it the way the studio and the task images do (far edge at the top).
    return rrb.Spatial3DView(
        name="Table: best candidate at θ_start / θ_end",
        origin=TABLE,
        eye_controls=rrb.EyeControls3D(
            kind=rrb.Eye3DKind.Orbital,
            position=(0.0, 0.24, 0.62),
            look_target=(0.0, 0.24, 0.0),
            eye_up=(0.0, 1.0, 0.0),
        ),
        line_grid=rrb.LineGrid3D(visible=True, spacing=0.05),  # 5 cm squares
    )


def optimization_blueprint() -> rrb.Blueprint:
    """Table and losses on the left; the tools, the task images and the events on the right.

    Five views in three containers (19 blueprint entities, 36 before): each view and container
    is one more message the web viewer takes, and each view is drawn on every loading frame.
    """
    left = rrb.Vertical(
        _table_view(),
        rrb.TimeSeriesView(
            name="log10 L: best so far; the batch's best, median, worst", origin=LOSS
        ),
        row_shares=[3, 2],
        name="table and loss",
    )
    right = rrb.Vertical(
        rrb.Spatial2DView(name="Tools: best so far, then this iteration's top-k", origin=TOOLS),
        rrb.Spatial2DView(name="Tasks: s_current | predicted (best) | s_target", origin=TASKS),
        rrb.TextLogView(name="Events", origin=EVENTS),
        row_shares=[2, 2, 1],
        name="tools and tasks",
    )
    bp = rrb.Blueprint(
        rrb.Horizontal(left, right, column_shares=[1, 1], name="optimization"),
        # "following": a live run shows its latest iteration, a finished one opens at its end.
        rrb.TimePanel(timeline="iteration", play_state="following", state="collapsed"),
        # The views need the room more than the entity tree and the selection details do.
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        collapse_panels=False,
    )
    _stable_ids(bp.root_container, "root")
    return bp


def _stable_ids(part: Any, path: str) -> None:
    """Replace Rerun's random view/container ids by ones derived from the position in the tree."""
    name = getattr(part, "name", None) or type(part).__name__
    here = f"{path}/{name}"
    part.id = uuid.uuid5(_ID_NAMESPACE, here)
    for i, child in enumerate(getattr(part, "contents", None) or []):
        if hasattr(child, "id"):
            _stable_ids(child, f"{here}[{i}]")


@contextmanager
def blueprint_storage() -> Iterator[Any]:
    """The optimisation blueprint as a Rerun memory storage, for `set_sinks(default_blueprint=)`.

    What `rerun.blueprint.api.create_in_memory_blueprint` (rerun-sdk 0.41) does, plus the
    disconnect it lacks: its blueprint stream and memory sink hold each other, so every call
    kept two native threads alive for the rest of the process (one studio run, one leak).
    The storage is drained by the first `set_sinks` that takes it: use it once, inside the block.
    """
    from rerun.recording_stream import RecordingStream

    stream = RecordingStream._from_native(
        rerun_bindings.new_blueprint(
            application_id=APPLICATION_ID,
            make_default=False,
            make_thread_default=False,
            default_enabled=True,
        )
    )
    try:
        stream.set_time("blueprint", sequence=0)
        optimization_blueprint()._log_to_stream(stream)
        yield stream.memory_recording().storage
    finally:
        stream.disconnect()


def write_blueprint(path: str | Path = DEFAULT_PATH) -> Path:
    """Write the optimisation blueprint as an `.rbl` (no viewer needed)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    optimization_blueprint().save(APPLICATION_ID, path)
    return path


# Columns that differ between two writes of the same blueprint (timestamps, write order, row ids).
_VOLATILE_COLUMNS = {"log_time", "blueprint", "rerun.controls.RowId"}


def blueprint_contents(path: str | Path) -> dict[str, Any]:
    """The blueprint store inside an `.rbl` or `.rrd`, as comparable data.

    Returns {"application_id": ..., "entities": {entity_path: {column: values}}}; timestamps and
    the store's random recording id are left out, so two writes of the same layout compare equal
    and a recording's embedded default blueprint compares equal to `layouts/optimization.rbl`.
    Raises ValueError when the file holds no blueprint.
    """
    from rerun.chunk import RrdReader  # the catalog extra: only needed to read files back

    reader = RrdReader(Path(path))
    stores = reader.blueprints()
    if not stores:
        raise ValueError(f"{path} holds no blueprint (was it written with a default blueprint?)")
    store = stores[0]
    entities: dict[str, dict[str, Any]] = {}
    for chunk in reader.stream(store=store).to_chunks():
        batch = chunk.to_record_batch()
        cols = {
            name: batch.column(name).to_pylist()
            for name in batch.schema.names
            if name not in _VOLATILE_COLUMNS
        }
        entities.setdefault(str(chunk.entity_path), {}).update(cols)
    return {"application_id": store.application_id, "entities": entities}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m toolstudio.record.blueprint",
        description="Write the Rerun layout of optimization recordings (layouts/optimization.rbl).",
    )
    parser.add_argument("path", nargs="?", default=str(DEFAULT_PATH), help="where to write")
    parser.add_argument(
        "--check",
        action="store_true",
        help="do not write; exit 1 if the file differs from what the code builds",
    )
    args = parser.parse_args(argv)
    if args.check:
        import tempfile

        with tempfile.TemporaryDirectory() as tmp:
            fresh = write_blueprint(Path(tmp) / "fresh.rbl")
            try:
                same = blueprint_contents(fresh) == blueprint_contents(args.path)
            except (OSError, ValueError) as exc:
                print(f"{args.path}: cannot be read ({exc}); regenerate it without --check")
                return 1
        print(f"{args.path}: {'up to date' if same else 'OUT OF DATE: regenerate it'}")
        return 0 if same else 1
    print(write_blueprint(args.path))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
