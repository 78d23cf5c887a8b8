"""The settings of one optimisation run, the same for every face (CLI, studio, script, evaluate).

One dataclass with one set of defaults, so a run started from the command line, the studio's
panel, a script or the evaluation gives the same answer for the same layout and settings.

Why these defaults:
- batch None: the variant's own default (`optimize.optimizer.DEFAULT_BATCH`): the paper's
  C_batch^optimize = 10 pixel tools for "paper", 24 wires for "toolstudio". The studio used to
  start at 10 for both; 24 is what the toolstudio variant was tuned and evaluated with
  (docs/evaluation.md), so the studio now starts there too.
- model None: the variant's own shipped model (`checkpoint.shipped_model_for`): the paper
  variant's model is trained with the paper's noise, the default one with the lighter noise the
  toolstudio variant is evaluated with. Loading the default model for `--variant paper` (as the
  studio once did) silently mixed the two.
- device "auto": CUDA where there is one, else the CPU (the answer is the same up to float noise).
- experience None: a run learns from no earlier run and keeps nothing, so the same settings give
  the same answer; with a file, answers depend on what the file held when the run started.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from toolstudio import paper
from toolstudio.execute import Perturbation
from toolstudio.limits import CONFIRM
from toolstudio.optimize.optimizer import OptimizeConfig, OptimizeError
from toolstudio.results import CONFIRM_TRIALS
from toolstudio.world import World


@dataclass(frozen=True)
class RunSettings:
    mode: str = "both"  # "tool" | "trajectory" | "both"
    variant: str = "toolstudio"  # "toolstudio" | "paper"
    batch: int | None = None  # None: the variant's default (paper 10, toolstudio 24)
    iters: int = paper.C_iter
    seed: int = 0
    verify: int | None = None  # toolstudio: candidates checked in the simulator (None: 12)
    rounds: int | None = None  # toolstudio: closed-loop rounds (None: 3; 1: off)
    device: str = "auto"  # "auto" | "cpu" | "cuda"
    model: str | Path | None = None  # a checkpoint, "A.pt,B.pt" (ensemble); None: shipped
    # An experience file: start from the model fine-tuned on its earlier executions, append
    # this run's (`toolstudio.run.experience`); None: nothing is kept, as before.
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
        self.optimize_config("cpu")  # refuses a bad mode, variant, batch, ... now
        if isinstance(self.confirm, bool) or not isinstance(self.confirm, int):
            raise OptimizeError(f"confirm must be a whole number of trials, not {self.confirm!r}")
        problem = CONFIRM.problem(self.confirm)
        if problem:
            raise OptimizeError(f"confirm {problem}")

    def optimize_config(self, device: str) -> OptimizeConfig:
        """The optimiser's configuration for these settings on `device` (resolved)."""
        extra: dict[str, Any] = {}
        if self.verify is not None:
            extra["verify"] = self.verify
        if self.rounds is not None:
            extra["rounds"] = self.rounds
        return OptimizeConfig(
            mode=self.mode,
            variant=self.variant,
            batch=self.batch,
            iters=self.iters,
            seed=self.seed,
            device=device,
            perturbation=self.trial_model,
            world_rig=None if self.world is None else self.world.rig,
            world_engine=World.engine_of(self.world),
            **extra,
        )

    @property
    def trial_model(self) -> Perturbation:
        """The perturbation every execution of the run draws from (the world's, if any)."""
        return self.perturbation if self.world is None else self.world.perturbation

    @property
    def batch_size(self) -> int:
        return self.optimize_config("cpu").batch_size

    def with_(self, **changes: Any) -> RunSettings:
        return replace(self, **changes)
