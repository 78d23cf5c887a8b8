"""`RunRecorder`: an `IterationCallback` writing one optimisation run as a Rerun `.rrd`.

A run is read back as it went: on the timeline `iteration` the best tool so far, the distinct
top-k of the batch (the studio's rule), the losses of all candidates as one row (never one
entity per candidate: that costs ≈200 ms per iteration at B = 1000) and the arm at θ_start /
θ_end, with the static scene (`record.static`) and the default blueprint embedded. Logging stays
on the optimiser's thread (≈0.7 % of an iteration; Rerun serialises at the call, so a thread
would only copy every array), and a recording that cannot be written never stops or hangs the
run (`record.sink`). What each entity holds and what it costs: docs/recording.md.

Example::

    with RunRecorder(layout, meta={"mode": "both", "batch": 1000}) as rec:
        optimize(..., callback=rec)
    print(rec.path)
"""

from __future__ import annotations

import functools
import threading
import uuid
import warnings
from collections.abc import Callable, Mapping
from datetime import datetime
from pathlib import Path
from typing import Any, Literal

import numpy as np
import rerun as rr
import rerun_bindings
from numpy.typing import ArrayLike, NDArray

from toolstudio.atomic import no_space
from toolstudio.geometry import interpolate, joint_positions, tool_frame
from toolstudio.layout import Layout, slug
from toolstudio.optimize.shown import TOP_K, distinct_best, loss_order
from toolstudio.optimize.state import IterationState
from toolstudio.record import blueprint as bp
from toolstudio.record import sink
from toolstudio.record.compact import compact_recording, recording_damage
from toolstudio.record.drawing import (
    LABEL_ROWS,
    RecordingError,
    binary,
    grid_columns,
    task_colours,
    tile_images,
    tool_points_on_table,
    xyz,
)
from toolstudio.record.paths import DEFAULT_DIRECTORY, default_recording_path
from toolstudio.record.static import (
    GHOST_ALPHA,
    LOSS_COLOURS,
    log_annotations,
    log_settings,
    log_table,
    tile_boxes,
)
from toolstudio.record.web import WebViewer

DEFAULT_TOP_K = TOP_K
Ending = Literal["finished", "cancelled", "failed"]
# event prefix and level of each ending, how a recording ended (the prefixes are what readers of
# the file match on; a run's verdict is `results.Verdict`, said in an event before it)
_ENDINGS: dict[str, tuple[str, str]] = {
    "finished": ("finish", "INFO"),
    "cancelled": ("cancel", "WARN"),
    "failed": ("error: the run failed", "ERROR"),
}
_Z_ARM = 0.004  # the arm and the tool are drawn just above the table (z = 0) and the objects
_TIP_PATH_STEPS = 24
_LOG_FLOOR = 1e-12  # log10 of a loss of 0 is drawn at -12, not -inf
_BORDER_GREY = 70  # between the tiles of the tools' and the tasks' images


class RecordingLostWarning(UserWarning):
    """The recording could not be written; the run went on without it."""


