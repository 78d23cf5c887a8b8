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


_BOUNDS: dict[int, tuple[RigConfig, np.ndarray, np.ndarray]] = {}  # by id, as rigs go


def _bounds(rig: RigConfig) -> tuple[np.ndarray, np.ndarray]:
    """u's lower and upper limits (2n,) as float64 arrays, made once per rig (read-only): the
    toolstudio variant draws starts for every new wire, ≈ 10 µs of `np.tile` each time."""
    known = _BOUNDS.get(id(rig))
    if known is None or known[0] is not rig:
        if len(_BOUNDS) >= 16:  # the rigs of a test session: keep a few
            _BOUNDS.clear()
        lo, hi = np.tile(rig.arm.theta_min, 2), np.tile(rig.arm.theta_max, 2)
        lo.flags.writeable = hi.flags.writeable = False
        known = _BOUNDS[id(rig)] = rig, lo, hi
    return known[1], known[2]


def random_trajectories(
    rng: np.random.Generator, rig: RigConfig, shape: tuple[int, ...]
) -> np.ndarray:
    """Uniform random u inside the limits, shape (*shape, 2n) [rad] (the paper's step (b))."""
    lo, hi = _bounds(rig)
    return rng.uniform(lo, hi, size=(*shape, lo.size))


def clip_to_limits(rig: RigConfig, u: np.ndarray) -> np.ndarray:
    """u as float64 exactly inside the limits (float32 rounding can overshoot a limit by 1e-8)."""
    lo, hi = _bounds(rig)
    return np.clip(np.asarray(u, dtype=np.float64), lo, hi)
