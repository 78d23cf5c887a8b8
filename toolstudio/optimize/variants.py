"""The optimiser's two variants as strategy objects, and the closed sets of modes and variants.

A variant is more than a name: it decides the batch a run gets by default, the shipped model it
loads, whether its candidates are wires (so the simulator check, the closed loop, experience
files and a trajectory guess apply) and how many candidates trajectory mode keeps. Every
question of that kind is asked of a `Variant` here, so no other module compares the variant's
name (`tests/test_settings.py` greps for such comparisons). Light on purpose (no torch): the
command line's help texts are made from it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, get_args

from toolstudio import paper

ModeName = Literal["tool", "trajectory", "both"]
VariantName = Literal["toolstudio", "paper"]
MODES: tuple[ModeName, ...] = get_args(ModeName)
VARIANTS: tuple[VariantName, ...] = get_args(VariantName)


@dataclass(frozen=True)
class Variant:
    """What one variant of the optimiser is, and the defaults a run of it gets."""

    name: VariantName
    summary: str  # one line for help texts
    batch: int  # candidates per iteration when none is asked for
    model: str  # the shipped model (`toolstudio/models/`) used when none is given
    # The candidates are manufacturable wires: the simulator check (`verify`), the closed loop
    # (`rounds`), experience files and a trajectory guess apply. False: the paper's pixel tools.
    wires: bool
    # Trajectory mode (the tool fixed): the candidates are batch // this many, at least one,
    # unless a population is asked for; each carries `starts` trajectories, so a quarter of the
    # batch costs what the batch costs in mode both. 1: the batch itself.
    trajectory_share: int = 1
    # wires only: top candidates executed in the simulator (0: off) and closed-loop rounds
    # (1: off) when none are asked for
    verify: int = 0
    rounds: int = 1

    def trajectory_population(self, batch: int) -> int:
        """Trajectory mode's candidates per iteration for `batch`, when none is asked for."""
        return max(1, batch // self.trajectory_share)

    @property
    def closed_loop(self) -> bool:
        """Its answers are checked in the simulator, so a failed check can teach the model."""
        return self.wires


TOOLSTUDIO = Variant(
    name="toolstudio",
    summary="manufacturable wires searched by mutation, checked in the simulator",
    batch=24,  # what the variant was tuned and evaluated with (docs/evaluation.md)
    model="toolnet-default.pt",  # trained with the light noise it is evaluated with
    verify=12,
    rounds=3,
    wires=True,
    trajectory_share=4,
)
PAPER = Variant(
    name="paper",
    summary="the paper's pixel optimisation exactly as written",
    batch=paper.C_batch_optimize,
    model="toolnet-paper.pt",  # trained with Algorithm 1's noise
    wires=False,
)
DEFAULT_VARIANT: VariantName = TOOLSTUDIO.name
_BY_NAME: dict[str, Variant] = {v.name: v for v in (TOOLSTUDIO, PAPER)}
assert tuple(_BY_NAME) == VARIANTS, "every name of VariantName has its Variant, in order"


def variant_of(name: str) -> Variant:
    """The variant called `name`; KeyError for any other (callers check `VARIANTS` first)."""
    return _BY_NAME[name]


def batch_defaults() -> str:
    """The default batch of each variant, as help texts say it ("toolstudio 24, paper 10")."""
    return ", ".join(f"{v.name} {v.batch}" for v in _BY_NAME.values())
