"""The settings of one optimisation run, the same for every face (CLI, studio, script, evaluate).

One dataclass holds every default (or names the variant's, `optimize.variants`) and one table
every bound (`BOUNDS`, `toolstudio.limits`) and closed set (`CHOICES`), so a run started from
the command line, the studio's panel, a script or the evaluation gives the same answer for the
same layout and settings, and a value one face refuses every face refuses with the same words.
The studio's `Settings` is this class plus what only the studio shows, and the evaluation's
`EvaluateConfig.run` is one of these; the command line's flags, the studio's fields and a
script's keys are checked against it field by field (`tests/test_settings.py`).

Why these defaults:
- batch None: the variant's own (`Variant.batch`): 24 wires for "toolstudio", what it was
  tuned and evaluated with (docs/evaluation.md), the paper's C_batch^optimize = 10 for "paper".
- population None: trajectory mode keeps the variant's share of the batch (toolstudio: a
  quarter, each wire with `starts` trajectories); result.json records the number used.
- model None: the variant's own shipped model (`Variant.model`): the paper variant's model is
  trained with the paper's noise, the default one with the lighter noise the toolstudio variant
  is evaluated with; one model for both would mix the two.
- device "auto": CUDA where there is one, else the CPU (the answer is the same up to float noise).
- experience None: a run learns from no earlier run and keeps nothing, so the same settings give
  the same answer; with a file, answers depend on what the file held when the run started.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Literal, get_args

from toolstudio import paper
from toolstudio.execute import Perturbation
from toolstudio.limits import BATCH, CONFIRM, ITERATIONS, ROUNDS, SEED, VERIFY, Bound
from toolstudio.optimize.optimizer import OptimizeConfig, OptimizeError
from toolstudio.optimize.variants import (
    DEFAULT_VARIANT,
    MODES,
    TOOLSTUDIO,
    VARIANTS,
    ModeName,
    VariantName,
)
from toolstudio.results import CONFIRM_TRIALS
from toolstudio.world import World

DeviceName = Literal["auto", "cpu", "cuda"]
DEVICES: tuple[DeviceName, ...] = get_args(DeviceName)

# Every count and seed a user gives, with its one range (None stays "the variant's default").
BOUNDS: dict[str, Bound] = {
    "batch": BATCH,
    "population": BATCH,
    "iters": ITERATIONS,
    "seed": SEED,
    "verify": VERIFY,
    "rounds": ROUNDS,
    "confirm": CONFIRM,
}
CHOICES: dict[str, tuple[str, ...]] = {"mode": MODES, "variant": VARIANTS}


@dataclass(frozen=True)
class RunSettings:
    mode: ModeName = "both"
    variant: VariantName = DEFAULT_VARIANT
    batch: int | None = None  # None: the variant's default (`Variant.batch`)
    # trajectory mode's candidates per iteration (toolstudio); None: the variant's share
    population: int | None = None
    iters: int = paper.C_iter
    seed: int = 0
    verify: int = TOOLSTUDIO.verify  # toolstudio: candidates checked in the simulator (0: off)
    rounds: int = TOOLSTUDIO.rounds  # toolstudio: closed-loop rounds (1: off)
    device: str = "auto"  # one of DEVICES, or a device resolved from "auto"
    model: str | Path | None = None  # a checkpoint, "A.pt,B.pt" (ensemble); None: shipped
    # An experience file: start from the model fine-tuned on its earlier executions, append
    # this run's (`toolstudio.run.experience`); None: nothing is kept.
    experience: str | Path | None = None
    # Confirmation trials per task of the made wire, on fresh perturbations: they decide the
    # verdict and its stated success rate (`run.confirm`); at least 10, or a rate means little.
    confirm: int = CONFIRM_TRIALS
    # The trial model the check, the confirmation and Execute draw from (`execute.Perturbation`).
    perturbation: Perturbation = field(default_factory=Perturbation)
    # A world the model never saw (`toolstudio.world`): every execution happens there, with its
    # own trial model (which then replaces `perturbation`); None: the layout's rig.
    world: World | None = None

    def __post_init__(self) -> None:
        problem = settings_problem(self)
        if problem:
            raise OptimizeError(problem)
        self.optimize_config("cpu")  # and whatever the optimiser refuses, now

    def optimize_config(self, device: str) -> OptimizeConfig:
        """The optimiser's configuration for these settings on `device` (resolved)."""
        return OptimizeConfig(
            mode=self.mode,
            variant=self.variant,
            batch=self.batch,
            population=self.population,
            iters=self.iters,
            seed=self.seed,
            device=device,
            verify=self.verify,
            rounds=self.rounds,
            perturbation=self.trial_model,
            world_rig=None if self.world is None else self.world.rig,
            world_engine=World.engine_of(self.world),
        )

    @property
    def trial_model(self) -> Perturbation:
        """The perturbation every execution of the run draws from (the world's, if any)."""
        return self.perturbation if self.world is None else self.world.perturbation

    @property
    def batch_size(self) -> int:
        return self.optimize_config("cpu").batch_size

    @property
    def population_size(self) -> int:
        """Candidates per iteration as used (trajectory mode: its population)."""
        return self.optimize_config("cpu").population_size

    def with_(self, **changes: Any) -> RunSettings:
        return replace(self, **changes)

    def run_settings(self, **changes: Any) -> RunSettings:
        """Just the run's settings (a subclass's display-only fields dropped), with `changes`."""
        values = {f.name: getattr(self, f.name) for f in fields(RunSettings)}
        return RunSettings(**(values | changes))


def settings_problem(settings: RunSettings) -> str | None:
    """The first setting outside its closed set or bound, as one sentence; None: all fine."""
    for name, choices in CHOICES.items():
        value = getattr(settings, name)
        if value not in choices:
            return f"{name} {value!r} is unknown; choose one of {', '.join(choices)}"
    for name, bound in BOUNDS.items():
        value = getattr(settings, name)
        if value is None and name in ("batch", "population"):
            continue
        if isinstance(value, bool) or not isinstance(value, int):
            return f"{name} must be a whole number, not {value!r}"
        problem = bound.problem(value)
        if problem:
            return f"{name} {problem}"
    return None
