"""The trajectory update of the paper, eq. (traj-opt): u ← u − γ·g/‖g‖₂, kept inside the limits.

u = (θ_startᵀ, θ_endᵀ)ᵀ of one task. The step is normalised per trajectory (per candidate and per
task of a multi-task layout), so every trajectory moves by exactly γ in joint space unless a limit
clips it; a zero gradient leaves u where it is (no direction to step in). Clipping to the box is the
projection onto the joint limits, so the update never proposes a pose the arm would refuse.
"""

from __future__ import annotations

import numpy as np
import torch

from toolstudio import paper
from toolstudio.config import RigConfig


def limits(rig: RigConfig, device: torch.device | str = "cpu") -> tuple[torch.Tensor, torch.Tensor]:
    """u_min, u_max (2n,): the joint limits repeated for θ_start and θ_end."""
    lo = torch.tensor(np.tile(rig.arm.theta_min, 2), dtype=torch.float32, device=device)
    hi = torch.tensor(np.tile(rig.arm.theta_max, 2), dtype=torch.float32, device=device)
    return lo, hi


def trajectory_step(
    u: torch.Tensor,
    g: torch.Tensor,
    u_min: torch.Tensor,
    u_max: torch.Tensor,
    gamma: float = paper.gamma,
) -> torch.Tensor:
    """One eq. (traj-opt) step for u (..., 2n) with gradient g (..., 2n); returns the new u."""
    norm = torch.linalg.vector_norm(g, dim=-1, keepdim=True)
    step = torch.where(norm > 0, g / norm.clamp_min(1e-30), torch.zeros_like(g))
    return torch.clamp(u - gamma * step, u_min, u_max)


def random_trajectories(
    rng: np.random.Generator, rig: RigConfig, shape: tuple[int, ...]
) -> np.ndarray:
    """Uniform random u inside the limits, shape (*shape, 2n) [rad] (the paper's step (b))."""
    lo = np.tile(rig.arm.theta_min, 2)
    hi = np.tile(rig.arm.theta_max, 2)
    return rng.uniform(lo, hi, size=(*shape, lo.size))


def clip_to_limits(rig: RigConfig, u: np.ndarray) -> np.ndarray:
    """u as float64 exactly inside the limits (float32 rounding can overshoot a limit by 1e-8)."""
    lo = np.tile(rig.arm.theta_min, 2)
    hi = np.tile(rig.arm.theta_max, 2)
    return np.clip(np.asarray(u, dtype=np.float64), lo, hi)
