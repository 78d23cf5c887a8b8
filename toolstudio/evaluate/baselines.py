"""The model-free and model-only baselines: random tools (a)–(d), the model's pick, do nothing.

- **Random tools** (the paper's Tool (a)–(d)): drawn from the project's tool families by a
  generator seeded only with the evaluation seed, so every task of a layout — and every layout
  evaluated with that seed — meets the same tools. Each gets only its trajectory optimised (by
  the same optimiser variant as the optimised tool's re-optimisation) and is executed the same way.
- **The model's pick**: among the random tools, the one whose optimised trajectory Tool-Net
  predicts best (lowest L). It needs no tool design and no execution to choose, so it is the fair
  "model only" baseline: what designing a tool adds over choosing one.
- **Do nothing**: leave the object where it is, d_chamfer(s_start, s_target).
"""

from __future__ import annotations

import numpy as np

from toolstudio.config import RigConfig
from toolstudio.execute import SUCCESS_CHAMFER
from toolstudio.wire import Wire, random_wire

RANDOM_TOOLS_STREAM = (
    0x7001  # the random tools' generator is (seed, this): nothing else draws on it
)


def tool_label(i: int) -> str:
    """a, b, …, z, then t27, t28, … (the paper names its random tools (a)–(d))."""
    return chr(ord("a") + i) if i < 26 else f"t{i + 1}"


def random_tools(rig: RigConfig, n: int, seed: int) -> list[tuple[str, Wire]]:
    """n labelled random tools; the same list for the same (rig, n, seed), whatever the task."""
    if n < 0:
        raise ValueError(f"the number of random tools must be ≥ 0, got {n}")
    rng = np.random.default_rng([seed, RANDOM_TOOLS_STREAM])
    return [(tool_label(i), random_wire(rng, rig)) for i in range(n)]


def model_pick(entries: list[dict]) -> int | None:
    """Index of the entry with the lowest predicted loss (None for no entry)."""
    if not entries:
        return None
    return int(np.argmin([e["predicted_loss"] for e in entries]))


def do_nothing(initial_chamfer: float, success_chamfer: float = SUCCESS_CHAMFER) -> dict:
    """The do-nothing score in the same shape as an executed entry (no call, no time)."""
    return {
        "method": "do-nothing",
        "mean": float(initial_chamfer),
        "var": 0.0,
        "sd": 0.0,
        "success": float(initial_chamfer < success_chamfer),
        "wall_s": 0.0,
        "sim_calls": 0,
    }