class RunRecorder:
    """Records one optimisation run; call it with every `IterationState`, then `close()` it.

    Thread-safe: the optimiser's worker calls it while a GUI thread may log events (`warning`,
    `finish`); every log happens under one lock at the iteration last seen.
    """

    def __init__(
        self,
        layout: Layout,
        path: str | Path | None = None,
        *,
        directory: str | Path = DEFAULT_DIRECTORY,
        top_k: int = DEFAULT_TOP_K,
        task_images: Any = None,
        meta: Mapping[str, Any] | None = None,
        web: WebViewer | None = None,
        recording_id: str | None = None,
        on_lost: Callable[[str], None] | None = None,
    ) -> None:
        """
        layout: the tasks being optimised (names, start/target, rig).
        path: the `.rrd` to write; default `<directory>/<time>-<layout>.rrd`.
        top_k: how many of the batch's best candidates to show per iteration (≥ 1).
        task_images: (s_current, s_target), each (n_tasks, H, W), or the optimiser's
            `Problem.images`; default rendered from the layout by the simulated camera (pass
            the images the optimiser uses, e.g. the real camera's on the real rig).
        meta: run settings shown in the viewer (mode, variant, batch, seed, model, ...).
        web: a `serve_web()` viewer to stream to as well.
        on_lost: told, in one line, when the recording cannot be written (a full disk) and the
            run goes on without it; default a `RecordingLostWarning`.
        """
        if top_k < 1:
            raise RecordingError(f"top_k must be ≥ 1 (candidates shown per iteration), got {top_k}")
        self.layout = layout
        self.rig = layout.rig
        self.top_k = top_k
        self.meta = dict(meta or {})
        self.web = web
        self.recording_id = recording_id or uuid.uuid4().hex
        self.task_names = tuple(t.name for t in layout.tasks)
        self._lock = threading.RLock()
        self._closed = False
        self._finished = False
        self._iteration = 0
        self._last: IterationState | None = None
        self._round: int | None = None
        self.iterations_logged = 0
        self.on_lost = on_lost
        self.lost: str | None = None  # why the recording could not be written

        # No local name for the stream: `_release` must hold its last reference.
        self._rec: rr.RecordingStream | None = rr.RecordingStream(
            bp.APPLICATION_ID, recording_id=self.recording_id
        )
        self.enabled = bool(rr.is_enabled(self._rec))  # False under RERUN=off
        if not self.enabled:
            self._release()
            stem = f"{datetime.now():%Y%m%d-%H%M%S}-{slug(layout.name)}"
            self.path = Path(path) if path is not None else Path(directory) / f"{stem}.rrd"
            return
        try:
            current, target = self._task_images(task_images)
            self._start(path, directory, current, target)
        except BaseException:
            self._release()  # a refused recorder keeps no threads either
            raise

    def _start(
        self,
        path: str | Path | None,
        directory: str | Path,
        current: NDArray[np.uint8],
        target: NDArray[np.uint8],
    ) -> None:
        if path is not None:
            self.path = Path(path)
            self.path.parent.mkdir(parents=True, exist_ok=True)
        else:
            self.path = default_recording_path(self.layout.name, directory)
        rec = self._rec
        assert rec is not None
        sinks: list[Any] = [rr.FileSink(self.path)]
        if self.web is not None:
            sinks.append(rr.GrpcSink(self.web.grpc_url))

        def connect() -> None:
            with bp.blueprint_storage() as storage:
                rerun_bindings.set_sinks(
                    sinks, default_blueprint=storage, recording=rec.to_native()
                )
            rec.flush(timeout_sec=sink.SINK_TIMEOUT_S)  # raises once the file-writer thread died

        error = sink.bounded(connect)
        if error is not None:
            self._lose(error)
            return
        rec.send_recording_name(f"{self.layout.name} ({self.path.stem})")
        self._current, self._target = current, target
        log_annotations(rec)
        log_table(rec, self.layout)
        log_settings(rec, self.layout, self.meta, self.path)
        with self._lock:
            rec.set_time("iteration", sequence=0)
            tasks = ", ".join(self.task_names)
            settings = ", ".join(f"{k}={v}" for k, v in self.meta.items())
            rec.log(
                bp.EVENTS,
                rr.TextLog(
                    f"start: layout '{self.layout.name}', tasks {tasks}"
                    + (f"; {settings}" if settings else ""),
                    level="INFO",
                ),
            )

    @property
    def url(self) -> str | None:
        """The web viewer's address when streaming to one."""
        return self.web.url if self.web else None

    def _task_images(self, given: Any) -> tuple[NDArray[np.uint8], NDArray[np.uint8]]:
        n, size = len(self.layout.tasks), self.rig.workspace.image_size
        if hasattr(given, "s_current") and hasattr(given, "s_target"):  # optimize's TaskImages
            given = (given.s_current, given.s_target)
        if given is None:
            from toolstudio.rig.sim import render_object_image  # pymunk only when needed

            current = [render_object_image(self.rig, t.start) for t in self.layout.tasks]
            target = [render_object_image(self.rig, t.target) for t in self.layout.tasks]
            return binary(current), binary(target)
        out = []
        for name, imgs in zip(("s_current", "s_target"), given, strict=True):
            arr = np.asarray(imgs)
            if arr.ndim == 2:
                arr = arr[None]
            if arr.shape != (n, size, size):
                raise RecordingError(
                    f"task_images {name}: expected ({n}, {size}, {size}) for the layout's "
                    f"{n} task(s), got {arr.shape}"
                )
            out.append(binary(arr))
        return out[0], out[1]

    # -- per iteration -------------------------------------------------------------------------
    def __call__(self, state: IterationState) -> None:
        """Log one iteration (the `IterationCallback` protocol; never asks to stop)."""
        with self._lock:
            if self._closed:
                raise RecordingError(
                    f"{self.path}: recorder already closed; create a new RunRecorder per run"
                )
            self._last = state
            self._iteration = int(state.iteration)
            if self._rec is None:
                return
            self._log_iteration(self._rec, state)
            self.iterations_logged += 1

    def _log_iteration(self, rec: rr.RecordingStream, state: IterationState) -> None:
        rec.set_time("iteration", sequence=self._iteration)
        self._log_round(rec, int(state.round))
        losses = np.asarray(state.losses, dtype=np.float64).reshape(-1)
        best = state.best
        self._log_losses(rec, losses, float(best.loss))
        rec.log(bp.BEST_TOOL, rr.SegmentationImage(binary(best.tool)))
        u = np.asarray(best.u, dtype=np.float64).reshape(len(self.task_names), -1)
        rec.log(bp.BEST_THETA, rr.Scalars(np.degrees(u).reshape(-1)))
        self._log_table(rec, best.tool, u)
        self._log_tools(rec, state, losses)
        self._log_tasks(rec, np.asarray(best.prediction, dtype=np.float32))

    def _log_round(self, rec: rr.RecordingStream, r: int) -> None:
        """A closed loop's rounds drawn as rounds: the loss lines change colour (which breaks
        them) at each round's first iteration, and an event says where it starts."""
        if r == self._round:
            return
        if self._round is not None:
            rec.log(bp.EVENTS, rr.TextLog(f"round {r + 1}: starts at iteration {self._iteration}"))
        self._round = r
        rec.log(bp.LOSS, rr.SeriesLines.from_fields(colors=LOSS_COLOURS[r % len(LOSS_COLOURS)]))

    def _log_losses(
        self, rec: rr.RecordingStream, losses: NDArray[np.float64], best: float
    ) -> None:
        """log10 L of the best so far and of the batch's best, median and worst (drawn), with
        every candidate's L, the best's L and the round as data beside it (`bp.LOSS_DATA`)."""
        finite = losses[np.isfinite(losses)]
        band = np.quantile(finite, [0.0, 0.5, 1.0]) if len(finite) else np.full(3, np.nan)
        drawn = np.log10(np.maximum(np.concatenate([[best], band]), _LOG_FLOOR))
        values: dict[str, Any] = {
            bp.LOSS_CANDIDATES: losses,
            bp.LOSS_BEST: best,
            bp.LOSS_ROUND: self._round or 0,
        }
        rec.log(bp.LOSS, rr.Scalars(drawn))
        rec.log(bp.LOSS_DATA, rr.AnyValues(**values))

    def _log_tools(
        self, rec: rr.RecordingStream, state: IterationState, losses: NDArray[np.float64]
    ) -> None:
        """The best so far, then the top-k distinct candidates of this iteration's batch (the
        studio's rule), as one image: each tile labelled with its rank in the batch and its
        loss, short enough to fit under a 64-pixel tile (the batch index is not shown)."""
        shown = distinct_best(state.tools, losses, self.top_k)
        rank = np.argsort(loss_order(losses))
        tools = np.concatenate(
            [binary(state.best.tool)[None], binary(np.asarray(state.tools)[shown])]
        )
        mosaic, origins = tile_images(
            tools * np.uint8(255),
            cols=grid_columns(len(tools)),
            fill=_BORDER_GREY,
            row_gap=LABEL_ROWS,
        )
        labels = [f"best {state.best.loss:.3g}"] + [
            f"#{rank[i] + 1} {losses[i]:.3g}" for i in shown
        ]
        rec.log(
            bp.TOOLS,
            rr.Image(mosaic, color_model="L"),
            tile_boxes(origins, tools.shape[1:], labels),
        )

    def _log_tasks(self, rec: rr.RecordingStream, prediction: NDArray[np.float32]) -> None:
        """Per task one row: s_current, the best's predicted image, s_target (one image)."""
        pred = (np.clip(prediction.reshape(-1, *prediction.shape[-2:]), 0.0, 1.0) * 255).astype(
            np.uint8
        )
        rows = [
            img
            for k in range(len(self.task_names))
            for img in (self._current[k] * np.uint8(255), pred[k], self._target[k] * np.uint8(255))
        ]
        mosaic, origins = tile_images(np.stack(rows), cols=3, fill=_BORDER_GREY, row_gap=LABEL_ROWS)
        labels = [
            f"{n} {w}" for n in self.task_names for w in ("s_current", "predicted", "s_target")
        ]
        rec.log(
            bp.TASKS, rr.Image(mosaic, color_model="L"), tile_boxes(origins, rows[0].shape, labels)
        )

    def _log_table(self, rec: rr.RecordingStream, tool: ArrayLike, u: NDArray[np.float64]) -> None:
        """The best's arm and tool at θ_start (opaque) and θ_end (translucent), and the tool
        tip's path between them: one entity, strips and points."""
        rig = self.rig
        n = rig.arm.n_joints
        colours = task_colours(len(self.task_names))
        pixel = tool_frame(rig).pixel_size[0]
        strips, strip_colours, labels, points, point_colours = [], [], [], [], []
        for which, sl, alpha in (
            ("start", slice(0, n), 255),
            ("end", slice(n, 2 * n), GHOST_ALPHA),
        ):
            for th, name, rgb in zip(u[:, sl], self.task_names, colours, strict=True):
                rgba = (*rgb, alpha)
                strips.append(xyz(joint_positions(rig, th), _Z_ARM))
                strip_colours.append(rgba)
                labels.append(f"{name} θ_{which}")
                wire = tool_points_on_table(rig, tool, th)
                points.append(xyz(wire, _Z_ARM) if len(wire) else np.zeros((0, 3), np.float32))
                point_colours += [rgba] * len(wire)
        radii = [rig.arm.link_radius / 2] * len(strips)
        for th, name, rgb in zip(u, self.task_names, colours, strict=True):
            path = joint_positions(rig, interpolate(th[:n], th[n:], _TIP_PATH_STEPS))[:, -1]
            strips.append(xyz(path, _Z_ARM))
            strip_colours.append((*rgb, 255))
            labels.append(f"{name} tip path")
            radii.append(0.001)
        rec.log(
            bp.TABLE_BEST,
            rr.LineStrips3D(
                strips, radii=radii, colors=strip_colours, labels=labels, show_labels=False
            ),
            rr.Points3D(
                np.concatenate(points),
                radii=pixel / 2,
                colors=np.array(point_colours, np.uint8).reshape(-1, 4),
            ),
        )

    # -- events ----------------------------------------------------------------------------------
    def event(self, text: str, level: str = "INFO") -> None:
        """A text event at the iteration last recorded (any thread)."""
        with self._lock:
            if self._closed or self._rec is None:
                return
            self._rec.set_time("iteration", sequence=self._iteration)
            self._rec.log(bp.EVENTS, rr.TextLog(text, level=level))

    def warning(self, text: str) -> None:
        """E.g. a reachability warning of the optimiser or the studio."""
        self.event(text, "WARN")

    def finish(self, ending: Ending, message: str | None = None) -> None:
        """The run's last event, written once: "finished" (INFO), "cancelled" (WARN) or "failed"
        (ERROR), with `message` or, when None, what the recorder saw.

        The event reads `finish: …`, `cancel: …` or `error: the run failed: …`. A "finished"
        run without a message whose last iteration is short of its C_iter is logged as
        cancelled: call `finished(complete=True)` when the caller knows it is complete.
        """
        if ending not in _ENDINGS:
            raise RecordingError(f"ending must be one of {', '.join(_ENDINGS)}, not {ending!r}")
        if ending == "finished":
            self.finished(message)
            return
        if ending == "cancelled" and message is None:
            message = "cancelled by the user"
        prefix, level = _ENDINGS[ending]
        where = self._where() if ending == "cancelled" else ""
        self._finish(f"{prefix}: {message}{where}", level)

    def cancelled(self, reason: str = "cancelled by the user") -> None:
        """Log that the run was stopped early (the studio's Cancel, Ctrl-C)."""
        self.finish("cancelled", reason)

    def finished(self, text: str | None = None, *, complete: bool = False) -> None:
        """Log the finish event (`close()` does it when nobody did).

        A run whose last recorded iteration is short of its C_iter is logged as cancelled, unless
        the caller knows it is `complete` (a closed loop that succeeded before its last round).
        """
        with self._lock:
            last = self._last
            if text is not None:
                self._finish(text if text.startswith("finish") else f"finish: {text}", "INFO")
            elif last is None:
                self._finish("finish: no iteration was recorded", "WARN")
            elif last.iteration < last.iterations and not complete:
                self.cancelled(f"stopped at iteration {last.iteration} of {last.iterations}")
            else:
                b = last.best
                ran = (
                    f"{last.iteration} of {last.iterations} iterations"
                    if last.iteration >= last.iterations
                    else f"{last.iteration} iterations (the closed loop succeeded early)"
                )
                self._finish(
                    f"finish: best L={b.loss:.6g} at iteration {b.iteration} (candidate "
                    f"{b.index}) after {ran}",
                    "INFO",
                )

    def failed(self, error: BaseException | str) -> None:
        """Log that the run failed (an exception of the optimiser, the model, the rig)."""
        text = error if isinstance(error, str) else f"{type(error).__name__}: {error}"
        self.finish("failed", text)

    def _finish(self, text: str, level: str) -> None:
        with self._lock:
            if self._finished:
                return
            self._finished = True
            self.event(text, level)

    def _where(self) -> str:
        last = self._last
        if last is None:
            return " (before the first iteration)"
        return f" (best L={last.best.loss:.6g} at iteration {last.best.iteration})"

    # -- lifetime ----------------------------------------------------------------------------------
    def close(self) -> Path:
        """Log the finish event if needed, flush, write the footer, free Rerun's threads and
        compact the file (`toolstudio.record.compact`)."""
        with self._lock:
            if self._closed:
                return self.path
            self.finished()
            self._closed = True
            self._release()
            if self.enabled and self.lost is None:
                damage = recording_damage(self.path)
                if damage is not None:
                    self._lose(OSError(damage))
                else:
                    compact_recording(self.path)  # few large chunks: the web viewer loads it fast
            return self.path

    def _release(self) -> None:
        rec, self._rec = self._rec, None
        if rec is None:
            return
        if self.enabled:
            error = sink.bounded(functools.partial(sink.close_stream, rec))
            if error is not None:
                self._rec = rec
                self._lose(error)
                return
        del rec  # the last reference: the stream becomes an orphan Rerun can free
        sink.bounded(sink.release_streams)

    def _lose(self, error: BaseException) -> None:
        """The file sink failed: drop the stream without waiting on it, remove the partial
        file (it would read as the run's recording) and say so once."""
        rec, self._rec = self._rec, None
        if rec is not None:
            sink.abandon(rec)
            rr.unregister_shutdown()  # Rerun's exit flush would wait on that sink for ever
        if self.lost is not None:
            return
        if sink.disk_full(self.path, error):
            why = no_space(self.path, "--rrd")
        else:
            why = f"Rerun could not write the recording {self.path} ({error})"
        self.lost = f"{why}; the run goes on without the recording"
        self.path.unlink(missing_ok=True)
        if self.on_lost is not None:
            self.on_lost(self.lost)
        else:
            warnings.warn(self.lost, RecordingLostWarning, stacklevel=3)

    def __enter__(self) -> RunRecorder:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb) -> None:
        if exc_type is KeyboardInterrupt:
            self.cancelled("interrupted (Ctrl-C)")
        elif exc is not None:
            self.failed(exc)
        self.close()
