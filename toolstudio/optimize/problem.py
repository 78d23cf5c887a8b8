"""The vocabulary of the optimisation phase: what to optimise for (`Problem`), how
(`OptimizeConfig`: modes, variants, the paper's constants) and the answer (`Solution`).

Every other module of the package builds on these; they import nothing of the package but the
task images and the callback types.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray

from toolstudio import paper
from toolstudio.config import RigConfig
from toolstudio.execute import Perturbation
from toolstudio.inputs import echo
from toolstudio.layout import Layout, Task
from toolstudio.limits import BATCH, ITERATIONS, ROUNDS, Bound
from toolstudio.model import ToolNet
from toolstudio.optimize.objective import TaskImages
from toolstudio.optimize.state import Checked
from toolstudio.optimize.variants import (
    DEFAULT_VARIANT,
    MODES,
    TOOLSTUDIO,
    VARIANTS,
    ModeName,
    Variant,
    VariantName,
    variant_of,
)
from toolstudio.wire import Wire

__all__ = ["MODES", "VARIANTS"]  # re-exported: `optimize.variants` defines them


class OptimizeError(ValueError):
    """An optimisation that cannot run as asked (missing tool, wrong trajectory, ...)."""


@dataclass(frozen=True)
class OptimizeConfig:
    mode: ModeName = "both"
    variant: VariantName = DEFAULT_VARIANT
    batch: int | None = None  # None: the variant's default (`Variant.batch`)
    # trajectory mode's candidates (toolstudio); None: the variant's share of the batch
    population: int | None = None
    iters: int = paper.C_iter
    seed: int = 0
    device: str = "cpu"
    precision: str = "auto"  # "auto" | "fp32" | "bf16" (auto: fp32, see use_bf16)
    threads: int | None = None  # CPU threads while optimising; None: 1 for small batches
    # the paper's constants (Algorithm 2, eq. traj-opt, initial AddNoiseToTool)
    gamma: float = paper.gamma
    c_add: int = paper.C_add_optimize
    c_del: int = paper.C_del_optimize
    c_scale: float = paper.C_scale
    c_grad: float = paper.C_grad
    c_add_noise: int = paper.C_add_noise
    c_del_noise: int = paper.C_del_noise
    # toolstudio variant (see toolstudio_variant.py for what each buys)
    starts: int = 4  # trajectory candidates per wire and task
    traj_steps: int = 3  # eq. (traj-opt) steps per generation
    elite: float = 0.25  # fraction of wires kept each generation
    immigrants: float = 0.15  # fraction of fresh random wires each generation
    start_margin: float = 0.003  # [m] clearance required between object and tool at θ_start
    penalty: float = 1.0  # added to L for an infeasible start or a move that never touches
    # top candidates executed in the simulator to pick the answer (0: off)
    verify: int = TOOLSTUDIO.verify
    # closed loop: optimise + check rounds at most, fine-tuning between (1: off)
    rounds: int = TOOLSTUDIO.rounds
    keep_object: float = 0.1  # weight of the lost-object term (toolstudio: objects don't vanish)
    # the trial model of the check: candidates are chosen by their success over it
    perturbation: Perturbation = field(default_factory=Perturbation)
    # the rig the check executes in: a world the model never saw (`toolstudio.world`); None:
    # the layout's own
    world_rig: RigConfig | None = None
    world_engine: str = "pymunk"  # … and the physics it runs on ("pymunk" | "mujoco")

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise OptimizeError(f"mode must be one of {', '.join(MODES)}, not {self.mode!r}")
        if self.variant not in VARIANTS:
            raise OptimizeError(
                f"variant must be one of {', '.join(VARIANTS)}, not {self.variant!r}"
            )
        # seed: ≥ 0 only; the closed loop derives seed + 1000·round from a user's SEED
        checks = (("batch", BATCH), ("population", BATCH), ("iters", ITERATIONS))
        for name, bound in (*checks, ("seed", Bound(0, None))):
            value = getattr(self, name)
            problem = None if value is None else bound.problem(value)
            if problem:
                raise OptimizeError(f"{name} {problem}")
        problem = ROUNDS.problem(self.rounds)
        if problem:
            raise OptimizeError(f"rounds {problem}")
        if self.precision not in ("auto", "fp32", "bf16"):
            raise OptimizeError(f"precision must be auto, fp32 or bf16, not {self.precision!r}")

    def cpu_threads(self, rows: int) -> int:
        """Small batches run on one thread: their convolutions are too small to split, and on a
        busy machine a second OpenMP thread waiting at every barrier made B = 10 30× slower."""
        if self.threads is not None:
            return self.threads
        return 1 if rows < 512 else torch.get_num_threads()

    @property
    def strategy(self) -> Variant:
        """The variant's strategy object: its defaults and what applies to it."""
        return variant_of(self.variant)

    @property
    def batch_size(self) -> int:
        return self.batch if self.batch is not None else self.strategy.batch

    @property
    def population_size(self) -> int:
        """Candidates per iteration as used: the batch, or in trajectory mode (the tool fixed)
        `population`, by default the variant's share of the batch; result.json records it."""
        if self.mode != "trajectory":
            return self.batch_size
        if self.population is not None and self.strategy.wires:
            return self.population
        return self.strategy.trajectory_population(self.batch_size)

    def use_bf16(self, rows: int) -> bool:
        """Only when asked: "auto" is fp32. The frozen, BatchNorm-folded fp32 network
        (`optimize/frozen.py`) runs B = 1000 faster than bf16 autocast on the modules (1.15×
        quiet, 2–4× under load), whose dL/dt differed from fp32's by up to 20–30 % of its
        largest value."""
        return self.precision == "bf16"


