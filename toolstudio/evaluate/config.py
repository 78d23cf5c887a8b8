"""What an evaluation is asked to do (`EvaluateConfig`), checked when it is made.

One line per bad value naming the fix (`EvaluateError`); `run_settings` turns it into the run
service's settings for each optimisation of the protocol (`evaluate.protocol`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from toolstudio import paper
from toolstudio.evaluate.oracle import DEFAULT_BUDGET
from toolstudio.execute import SUCCESS_CHAMFER, Perturbation
from toolstudio.optimize.variants import VARIANTS
from toolstudio.run import RunSettings
from toolstudio.world import World


class EvaluateError(ValueError):
    """An evaluation that cannot run as asked; the message says what to change."""


@dataclass(frozen=True)
class EvaluateConfig:
    random_tools: int = paper.C_random_tools
    trials: int = paper.C_trials
    seed: int = 0
    variants: tuple[str, ...] = ("toolstudio",)  # the first is the primary ("optimized")
    batch: int | None = None  # None: each variant's default
    iters: int = paper.C_iter
    verify: int | None = None  # toolstudio variant's simulator check (None: its default)
    rounds: int | None = None  # toolstudio variant's closed-loop rounds (None: its default)
    oracle_budget: int = DEFAULT_BUDGET  # simulator calls of the oracle and of random search
    device: str = "cpu"
    perturbation: Perturbation = field(default_factory=Perturbation)
    success_chamfer: float = SUCCESS_CHAMFER
    # a world the model never saw (`toolstudio.world`): every execution of every method happens
    # there, with its trial model (the oracle and random search search with its rig, in pymunk
    # whatever its engine); None: the layout's rig with `perturbation`
    world: World | None = None

    @property
    def trial_model(self) -> Perturbation:
        return self.perturbation if self.world is None else self.world.perturbation

    def __post_init__(self) -> None:
        if self.trials < 1:
            raise EvaluateError(f"trials must be at least 1, got {self.trials}")
        if self.random_tools < 0:
            raise EvaluateError(f"random tools must be ≥ 0, got {self.random_tools}")
        if not self.variants or len(set(self.variants)) != len(self.variants):
            raise EvaluateError(f"variants must be distinct and not empty, got {self.variants}")
        for v in self.variants:
            if v not in VARIANTS:
                raise EvaluateError(f"unknown variant {v!r}; known: {', '.join(VARIANTS)}")
        if self.oracle_budget < 0:
            raise EvaluateError(f"the oracle budget must be ≥ 0 calls, got {self.oracle_budget}")
        if self.iters < 0:
            raise EvaluateError(f"iters must be ≥ 0, got {self.iters}")

    @property
    def primary(self) -> str:
        return self.variants[0]

    def run_settings(self, variant: str, mode: str) -> RunSettings:
        """The run service's settings for one optimisation of the protocol (None: RunSettings'
        default)."""
        given: dict[str, Any] = {"batch": self.batch, "verify": self.verify, "rounds": self.rounds}
        return RunSettings(
            mode=mode,  # type: ignore[arg-type]  # the protocol's modes are MODES
            variant=variant,  # type: ignore[arg-type]  # checked in __post_init__
            iters=self.iters,
            seed=self.seed,
            device=self.device,
            world=self.world,
            **{k: v for k, v in given.items() if v is not None},
        )
