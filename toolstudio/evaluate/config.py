"""What an evaluation is asked to do (`EvaluateConfig`), checked when it is made.

The settings every optimisation of the protocol shares are one `RunSettings` (`run`), with its
defaults and bounds, so an evaluated run is the run `toolstudio optimize` makes with the same
values; the rest is what only the evaluation has (trials, random tools, the oracle's budget).
One line per bad value naming the fix (`EvaluateError`).
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace
from typing import Any

from toolstudio import paper
from toolstudio.evaluate.oracle import DEFAULT_BUDGET
from toolstudio.execute import SUCCESS_CHAMFER, Perturbation
from toolstudio.optimize.variants import DEFAULT_VARIANT, VARIANTS, VariantName
from toolstudio.run import RunSettings
from toolstudio.world import World

_RUN_FIELDS = frozenset(f.name for f in fields(RunSettings))
# evaluate.json's "config": RunSettings' fields it has always named (its other fields have keys
# of their own in the document, or are set per optimisation)
_RECORDED = ("seed", "batch", "iters", "verify", "rounds", "device")


class EvaluateError(ValueError):
    """An evaluation that cannot run as asked; the message says what to change."""


def iters_problem(iters: int) -> str | None:
    """Evaluate's one rule on top of RunSettings' bound: the evaluation measures what
    optimising buys over random tools, and 0 iterations optimise nothing."""
    if iters >= 1:
        return None
    return (
        f"--iters {iters} optimizes nothing (the answer is the best first candidate), so "
        "evaluate would compare random tools with random tools; give --iters 1 or more"
    )


@dataclass(frozen=True)
class EvaluateConfig:
    random_tools: int = paper.C_random_tools
    trials: int = paper.C_trials
    variants: tuple[VariantName, ...] = (DEFAULT_VARIANT,)  # the first is the primary
    # What every optimisation of the protocol shares: batch, iters, seed (also the random
    # tools', the oracle's and the trials' seed), verify, rounds, device, perturbation, world
    # (every method executes there). Its mode and variant are set per optimisation.
    run: RunSettings = field(default_factory=RunSettings)
    oracle_budget: int = DEFAULT_BUDGET  # simulator calls of the oracle and of random search
    success_chamfer: float = SUCCESS_CHAMFER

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
        problem = iters_problem(self.run.iters)
        if problem:
            raise EvaluateError(problem)

    def with_(self, **changes: Any) -> EvaluateConfig:
        """A copy with `changes`; RunSettings' names (iters=1) change `run`."""
        run = {k: v for k, v in changes.items() if k in _RUN_FIELDS}
        own = {k: v for k, v in changes.items() if k not in _RUN_FIELDS}
        return replace(self, run=self.run.with_(**run), **own)

    @property
    def primary(self) -> VariantName:
        return self.variants[0]

    @property
    def seed(self) -> int:
        return self.run.seed

    @property
    def device(self) -> str:
        return self.run.device

    @property
    def world(self) -> World | None:
        return self.run.world

    @property
    def trial_model(self) -> Perturbation:
        return self.run.trial_model

    def run_settings(self, variant: str, mode: str) -> RunSettings:
        """The run service's settings for one optimisation of the protocol (checked there)."""
        return self.run.with_(variant=variant, mode=mode)

    def to_json(self) -> dict[str, Any]:
        """evaluate.json's "config": the evaluation's own values and the run's shared ones."""
        own = {f.name: getattr(self, f.name) for f in fields(self) if f.name != "run"}
        return own | {k: getattr(self.run, k) for k in _RECORDED}