@dataclass
class Problem:
    """What to optimise for: the rig, the tasks and their images (step (a))."""

    rig: RigConfig
    tasks: tuple[Task, ...]
    images: TaskImages

    @classmethod
    def from_layout(cls, layout: Layout) -> Problem:
        return cls(layout.rig, layout.tasks, TaskImages.render(layout.rig, layout.tasks))

    @property
    def n_tasks(self) -> int:
        return len(self.tasks)


@dataclass
class Solution:
    """The answer: one tool (image, and wire when the candidates are wires) and u per task."""

    tool: NDArray[np.uint8]  # (H, W)
    u: NDArray[np.float64]  # (T, 2n)
    loss: float  # L summed over tasks (the variant's selection score is in stats)
    task_losses: NDArray[np.float64]  # (T,)
    predictions: NDArray[np.float32]  # (T, H, W)
    iteration: int
    index: int
    wire: Wire | None = None
    cancelled: bool = False
    history: dict[str, list[float]] = field(default_factory=dict)
    stats: dict[str, Any] = field(default_factory=dict)
    model: ToolNet | None = None  # closed loop: the fine-tuned model it was found with
    checked: list[Checked] = field(default_factory=list)  # what the final check executed

    def theta(self, task: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        n = self.u.shape[-1] // 2
        return self.u[task, :n], self.u[task, n:]


def parse_trajectory(text: str, n_tasks: int, n_joints: int = 2) -> NDArray[np.float64]:
    """'θ1s,θ2s,θ1e,θ2e' [rad] for every task, or such groups joined by ';' (one per task)."""
    groups = [g for g in text.replace(" ", "").split(";") if g]
    try:
        values = [[float(v) for v in g.split(",")] for g in groups]
    except ValueError as exc:
        raise OptimizeError(
            f"--trajectory {echo(text)}: expected numbers 'θ1s,θ2s,θ1e,θ2e' in radians"
        ) from exc
    if not all(math.isfinite(v) for group in values for v in group):
        raise OptimizeError(
            f"--trajectory {echo(text)}: NaN or infinity is no joint angle; give finite radians"
        )
    if any(len(v) != 2 * n_joints for v in values):
        raise OptimizeError(
            f"--trajectory {echo(text)}: each trajectory needs {2 * n_joints} values "
            "(θ_start then θ_end, radians)"
        )
    if len(values) == 1:
        values = values * n_tasks
    if len(values) != n_tasks:
        raise OptimizeError(
            f"--trajectory gives {len(values)} trajectories for {n_tasks} tasks; give one "
            "(used for every task) or one per task separated by ';'"
        )
    return np.asarray(values, dtype=float)


def check_trajectory_limits(rig: RigConfig, u: NDArray) -> None:
    lo, hi = np.tile(rig.arm.theta_min, 2), np.tile(rig.arm.theta_max, 2)
    if np.any(u < lo - 1e-9) or np.any(u > hi + 1e-9):
        raise OptimizeError(
            f"trajectory {np.round(u, 3).tolist()} rad leaves the joint limits "
            f"{np.round(lo, 3).tolist()}..{np.round(hi, 3).tolist()}"
        )


def random_tool_images(rng: np.random.Generator, rig: RigConfig, n: int) -> NDArray[np.uint8]:
    """Tools from the collection distribution (random_wire + rasterize) when no dataset is given."""
    from toolstudio.wire import random_wire, rasterize

    return np.stack([rasterize(random_wire(rng, rig), rig) for _ in range(n)])
