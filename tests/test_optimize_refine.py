"""The toolstudio variant's trajectory steps: dΣ(L + keep_object · lost object)/du by hand.

On a frozen network `_Search._refine` takes its gradient from `Objective.evaluate` (the frozen
network's explicit backward, as the paper variant's), not from autograd; it must be the gradient
autograd computes, rows whose prediction keeps the object (lost object 0) and rows that lose
some of it alike: on the shipped model, whose predictions (unlike an untrained net's) do both.
"""

from __future__ import annotations

import copy

import pytest
import torch
from toolnet_fixtures import ONE, TWO

import toolstudio.optimize.frozen as frozen
from toolstudio.checkpoint import load_model
from toolstudio.layout import Layout
from toolstudio.model import ToolNet
from toolstudio.optimize.ensemble import Ensemble
from toolstudio.optimize.frozen import FrozenToolNet
from toolstudio.optimize.objective import Objective, frozen_eval
from toolstudio.optimize.optimizer import OptimizeConfig, Problem, optimize

KEEP = OptimizeConfig().keep_object


def autograd_grad_u(obj: Objective, z_t: torch.Tensor, u: torch.Tensor, k: float) -> torch.Tensor:
    """The trajectory steps' gradient as autograd computes it (the steps before this path)."""
    u = u.clone().requires_grad_(True)
    pred = obj.predict(z_t, u)
    loss = (obj.task_losses(pred) + k * obj.lost_object(pred)).sum()
    return torch.autograd.grad(loss, u)[0]


@pytest.fixture(scope="module")
def shipped() -> ToolNet:
    return load_model()[0]


def perturbed(model: ToolNet) -> ToolNet:
    """A second ensemble member: the model with its weights changed by 1 % (seeded)."""
    other = copy.deepcopy(model)
    g = torch.Generator().manual_seed(7)
    with torch.no_grad():
        for p in other.parameters():
            p.mul_(1 + 0.01 * torch.randn(p.shape, generator=g))
    return other.eval()


def inputs(obj: Objective, b: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Encoded random tools z_t (b, latent) and random moves u (b, T, 2n)."""
    g = torch.Generator().manual_seed(seed)
    t = (torch.rand(b, 64, 64, generator=g) > 0.95).float()
    u = (torch.rand(b, obj.images.n_tasks, 4, generator=g) - 0.5) * 2
    with torch.no_grad():
        return obj.encode_tools(t), u


def assert_both_kinds(obj: Objective, z_t: torch.Tensor, u: torch.Tensor) -> None:
    """Rows that keep the object (lost object 0) and rows that lose some (> 0) are both there."""
    with torch.no_grad():
        lost = obj.lost_object(obj.predict(z_t, u))
    assert (lost == 0).any() and (lost > 0).any()


@pytest.mark.parametrize(("members", "layout"), [(1, ONE), (1, TWO), (2, TWO)])
def test_the_explicit_trajectory_gradient_is_autograds(
    shipped, monkeypatch, members, layout
) -> None:
    monkeypatch.setattr(frozen, "CHUNK", 4)  # several chunks per batch
    model = shipped if members == 1 else Ensemble([shipped, perturbed(shipped)]).eval()
    obj = Objective(model, Problem.from_layout(Layout.from_dict(layout)).images)
    assert isinstance(obj.net, FrozenToolNet)
    with frozen_eval(model):
        z_t, u = inputs(obj, 11, seed=2)
        assert_both_kinds(obj, z_t, u)
        want = autograd_grad_u(obj, z_t, u, KEEP)
        got = obj.evaluate(u, z_t=z_t, grad_u=True, keep_object=KEEP).grad_u
        plain = obj.evaluate(u, z_t=z_t, grad_u=True).grad_u
    assert got is not None and plain is not None
    if members == 1:  # the same operations in the same order: the same floats
        assert torch.equal(got, want)
    else:  # an ensemble's mean: members summed, then divided (autograd: stacked, then mean)
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-7 * float(want.abs().max()))
    assert not torch.allclose(plain, want)  # the lost object's term is in it


def test_the_autograd_fallback_is_the_formula_on_a_network_that_cannot_be_frozen(
    shipped,
) -> None:
    class Wrapped(torch.nn.Module):  # not a ToolNet: `freeze` leaves it as it is
        def __init__(self) -> None:
            super().__init__()
            self.inner = shipped
            self.cfg = self.inner.cfg
            self.encode_s, self.encode_t = self.inner.encode_s, self.inner.encode_t

        def decode(self, z: torch.Tensor) -> torch.Tensor:
            return self.inner.decode(z)

    model = Wrapped().eval()
    obj = Objective(model, Problem.from_layout(Layout.from_dict(TWO)).images)
    assert not isinstance(obj.net, FrozenToolNet)
    with frozen_eval(model):
        z_t, u = inputs(obj, 6, seed=3)
        assert_both_kinds(obj, z_t, u)
        got = obj.evaluate(u, z_t=z_t, grad_u=True, keep_object=KEEP).grad_u
        want = autograd_grad_u(obj, z_t, u, KEEP)
    assert got is not None and torch.equal(got, want)


def test_the_trajectory_steps_of_a_frozen_network_do_not_use_autograd(
    untrained_toolnet, monkeypatch
) -> None:
    def refused(*args: object, **kwargs: object) -> None:
        raise AssertionError("torch.autograd.grad called")

    monkeypatch.setattr(torch.autograd, "grad", refused)
    problem = Problem.from_layout(Layout.from_dict(ONE))
    cfg = OptimizeConfig(mode="both", batch=4, iters=2, verify=0, rounds=1)
    sol = optimize(untrained_toolnet(0), problem, cfg)
    assert sol.stats["iterations_run"] == 2
