"""Algorithm 2 (CalcScore / OptimizeTool) on hand-made images, and the eq. (traj-opt) step."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from toolstudio import paper
from toolstudio.config import DEFAULT_RIG
from toolstudio.noise import count_adjacent_white as count_adjacent_white_np
from toolstudio.optimize.pixels import calc_score, count_adjacent_white, optimize_tool
from toolstudio.optimize.trajectory import limits, trajectory_step


def image(*white: tuple[int, int], size: int = 64) -> torch.Tensor:
    t = torch.zeros(1, size, size)
    for r, c in white:
        t[0, r, c] = 1.0
    return t


def whites(t: torch.Tensor) -> set[tuple[int, int]]:
    return {(int(r), int(c)) for r, c in torch.nonzero(t[0] > 0.5)}


def test_adjacent_count_matches_algorithm_1s() -> None:
    rng = np.random.default_rng(0)
    t = (rng.random((3, 64, 64)) < 0.2).astype(np.uint8)
    got = count_adjacent_white(torch.as_tensor(t, dtype=torch.float32)).numpy()
    np.testing.assert_array_equal(got, count_adjacent_white_np(t))


def test_equal_negative_gradients_grow_the_pixels_touching_the_tool_first() -> None:
    t = image((10, 10))
    g = torch.full_like(t, -1e-3)
    score = calc_score(t, g)
    # a black pixel touching the tool scores g, an isolated one C_grad·g: it ranks first
    assert score[0, 9, 10] == pytest.approx(-1e-3)
    assert score[0, 40, 40] == pytest.approx(paper.C_grad * -1e-3)
    assert score[0, 9, 10] < score[0, 40, 40]
    out = optimize_tool(t, g, c_add=4, c_del=0)
    assert whites(out) == {(10, 10), (9, 10), (11, 10), (10, 9), (10, 11)}


def test_equal_positive_gradients_remove_white_pixels_with_most_white_neighbours_first() -> None:
    line = [(10, c) for c in range(10, 15)]
    t = image(*line, (30, 30))
    g = torch.full_like(t, 1e-3)
    score = calc_score(t, g)
    # white with positive gradient: g + C_scale·c_adj (interior 2, ends 1, isolated 0)
    assert score[0, 10, 12] == pytest.approx(1e-3 + 2 * paper.C_scale)
    assert score[0, 10, 10] == pytest.approx(1e-3 + paper.C_scale)
    assert score[0, 30, 30] == pytest.approx(1e-3)
    assert score[0, 0, 0] == pytest.approx(paper.C_grad * 1e-3)  # black: C_grad·g
    out = optimize_tool(t, g, c_add=0, c_del=3)
    assert whites(out) == {(10, 10), (10, 14), (30, 30)}  # the three interior pixels went


def test_front_and_back_are_applied_whatever_the_pixel_was_as_in_the_listing() -> None:
    # A white pixel with a large negative gradient scores C_grad·g and can take the front
    # slot: ToWhite on it changes nothing, so fewer than C_add pixels actually turn white.
    t = image((10, 10), (20, 20))
    g = torch.zeros_like(t)
    g[0, 20, 20] = -1.0  # white, negative: C_grad·g = −0.1, the most negative score
    g[0, 9, 10] = -0.05  # black, touching (10, 10): −0.05
    out = optimize_tool(t, g, c_add=1, c_del=0)
    assert whites(out) == whites(t)
    out2 = optimize_tool(t, g, c_add=2, c_del=0)
    assert whites(out2) == whites(t) | {(9, 10)}


def test_an_isolated_pixel_with_a_strong_gradient_can_still_appear() -> None:
    """The paper's fragmentation: C_grad·g of an isolated pixel beats a weak touching one."""
    t = image((10, 10))
    g = torch.zeros_like(t)
    g[0, 9, 10] = -0.01  # touching
    g[0, 50, 50] = -1.0  # isolated: score −0.1 < −0.01
    out = optimize_tool(t, g, c_add=1, c_del=0)
    assert whites(out) == {(10, 10), (50, 50)}


def test_batch_members_are_optimized_independently() -> None:
    rng = np.random.default_rng(1)
    t = torch.as_tensor((rng.random((4, 64, 64)) < 0.05).astype(np.float32))
    g = torch.as_tensor(rng.normal(0, 1e-3, (4, 64, 64)).astype(np.float32))
    together = optimize_tool(t, g)
    for i in range(4):
        alone = optimize_tool(t[i : i + 1], g[i : i + 1])
        torch.testing.assert_close(together[i : i + 1], alone)
    changed = (together != t).sum(dim=(1, 2))
    assert torch.all(changed <= paper.C_add_optimize + paper.C_del_optimize)
    assert torch.all(changed > 0)


def test_trajectory_step_has_length_gamma_inside_the_limits() -> None:
    lo, hi = limits(DEFAULT_RIG)
    gen = torch.Generator().manual_seed(0)
    u = (torch.rand(8, 3, 4, generator=gen) - 0.5) * 0.5  # well inside ±45°
    g = torch.randn(8, 3, 4, generator=gen)
    new = trajectory_step(u, g, lo, hi, gamma=paper.gamma)
    step = torch.linalg.vector_norm(new - u, dim=-1)
    torch.testing.assert_close(step, torch.full_like(step, paper.gamma))
    # against the gradient
    assert torch.all((new - u).mul(g).sum(-1) < 0)


def test_trajectory_step_respects_the_limits_and_a_zero_gradient_stays() -> None:
    lo, hi = limits(DEFAULT_RIG)
    u = torch.tensor([[hi[0] - 0.01, 0.0, lo[2] + 0.01, 0.0], [0.1, 0.2, 0.3, 0.4]])
    g = torch.tensor([[-1.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 0.0]])
    new = trajectory_step(u, g, lo, hi, gamma=0.1)
    assert new[0, 0] == pytest.approx(math.radians(45.0))
    assert new[0, 2] == pytest.approx(-math.radians(45.0))
    torch.testing.assert_close(new[1], u[1])
    assert torch.all(new >= lo) and torch.all(new <= hi)
