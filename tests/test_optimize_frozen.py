"""The frozen optimisation network: the same function and input gradients as the model.

`toolstudio.optimize.frozen` folds BatchNorm into the weights and computes input gradients by
hand, chunk by chunk, on worker threads; none of that may change what the optimiser computes
beyond float rounding.
"""

from __future__ import annotations

import threading

import numpy as np
import pytest
import torch
from toolnet_fixtures import TWO

import toolstudio.optimize.frozen as frozen
from toolstudio.layout import Layout
from toolstudio.optimize.ensemble import Ensemble
from toolstudio.optimize.evaluation import evaluate
from toolstudio.optimize.frozen import FrozenToolNet, freeze
from toolstudio.optimize.objective import Objective, frozen_eval
from toolstudio.optimize.optimizer import Problem
from toolstudio.optimize.pixels import optimize_tool
from toolstudio.optimize.rows import for_rows


@pytest.fixture(scope="module")
def two() -> Problem:
    return Problem.from_layout(Layout.from_dict(TWO))


@pytest.fixture
def small_chunks(monkeypatch: pytest.MonkeyPatch) -> None:
    """Chunks of 4 rows, so a batch of a few candidates already goes through in several."""
    monkeypatch.setattr(frozen, "CHUNK", 4)


def inputs(b: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    s = (torch.rand(b, 1, 64, 64, generator=g) > 0.95).float()
    t = (torch.rand(b, 1, 64, 64, generator=g) > 0.95).float()
    u = torch.rand(b, 4, generator=g) - 0.5
    return s, t, u


def value_and_grads(net, s, t, u) -> tuple[torch.Tensor, ...]:
    t, u = t.clone().requires_grad_(True), u.clone().requires_grad_(True)
    pred = net.decode(torch.cat([net.encode_s(s), net.encode_t(t), u], dim=1))
    loss = ((pred - 0.25) ** 2).mean(dim=(-2, -1)).sum()
    g_t, g_u = torch.autograd.grad(loss, [t, u])
    return pred.detach(), g_t, g_u


def assert_same(a: tuple[torch.Tensor, ...], b: tuple[torch.Tensor, ...]) -> None:
    for x, y in zip(a, b, strict=True):
        scale = float(y.detach().abs().max()) or 1.0
        torch.testing.assert_close(x, y, atol=1e-5 * scale, rtol=1e-4)


@pytest.mark.parametrize("members", [1, 2])
def test_the_frozen_network_is_the_model_with_its_input_gradients(
    untrained_toolnet, small_chunks, members
) -> None:
    nets = [untrained_toolnet(i) for i in range(members)]
    model = nets[0] if members == 1 else Ensemble(nets).eval()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    fast = FrozenToolNet(model)
    s, t, u = inputs(11)  # 3 chunks of ≤ 4 rows
    with frozen_eval(model):
        assert_same(value_and_grads(fast, s, t, u), value_and_grads(model, s, t, u))
    # the model itself is untouched (folding made new tensors)
    for k, v in model.state_dict().items():
        assert torch.equal(v, before[k]), k
    assert all(p.requires_grad for p in model.parameters())


def test_batchnorm_folding_uses_the_running_statistics_whatever_the_mode(untrained_toolnet) -> None:
    model = untrained_toolnet(3)
    s, t, u = inputs(5)
    with torch.no_grad():
        expected = model(s, t, u)  # eval mode
        model.train()
        try:
            fast = FrozenToolNet(model)  # folded from running statistics, not batch ones
        finally:
            model.eval()
        got = fast(s, t, u)
    torch.testing.assert_close(got, expected, atol=1e-5, rtol=1e-4)


def test_evaluate_matches_the_autograd_objective_on_two_tasks(
    untrained_toolnet, small_chunks, two
) -> None:
    model = untrained_toolnet(0)
    obj = Objective(model, two.images)
    assert isinstance(obj.net, FrozenToolNet)
    g = torch.Generator().manual_seed(1)
    t = (torch.rand(9, 64, 64, generator=g) > 0.95).float()
    u = (torch.rand(9, 2, 4, generator=g) - 0.5) * 1.5
    with frozen_eval(model):
        ev = obj.evaluate(u, t=t, grad_t=True, grad_u=True)
        tv, uv = t.clone().requires_grad_(True), u.clone().requires_grad_(True)
        pred = obj.predict(obj.encode_tools(tv), uv)
        losses = obj.task_losses(pred)
        g_t, g_u = torch.autograd.grad(losses.sum(), [tv, uv])
    assert ev.task_losses.shape == (9, 2) and ev.predictions.shape == (9, 2, 64, 64)
    assert_same((ev.task_losses, ev.predictions, ev.grad_t, ev.grad_u), (losses, pred, g_t, g_u))
    # a fixed tool given as its latent scores the same
    z = obj.encode_tools(t[:1])
    fixed = obj.evaluate(u, z_t=z, grad_u=True)
    same_tool = obj.evaluate(u, t=t[:1].expand(9, -1, -1), grad_u=True)
    assert fixed.grad_t is None
    assert_same((fixed.task_losses, fixed.grad_u), (same_tool.task_losses, same_tool.grad_u))


def test_worker_threads_and_chunks_change_nothing(untrained_toolnet, small_chunks, two) -> None:
    obj = Objective(untrained_toolnet(0), two.images)
    g = torch.Generator().manual_seed(2)
    t = (torch.rand(10, 64, 64, generator=g) > 0.95).float()
    u = torch.rand(10, 2, 4, generator=g) - 0.5
    one = evaluate(obj.net, obj.z_s, obj.target_blur, u, t=t, grad_t=True, workers=1)
    many = evaluate(obj.net, obj.z_s, obj.target_blur, u, t=t, grad_t=True, workers=2)
    whole = evaluate(obj.net, obj.z_s, obj.target_blur, u, t=t, grad_t=True, chunk=64, workers=1)
    for other in (many, whole):
        assert_same(
            (other.task_losses, other.predictions, other.grad_t),
            (one.task_losses, one.predictions, one.grad_t),
        )


def test_the_tool_update_is_algorithm_2_on_the_gradient(
    untrained_toolnet, small_chunks, two
) -> None:
    obj = Objective(untrained_toolnet(0), two.images)
    g = torch.Generator().manual_seed(3)
    t = (torch.rand(7, 64, 64, generator=g) > 0.95).float()
    u = torch.rand(7, 2, 4, generator=g) - 0.5
    ev = obj.evaluate(u, t=t, grad_t=True)
    fused = obj.evaluate(u, t=t, grad_t=True, tool_update=optimize_tool)
    assert fused.grad_t is None and fused.new_t is not None and ev.grad_t is not None
    assert torch.equal(fused.new_t, optimize_tool(t, ev.grad_t))
    with pytest.raises(ValueError):
        obj.evaluate(u, t=t, tool_update=optimize_tool)


def test_a_model_it_does_not_know_is_used_as_it_is(untrained_toolnet, two) -> None:
    class Wrapped(torch.nn.Module):
        """A Tool-Net behind another class: not folded, the generic autograd path runs."""

        def __init__(self) -> None:
            super().__init__()
            self.inner = untrained_toolnet(0)
            self.cfg = self.inner.cfg
            self.encode_s, self.encode_t = self.inner.encode_s, self.inner.encode_t

        def decode(self, z: torch.Tensor) -> torch.Tensor:
            return self.inner.decode(z)

    model = Wrapped().eval()
    assert freeze(model) is model
    generic = Objective(model, two.images)
    fast = Objective(model.inner, two.images)
    t = (torch.rand(3, 64, 64, generator=torch.Generator().manual_seed(4)) > 0.95).float()
    u = torch.rand(3, 2, 4, generator=torch.Generator().manual_seed(5)) - 0.5
    with frozen_eval(model):
        a = generic.evaluate(u, t=t, grad_t=True, grad_u=True, tool_update=optimize_tool)
        b = fast.evaluate(u, t=t, grad_t=True, grad_u=True, tool_update=optimize_tool)
    assert_same((a.task_losses, a.predictions, a.grad_u), (b.task_losses, b.predictions, b.grad_u))
    assert a.new_t is not None and b.new_t is not None
    assert (a.new_t != b.new_t).sum() <= 2  # float summation order may flip a tie


def test_for_rows_covers_every_row_once_and_restores_the_thread_count() -> None:
    threads = torch.get_num_threads()
    seen = np.zeros(23, dtype=int)
    names = set()
    lock = threading.Lock()

    def fn(sl: slice) -> None:
        assert not torch.is_grad_enabled()
        with lock:
            seen[sl] += 1
            names.add(threading.current_thread().name)

    for workers in (1, 3):
        seen[:] = 0
        for_rows(fn, 23, 5, workers)
        assert (seen == 1).all()
        assert torch.get_num_threads() == threads

    def boom(sl: slice) -> None:
        raise RuntimeError("chunk failed")

    with pytest.raises(RuntimeError, match="chunk failed"):
        for_rows(boom, 10, 2, 2)
    assert torch.get_num_threads() == threads
