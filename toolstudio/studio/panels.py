"""The studio's control panel: layout, settings, run, execute, export, as viser GUI handles.

Each folder is built by one `_build_*` method that keeps its handles private; every callback only
calls a controller method through `guard` (which turns a refusal into a notification for the
tab that clicked), so the panel holds no state of its own and several tabs stay in agreement.
`sync()` writes the controller's values back into the widgets; writes made while syncing are
not echoed back to the controller (a thread-local flag), so no update loops.
"""

from __future__ import annotations

import html
import threading
from collections.abc import Callable
from typing import Any

import numpy as np
import viser
import viser.uplot

from toolstudio.optimize.variants import TOOLSTUDIO, variant_of
from toolstudio.results import Confirmation, Verdict
from toolstudio.studio.controller import StudioController
from toolstudio.studio.scene import PLAN_RGB, TIP_RGB, rgb_image
from toolstudio.studio.state import ALIASES, BOUNDS, FIXED_TOOLS, MODES, VARIANTS, StudioError

Guard = Callable[[Any, Callable[[], Any]], bool]  # (event or None, action) → done (not refused)
_NEW = "(current, unsaved)"
LOSS_TITLE = "loss L"
# The settings a script can set that the panel shows no field for, and why.
NO_WIDGET = {
    "experience": "a file every run appends its executions to and learns from: a script names "
    "it once, in the open, rather than a field a stray edit points elsewhere",
}

# The headline's colour per state: a verdict a user must not miss before Execute.
HEADLINE_RGB = {
    Verdict.SUCCESS: "#2f9e44",
    Verdict.FAILED_CHECK: "#e03131",
    Verdict.OUT_OF_REACH: "#f08c00",
    Verdict.CANCELLED: "#868e96",
    "out of date": "#5c5f66",  # an answer for an earlier layout or settings
}
# Symbols drawn in the panel: each has a glyph in the fonts of a bare Debian/Chromium (DejaVu);
# the emoji forms (✅, ❌, ⚠️) need a colour-emoji font and draw as an empty box without one.
GLYPHS = {"ok": "✓", "warning": "⚠", "error": "✗"}
PLAN_LEGEND = (
    "<small>Plan on the table: "
    f"<b style='color:rgb{PLAN_RGB['start']}'>━ arm at θ_start</b> · "
    f"<b style='color:rgb{PLAN_RGB['end']}'>━ arm at θ_end</b> · "
    f"<b style='color:rgb{TIP_RGB}'>━ path of the tip</b></small>"
)


def _shown(value: int | None) -> str:
    """A whole-number setting in its field: None (the variant's default) is an empty one."""
    return "" if value is None else str(value)


def headline_html(state: str, note: str) -> str:
    """The status line at the top of the panel: the run's verdict (or state) in colour."""
    colour = HEADLINE_RGB.get(state, "#4dabf7")
    return (
        f"<div style='padding:6px 10px;border-radius:6px;background:{colour};color:white'>"
        f"<b style='font-size:1.15em'>{html.escape(state.replace('_', ' ').upper())}</b><br>"
        f"<small>{html.escape(note)}</small></div>"
    )


def running_headline(status: str, p: Any, loss: str = "") -> str:
    """The headline while a job runs: the best checked answer so far with its verdict and rate
    where a closed-loop round has one (`Progress.answer`), else the status; then the phase."""
    if p.answer is None:
        return headline_html(status, f"{p.banner}{loss}")
    result = p.answer.result
    sentence = result.sentence.split(": ", 1)[-1]
    return headline_html(
        result.verdict,
        f"best checked answer so far (round {p.answer.round + 1}): {sentence} · "
        f"still refining: {p.banner}",
    )


def _answer_note(run: Any) -> str:
    """Below the buttons, for an answer that is not a success: what Execute and Export mean for
    it, or (refused, nothing optimised) what to do instead."""
    if run is None:
        return ""
    if run.loss is None:
        return (
            f"{GLYPHS['warning']} **{run.sentence}**: nothing was optimized; move the target "
            "(e.g. to the nearest reachable one) and press Optimize again"
        )
    return (
        f"{GLYPHS['warning']} **{run.sentence}**: Execute shows how this answer does, "
        f"the export is marked `{run.verdict.replace('_', '-').upper()}`"
    )


