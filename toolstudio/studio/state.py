"""What the studio controller holds and hands out: settings, live progress, runs, executions.

These are plain values (frozen where they are shared between threads), so a browser tab, a
headless script and a notebook all read the same things, and a snapshot handed to one observer
can never change under another. The controller owns the only mutable copy.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any, assert_never

import numpy as np
from numpy.typing import NDArray

from toolstudio.inputs import echo
from toolstudio.layout import Layout
from toolstudio.limits import TRIALS, Bound
from toolstudio.optimize.optimizer import OptimizeError
from toolstudio.optimize.state import Phase, PhaseName
from toolstudio.optimize.variants import MODES as MODES
from toolstudio.optimize.variants import VARIANTS as VARIANTS
from toolstudio.optimize.variants import variant_of
from toolstudio.results import CONFIRM_TRIALS, OptimizeResult, Verdict
from toolstudio.run.progress import AnswerSoFar
from toolstudio.run.settings import BOUNDS as RUN_BOUNDS
from toolstudio.run.settings import RunSettings
from toolstudio.wire import Wire

FIXED_TOOLS = ("current", "file", "random")  # which tool trajectory mode keeps fixed

# The run's settings the studio takes from its command line, not from the panel or a script:
# its model is loaded once, its world and rig are the session's, the world's trial model
# replaces the perturbation.
NOT_SETTABLE = frozenset({"model", "device", "world", "perturbation"})
ALIASES = {"iterations": "iters"}  # the panel's and older scripts' name of RunSettings.iters
# Every whole-number setting's one range: the run's, and Execute's trials (the studio's own).
BOUNDS: dict[str, Bound] = RUN_BOUNDS | {"trials": TRIALS}


def _cast(current: Any, value: Any, optional: bool = False) -> Any:
    """`value` as the type of the setting; a whole-number setting refuses 2.5, inf and NaN
    (int() would round the first and overflow on the others). An optional setting ("" or None:
    its default) takes a whole number as one, a text as a text."""
    if optional and (value is None or value == ""):
        return None
    if current is None:
        current = 0 if isinstance(value, int | float) and not isinstance(value, bool) else ""
    if isinstance(current, int) and isinstance(value, float) and not value.is_integer():
        raise ValueError(f"{value} is not a whole number")
    return type(current)(value)


class StudioError(ValueError):
    """An action the studio refuses; the message names the problem and what to do instead."""


@dataclass(frozen=True)
class Settings(RunSettings):
    """The optimisation settings of the panel (and of `toolstudio script`'s `settings` step):
    `RunSettings`, with its defaults and bounds, plus what only the studio uses.

    The batch is always a number here (the panel shows it): None becomes the variant's default,
    and switching the variant moves a batch still at the old variant's default to the new one's,
    as `toolstudio optimize --variant` without --batch does. `fixed_tool` matters in trajectory
    mode only: "current" keeps the tool on the rig, "file" a wire JSON or tool PNG
    (`tool_file`), "random" a random wire drawn with `seed`.
    """

    fixed_tool: str = "current"
    tool_file: str = ""
    # Execute's fresh trials per task: as many as a run's confirmation, so its rate and interval
    # read like the verdict's
    trials: int = CONFIRM_TRIALS

    def __post_init__(self) -> None:
        try:
            super().__post_init__()
        except OptimizeError as exc:
            raise StudioError(str(exc)) from None
        if self.batch is None:
            object.__setattr__(self, "batch", self.batch_size)
        if self.fixed_tool not in FIXED_TOOLS:
            raise StudioError(
                f"fixed tool {self.fixed_tool!r} is unknown; choose one of {', '.join(FIXED_TOOLS)}"
            )
        problem = BOUNDS["trials"].problem(self.trials)
        if problem:
            raise StudioError(f"trials {problem}")

    @classmethod
    def settable(cls) -> frozenset[str]:
        """The names `updated` (the panel, a script's `settings` step) changes."""
        return frozenset(cls.__dataclass_fields__) - NOT_SETTABLE

    @property
    def iterations(self) -> int:
        return self.iters

    def updated(self, **changes: Any) -> Settings:
        """A copy with `changes` applied and checked; unknown names are refused by name."""
        changes = {ALIASES.get(k, k): v for k, v in changes.items()}
        known = self.settable()
        unknown = sorted(set(changes) - known)
        if unknown:
            raise StudioError(
                f"unknown setting(s) {', '.join(unknown)}; settings are {', '.join(sorted(known))}"
            )
        try:
            cast = {k: _cast(getattr(self, k), v, k in _OPTIONAL) for k, v in changes.items()}
        except (TypeError, ValueError, OverflowError) as exc:
            raise StudioError(f"bad setting value in {echo(changes)}: {exc}") from None
        old_default = variant_of(self.variant).batch
        if "variant" in cast and "batch" not in cast and self.batch == old_default:
            cast["batch"] = None  # the new variant's default (an unknown variant is refused)
        return replace(self, **cast)


# The settings whose default is None ("the variant's", "none"): "" from a text field is that.
_OPTIONAL = frozenset(f.name for f in fields(RunSettings) if f.default is None)


def _phase_words(ph: Phase) -> str:
    """A phase and how far it is, as the headline says it (every `PhaseName` has its words:
    mypy checks the match is exhaustive)."""
    match ph.name:
        case PhaseName.CHECKING:
            return f"checking: executed {ph.done} / {ph.total}"
        case PhaseName.FINE_TUNING:
            return f"fine-tuning: step {ph.done} / {ph.total} on {ph.samples} samples"
        case PhaseName.CONFIRMING:
            return f"confirming: trial {ph.done} / {ph.total}"
        case _:
            assert_never(ph.name)


@dataclass(frozen=True)
class Progress:
    """The live view of a running (or the last) optimisation, copied out of the callback.

    `best_losses[i]` is the best L of its round seen up to iteration i, `batch_min[i]` the batch
    minimum at i; `candidates` are the best distinct tools of the latest iteration (lowest L
    first). Each closed-loop round optimises with a newly fine-tuned model, so L of one round is
    not comparable with another's: the views show the current round (`round_start` on), and
    `round_bests` keeps the best L each finished round ended at.
    """

    iteration: int = 0
    iterations: int = 0
    best_losses: tuple[float, ...] = ()
    batch_min: tuple[float, ...] = ()
    best_tool: NDArray[np.uint8] | None = None
    best_prediction: NDArray[np.float32] | None = None  # (n_tasks, 64, 64)
    best_u: NDArray[np.float64] | None = None  # (n_tasks, 2n)
    candidates: NDArray[np.uint8] | None = None  # (k, 64, 64)
    task_names: tuple[str, ...] = ()
    round: int = 0  # closed loop: the round running (iterations number on across rounds)
    rounds: int = 1
    done: bool = False  # the run is over (a closed loop may end before its last round)
    round_start: int = 0  # index in best_losses where the current round's iterations begin
    round_bests: tuple[float, ...] = ()  # the best L each finished round ended at
    phase: Phase | None = None  # work outside the iterations now (None: optimizing)
    answer: AnswerSoFar | None = None  # the best checked answer so far, made and confirmed

    @property
    def fraction(self) -> float:
        if self.done:
            return 1.0
        return 0.0 if self.iterations <= 0 else min(1.0, self.iteration / self.iterations)

    @property
    def counter(self) -> str:
        """The one iteration counter every view shows: within the round, and which round."""
        return self._in_round(self._iteration_text, self.round)

    @property
    def _iteration_text(self) -> str:
        per_round = max(1, (self.iterations + 1) // max(1, self.rounds))
        return f"iteration {self.iteration - self.round * per_round} / {per_round - 1}"

    def _in_round(self, text: str, rnd: int) -> str:
        return text if self.rounds <= 1 else f"round {rnd + 1} of {self.rounds} · {text}"

    @property
    def banner(self) -> str:
        """What the run is doing now, by phase, with its round: the headline during a run."""
        ph = self.phase
        if self.done:
            return self.counter
        if ph is None:
            return self._in_round(f"optimizing: {self._iteration_text}", self.round)
        return self._in_round(_phase_words(ph), ph.round)

    @property
    def best_loss(self) -> float | None:
        """The best L of the current round (the only L comparable with the plot's)."""
        return self.best_losses[-1] if self.best_losses else None

    @property
    def best_label(self) -> str:
        return "best L so far" if self.rounds <= 1 else f"best L in round {self.round + 1}"

    def round_curves(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """(best L, batch minimum) per iteration of the current round."""
        return self.best_losses[self.round_start :], self.batch_min[self.round_start :]


@dataclass(frozen=True)
class RunSummary:
    """One finished (or cancelled) optimisation: where its files are and what it found."""

    directory: Path  # holds result.json, the tool PNG, fabrication/ and (maybe) the .rrd
    result: OptimizeResult
    tool: NDArray[np.uint8] | None  # None: refused before optimising (out of reach)
    cancelled: bool
    seconds: float
    recording: Path | None = None
    wire: Wire | None = None  # the fabricated (or optimised) wire Execute runs
    fabrication: Path | None = None  # directory of the fabrication outputs
    warnings: tuple[str, ...] = ()
    layout: Layout | None = None  # what was optimised: an edit since makes the answer stale
    settings: Settings | None = None

    def stale(self, layout: Layout, settings: Settings) -> str | None:
        """Why this answer is not the answer for `layout` and `settings` now, or None.

        Execute's trials and the layout's name do not change the answer; everything else that
        goes into an optimisation does.
        """
        if self.layout is not None and self.layout.tasks != layout.tasks:
            return "answer for an earlier layout — press Optimize"
        if self.settings is not None and replace(settings, trials=self.settings.trials) != (
            self.settings
        ):
            return "answer for earlier settings — press Optimize"
        return None

    @property
    def loss(self) -> float | None:
        """L of the answer: the one loss figure of a finished run, everywhere it is shown
        (None: refused before optimising, there is no answer)."""
        return None if self.result.loss is None else float(self.result.loss)

    @property
    def verdict(self) -> Verdict:
        """result.json's verdict (`results.Verdict`): the studio's headline says the same word
        as the CLI, script and fabrication, never one of its own."""
        return Verdict(self.result.verdict)

    @property
    def sentence(self) -> str:
        """The verdict in words, with the made wire's confirmation rate and interval."""
        return self.result.sentence


@dataclass(frozen=True)
class Frame:
    """One camera frame of an executed move, for the animation."""

    theta: NDArray[np.float64]
    object_xy: NDArray[np.float64] | None
    task_image: NDArray[np.uint8]


@dataclass(frozen=True)
class TaskReplay:
    """The nominal execution of one task (no perturbation), frame by frame, and its score."""

    name: str
    frames: tuple[Frame, ...]
    final_chamfer: float  # d_chamfer(final task image, target image) [px]
    start_chamfer: float  # d_chamfer(start image, target image): what doing nothing scores
    events: tuple[str, ...] = ()


@dataclass(frozen=True)
class ExecutionReport:
    """Execute: the best tool and trajectory on the rig, per task."""

    replays: tuple[TaskReplay, ...]
    summaries: dict[str, dict] = field(default_factory=dict)  # TaskExecution.summary() per task
    wire: Wire | None = None
    run: Path | None = None

    def summary(self) -> dict[str, dict]:
        """Per task: nominal final vs start d_chamfer and the perturbed trials' statistics."""
        out = {}
        for r in self.replays:
            out[r.name] = {
                "final_chamfer": r.final_chamfer,
                "start_chamfer": r.start_chamfer,
                "events": list(r.events),
                "trials": self.summaries.get(r.name, {}),
            }
        return out