class ControlPanel:
    def __init__(
        self,
        gui: viser.GuiApi,
        controller: StudioController,
        guard: Guard,
        on_export: Callable[[Any], None],
        refresh: Callable[[], None],
        rerun_url: str | None = None,
    ) -> None:
        self.gui = gui
        self.refresh = refresh
        self.c = controller
        self.guard = guard
        self.on_export = on_export
        self.rerun_url = rerun_url
        self._local = threading.local()
        # every setting's widget by its `Settings` name; the whole-number ones by the name read
        self.widgets: dict[str, Any] = {}
        self._wholes: dict[str, viser.GuiTextHandle] = {}

    # -- helpers -------------------------------------------------------------------------------------
    @property
    def _syncing(self) -> bool:
        return getattr(self._local, "syncing", False)

    def _bind(self, handle: Any, action: Callable[[Any], Any]) -> None:
        """On a user's change of `handle`, call `action(value)` through the guard."""

        @handle.on_update
        def _(event: Any) -> None:
            # A refused value is put back to the controller's (no widget shows what is not so).
            if not self._syncing and not self.guard(event, lambda: action(handle.value)):
                self.refresh()

    def _whole(
        self, label: str, name: str, hint: str | None = None, optional: bool = False
    ) -> viser.GuiTextHandle:
        """A whole-number setting as a text field the studio parses. viser's number field sends
        nothing for letters (the field goes blank while the old value stays in force, without a
        word); here letters are answered in the panel and the field shows the value in force
        again. An empty field changes nothing (a value being retyped), or for an `optional`
        setting is its default (None: the variant's)."""
        bound = BOUNDS[ALIASES.get(name, name)]  # the one range `RunSettings` checks
        handle = self.gui.add_text(
            label,
            _shown(getattr(self.c.settings, name)),
            hint="; ".join(h for h in (hint, bound.describe()) if h),
        )

        def parse(text: str) -> None:
            text = text.strip()
            if not text:
                if optional:
                    self.c.set_settings(**{name: None})
                return
            try:
                value = int(text)
            except ValueError:
                raise StudioError(
                    f"{name}: {text!r} is not a whole number; type {bound.describe()}"
                ) from None
            self.c.set_settings(**{name: value})

        self._bind(handle, parse)
        self._wholes[name] = self.widgets[ALIASES.get(name, name)] = handle
        return handle

    def _click(self, button: viser.GuiButtonHandle, action: Callable[[Any], Any]) -> None:
        @button.on_click
        def _(event: Any) -> None:
            self.guard(event, lambda: action(event))

    # -- building --------------------------------------------------------------------------------
    def setup(self) -> None:
        gui = self.gui
        gui.configure_theme(
            control_width="large", dark_mode=True, show_logo=False, show_share_button=False
        )
        gui.main_panel.dock_right()
        self.headline = gui.add_html(headline_html("idle", "no run yet: press Optimize"))
        self.status = gui.add_markdown("**toolstudio** · a robot designs its own tool")
        self.world_md = gui.add_markdown(self.c.world_line)  # fixed when the studio starts
        self._build_run()
        self._build_settings()
        self._build_layout()
        self.log = gui.add_markdown("")
        self.sync()

    def _build_layout(self) -> None:
        gui, c = self.gui, self.c
        with gui.add_folder("Layout & tasks"):
            self.layout_choice = gui.add_dropdown(
                "Layout", [_NEW, *c.layout_names()], initial_value=_NEW, hint="layouts/*.toml"
            )
            self.load_btn = gui.add_button("Load layout", icon=viser.Icon.FOLDER_OPEN)
            self.layout_name = gui.add_text("Name", c.layout.name)
            self.save_btn = gui.add_button("Save layout", icon=viser.Icon.DEVICE_FLOPPY)
            self.task_choice = gui.add_dropdown("Task", [t.name for t in c.layout.tasks])
            # No min/max on the fields: the browser would clamp without a word; the studio
            # clamps into the workspace and says what it changed.
            task = c.selected_task
            self.start_xy = gui.add_vector2(
                "START x, y (m)",
                task.start,
                step=0.005,
                hint="where the object stands; the handle on the table moves with it. Outside "
                "the workspace: clamped, and the log says so; letters: ignored (the studio keeps "
                "the last valid value)",
            )
            self.target_xy = gui.add_vector2(
                "TARGET x, y (m)",
                task.target,
                step=0.005,
                hint="where the object should end",
            )
            self.add_task_btn = gui.add_button("Add task", icon=viser.Icon.PLUS)
            self.remove_task_btn = gui.add_button("Remove task", icon=viser.Icon.TRASH, color="red")
            self.reach_md = gui.add_markdown("")

        def load(_event: Any) -> None:
            if self.layout_choice.value != _NEW:
                c.open_layout(self.layout_choice.value)

        self._click(self.load_btn, load)
        self._click(self.save_btn, lambda _e: c.save_layout(self.layout_name.value))
        self._bind(self.task_choice, c.select_task)
        self._bind(self.start_xy, lambda v: c.set_start(v))
        self._bind(self.target_xy, lambda v: c.set_target(v))
        self._click(self.add_task_btn, lambda _e: c.add_task())
        self._click(self.remove_task_btn, lambda _e: c.remove_task())

    def _build_settings(self) -> None:
        gui, c = self.gui, self.c
        s = c.settings
        with gui.add_folder("Settings"):
            self.mode = gui.add_dropdown(
                "Mode",
                MODES,
                initial_value=s.mode,
                hint="what is optimized: the tool, the trajectory, or both",
            )
            self.variant = gui.add_dropdown(
                "Variant",
                VARIANTS,
                initial_value=s.variant,
                hint="toolstudio: wire candidates, feasible starts; paper: as written",
            )
            self._build_counts()
            self.fixed_tool = gui.add_dropdown(
                "Fixed tool",
                FIXED_TOOLS,
                initial_value=s.fixed_tool,
                hint="the tool trajectory mode keeps",
            )
            self.tool_file = gui.add_text(
                "Tool file", s.tool_file, hint="wire .json or 64×64 tool .png"
            )
            self.random_btn = gui.add_button("Mount a random tool", icon=viser.Icon.DICE)
        self.widgets |= {
            "mode": self.mode,
            "variant": self.variant,
            "fixed_tool": self.fixed_tool,
            "tool_file": self.tool_file,
        }
        self._bind(self.mode, lambda v: c.set_settings(mode=v))
        self._bind(self.variant, lambda v: c.set_settings(variant=v))
        self._bind(self.fixed_tool, lambda v: c.set_settings(fixed_tool=v))
        self._bind(self.tool_file, lambda v: c.set_settings(tool_file=v))
        self._click(
            self.random_btn,
            lambda _e: c.random_tool(int(np.random.default_rng().integers(1 << 31))),
        )

    def _build_counts(self) -> None:
        """The whole-number settings, in the order a user tunes a run: its size, its loop, its
        check and confirmation, its seed."""
        self.batch = self._whole("Batch", "batch", hint="candidates per iteration")
        self.population = self._whole(
            "Population",
            "population",
            hint=f"trajectory mode, {TOOLSTUDIO.name}: candidates per iteration; empty: "
            f"the batch / {TOOLSTUDIO.trajectory_share}",
            optional=True,
        )
        self.iterations = self._whole("Iterations", "iterations")
        self.rounds = self._whole(
            "Loop rounds",
            "rounds",
            hint="toolstudio: when the simulator check fails, learn from it and optimize again",
        )
        self.verify = self._whole(
            "Simulator check",
            "verify",
            hint="toolstudio: top candidates executed in the simulator before the answer "
            "is picked; 0 trusts the model alone",
        )
        self.confirm = self._whole(
            "Confirmation trials",
            "confirm",
            hint="fresh trials per task of the made wire: they decide the verdict",
        )
        self.seed = self._whole("Seed", "seed")

    def _build_run(self) -> None:
        gui, c = self.gui, self.c
        with gui.add_folder("Optimize & execute"):
            self.optimize_btn = gui.add_button(
                "Optimize", icon=viser.Icon.PLAYER_PLAY, color="green"
            )
            self.cancel_btn = gui.add_button(
                "Cancel", icon=viser.Icon.PLAYER_STOP, color="red", disabled=True
            )
            self.progress_bar = gui.add_progress_bar(0.0, animated=False)
            self.progress_md = gui.add_markdown("no run yet")
            self.loss_plot = gui.add_uplot(
                data=(np.zeros(1), np.full(1, np.nan), np.full(1, np.nan)),
                series=(
                    viser.uplot.Series(label="iteration"),
                    viser.uplot.Series(label="best L", stroke="#4dabf7", width=2),
                    viser.uplot.Series(label="batch min", stroke="#adb5bd", width=1),
                ),
                title=LOSS_TITLE,
                scales={"x": viser.uplot.Scale(time=False, auto=True)},
                # No live values: uPlot shows "--" for them whenever the cursor is off the chart;
                # the numbers are in the line above, the legend names the colours.
                legend={"live": False},
                padding=(12, 24, 0, 0),  # room for the top tick label
                aspect=2.0,
            )
            self.legend = gui.add_html(PLAN_LEGEND, visible=False)
            size = c.config.tool.image_size
            self.best_tool = gui.add_image(
                np.zeros((size * 2, size * 2, 3), np.uint8), label="best tool t (during Optimize)"
            )
            self.answer_md = gui.add_markdown("")
            self.execute_btn = gui.add_button("Execute", icon=viser.Icon.ROBOT, disabled=True)
            self.trials = self._whole(
                "Execute trials",
                "trials",
                hint="Execute's fresh perturbed trials per task (the answer does not change)",
            )
            self.execution_md = gui.add_markdown("")
            self.export_btn = gui.add_button(
                "Export bend template", icon=viser.Icon.DOWNLOAD, disabled=True
            )
            if self.rerun_url:
                gui.add_markdown(f"[Open the live Rerun viewer]({self.rerun_url})")
        self._click(self.optimize_btn, lambda _e: c.start_optimize())
        self._click(self.cancel_btn, lambda _e: c.cancel())
        self._click(self.execute_btn, lambda _e: c.start_execute())
        self._click(self.export_btn, self.on_export)

    # -- syncing from the controller ---------------------------------------------------------------
    def sync(self, topics: set[str] | None = None) -> None:
        """Write the controller's state into the widgets (all of it, or only what `topics` touch)."""
        every = topics is None
        topics = topics or set()
        self._local.syncing = True
        try:
            if every or "settings" in topics:
                self._sync_settings()
            if every or topics & {"layout"}:
                self._sync_layout()
            if every or topics & {"run", "progress", "layout", "settings"}:
                self._sync_run()
            if every or topics & {"run", "execution"}:
                self._sync_execution()
            if every or "message" in topics:
                self._sync_log()
        finally:
            self._local.syncing = False

    # viser defines each input's `value` setter apart from its getter, so mypy reads `value` as
    # read-only: the `type: ignore[misc]` on the assignments below are for that alone.
    def _sync_settings(self) -> None:
        s = self.c.settings
        self.mode.value, self.variant.value = s.mode, s.variant  # type: ignore[misc]
        for name, handle in self._wholes.items():
            handle.value = _shown(getattr(s, name))  # type: ignore[misc]
        self.fixed_tool.value, self.tool_file.value = s.fixed_tool, s.tool_file  # type: ignore[misc]
        self.fixed_tool.disabled = s.mode != "trajectory"
        # the population is trajectory mode's, of a variant whose candidates are wires
        self.population.disabled = s.mode != "trajectory" or not variant_of(s.variant).wires
        self.tool_file.disabled = s.mode != "trajectory" or s.fixed_tool != "file"

    def _sync_layout(self) -> None:
        c = self.c
        names = [t.name for t in c.layout.tasks]
        self.task_choice.options = names
        task = c.selected_task
        self.task_choice.value = task.name  # type: ignore[misc]
        self.start_xy.value, self.target_xy.value = task.start, task.target  # type: ignore[misc]
        self.layout_name.value = c.layout.name  # type: ignore[misc]
        self.layout_choice.options = [_NEW, *c.layout_names()]
        self.remove_task_btn.disabled = len(names) < 2
        bad = c.unreachable_tasks()
        lines = [f"{GLYPHS['warning']} **{n}: out of reach** — {r}" for n, r in bad.items()]
        lines += [f"{GLYPHS['warning']} **{n}:** {r}" for n, r in c.start_on_wire().items()]
        if not bad:
            lines.insert(0, f"{GLYPHS['ok']} {len(names)} task(s), all within reach")
        self.reach_md.content = "\n\n".join(lines)

    def _sync_run(self) -> None:
        c = self.c
        status, p, run = c.status, c.progress, c.last_run
        optimizing = status == "optimizing"
        self.optimize_btn.disabled = c.busy
        self.cancel_btn.disabled = not optimizing
        good = run is not None and run.verdict == "success"
        self.execute_btn.disabled = c.busy or run is None or run.wire is None
        self.export_btn.disabled = c.busy or run is None or run.fabrication is None
        self.execute_btn.color = self.export_btn.color = None if good or run is None else "orange"
        self.progress_bar.animated = optimizing
        self.progress_bar.value = 100.0 * p.fraction  # type: ignore[misc]
        self.legend.visible = p.best_u is not None
        self._sync_loss(p)
        self._sync_words(status, p, run)
        self.answer_md.content = "" if good or status != "idle" else _answer_note(run)
        self.status.content = (
            f"**toolstudio** · {c.backend} rig · layout *{c.layout.name}* · {status}"
        )

    def _sync_words(self, status: str, p: Any, run: Any) -> None:
        """The headline and the progress line; an answer made stale by an edit is greyed."""
        stale = self.c.stale_answer()
        if status != "idle":
            loss = f" · {p.best_label} {p.best_loss:.5f}" if p.best_loss is not None else ""
            earlier = ", ".join(f"{b:.5f}" for b in p.round_bests)
            earlier = f" (earlier rounds ended at {earlier}; a new model each round)" * bool(
                earlier
            )
            self.progress_md.content = f"**{status}** · {p.banner}{loss}{earlier}"
            self.headline.content = running_headline(status, p, loss)
        elif run is not None:
            answer = "nothing optimized" if run.loss is None else f"L of the answer {run.loss:.5f}"
            self.progress_md.content = (
                f"**{run.verdict}** · {p.counter} · {answer} · "
                f"{run.seconds:.1f} s · `{run.directory.name}`"
            )
            sentence = run.sentence.split(": ", 1)[-1]
            self.headline.content = (
                headline_html(run.verdict, sentence)
                if stale is None
                else headline_html("out of date", f"{stale} (it was: {run.verdict}, {sentence})")
            )
        else:
            self.progress_md.content = "no run yet"
            self.headline.content = headline_html(
                "ready", "no run yet: set the task, press Optimize"
            )

    def _sync_loss(self, p: Any) -> None:
        """The current round's curves: each round has a new model, so its L starts afresh."""
        best, low = p.round_curves()
        plotted = (p.round_start, len(best), best[-1] if best else None)
        if best and plotted != getattr(self, "_plotted", None):
            self._plotted = plotted
            self.loss_plot.data = (
                np.arange(len(best), dtype=float),
                np.asarray(best, dtype=float),
                np.asarray(low, dtype=float),
            )
        title = LOSS_TITLE if p.rounds <= 1 else f"{LOSS_TITLE} · round {p.round + 1} of {p.rounds}"
        if self.loss_plot.title != title:
            self.loss_plot.title = title

    def sync_best_tool(self) -> None:
        """The best tool image (rate-limited by the app with the scene's images)."""
        p = self.c.progress
        if p.best_tool is not None:
            self.best_tool.image = rgb_image(p.best_tool, 2)
            self.best_tool.label = "best tool t"

    def _sync_execution(self) -> None:
        ex = self.c.last_execution
        if ex is None:  # none yet, or cleared: a new run or an edit made it stale
            self.execution_md.content = ""
            return
        lines = [
            f"Executed `{ex.run.name if ex.run else 'run'}`:",
            "",
            "| task | success on fresh trials | distance to target: trials mean ± sd | nominal move "
            "| doing nothing |",
            "|---|---|---|---|---|",
        ]
        for name, s in ex.summary().items():
            tr = s["trials"]
            rate = Confirmation(tuple(tr["trials"])).describe("fresh trials") if tr else "–"
            trials = f"{tr['mean']:.0f} ± {tr['sd']:.0f} px" if tr else "–"
            lines.append(
                f"| {name} | **{rate}** | {trials} | {s['final_chamfer']:.0f} px "
                f"| {s['start_chamfer']:.0f} px |"
            )
        self.execution_md.content = "\n".join(lines)

    def _sync_log(self) -> None:
        icons = {"info": "", "warning": f"{GLYPHS['warning']} ", "error": f"{GLYPHS['error']} "}
        self.log.content = "\n\n".join(
            f"<small>{icons.get(level, '')}{text}</small>" for level, text in self.c.messages[-4:]
        )
