"""The hand-written few-channel kernels (optimize/kernels.py): PyTorch's layers to rounding, the
optimiser's answer unchanged, and PyTorch's path when they cannot be built.

The tests that compare the kernels need them built (an x86-64 CPU with AVX2 and a C++ compiler,
as on every machine this project runs on); elsewhere they are skipped, saying why.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from toolnet_fixtures import TWO

from toolstudio.checkpoint import load_model, shipped_model_path
from toolstudio.layout import Layout
from toolstudio.optimize import kernels, pixels
from toolstudio.optimize.frozen import FrozenToolNet
from toolstudio.optimize.objective import frozen_eval
from toolstudio.optimize.optimizer import OptimizeConfig, Problem, optimize

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def built() -> None:
    kernels.use_kernels(None)
    if (why := kernels.status()) != "small_conv":
        pytest.skip(f"kernels not built here: {why}")
    yield
    kernels.use_kernels(None)


def _close(x: torch.Tensor, y: torch.Tensor) -> None:
    torch.testing.assert_close(x, y, atol=1e-5 * float(y.abs().max()), rtol=1e-4)


def _gates(x: torch.Tensor, m: torch.Tensor) -> dict[int, torch.Tensor]:
    return {kernels.NONE: x, kernels.RELU: x * (m > 0), kernels.SIGMOID: x * m * (1 - m)}


LAYERS = [(1, 4, 64), (4, 8, 32), (8, 16, 16), (16, 32, 8), (32, 64, 4)]  # the Tool-Net's


@pytest.mark.parametrize(("c_in", "c_out", "size"), LAYERS)
def test_the_convolution_and_its_transpose_are_pytorchs(built, c_in, c_out, size) -> None:
    """Every layer shape of the Tool-Net, both kernels (≤ 16 px: channels innermost), 11 images:
    more than one group of the small kernel and a partial register tile."""
    g = torch.Generator().manual_seed(c_in)
    n = 11
    x, m = torch.randn(n, c_in, size, size, generator=g), torch.rand(n, c_in, size, size) - 0.3
    w, b = torch.randn(c_out, c_in, 3, 3, generator=g), torch.randn(c_out, generator=g)
    for gate, xg in _gates(x, m).items():
        mask = None if gate == kernels.NONE else m
        for act, f in ((kernels.NONE, lambda v: v), (kernels.RELU, torch.relu)):
            _close(kernels.conv(x, w, b, act, gate, mask), f(F.conv2d(xg, w, b, 2, 1)))
    # the transpose from c_out channels at size / 2 to c_in at size (the input gradient)
    half = (n, c_out, size // 2, size // 2)
    y, my, bt = torch.randn(*half, generator=g), torch.rand(*half) - 0.3, torch.randn(c_in)
    for gate, yg in _gates(y, my).items():
        mask = None if gate == kernels.NONE else my
        for act, f in ((kernels.NONE, lambda v: v), (kernels.RELU, torch.relu)):
            want = f(F.conv_transpose2d(yg, w, bt, 2, 1, 1))
            _close(kernels.deconv(y, w, bt, act, gate, mask), want)
    out = torch.empty(n, c_in, size, size)
    kernels.deconv(y, w, None, kernels.SIGMOID, out=out)
    _close(out, torch.sigmoid(F.conv_transpose2d(y, w, None, 2, 1, 1)))


def _stack_weights(g: torch.Generator) -> list[torch.Tensor]:
    return [torch.randn(o, i, 3, 3, generator=g) / (3 * i**0.5) for i, o, _ in LAYERS]


def test_a_whole_stack_in_one_call_is_pytorchs_layer_by_layer(built) -> None:
    """The Tool-Net's encoder stack forward (every activation kept) and its input gradient (the
    transposes, ReLU gates) and the decoder's (transposes, the last a Sigmoid into `out`), on 11
    images: a partial group."""
    g = torch.Generator().manual_seed(3)
    ws, bs = _stack_weights(g), [torch.randn(o, generator=g) for _, o, _ in LAYERS]
    x = torch.randn(11, 1, 64, 64, generator=g)
    steps = [kernels.Step(w, b, False, kernels.RELU) for w, b in zip(ws, bs, strict=True)]
    got, want = kernels.stack(x, steps, keep=True), []
    for w, b in zip(ws, bs, strict=True):
        want.append(torch.relu(F.conv2d(want[-1] if want else x, w, b, 2, 1)))
    for a, b in zip(got, want, strict=True):
        _close(a, b)
    back = [
        kernels.Step(w, None, True, gate=kernels.RELU, m=o) for w, o in zip(ws, want, strict=True)
    ][::-1]
    gx = torch.randn(want[-1].shape, generator=g)
    (grad,) = kernels.stack(gx, back, keep=False)
    ref = gx
    for w, o in reversed(list(zip(ws, want, strict=True))):
        ref = F.conv_transpose2d(ref * (o > 0), w, None, 2, 1, 1)
    _close(grad, ref)
    # the decoder: transposes from 64 channels at 2 px to 1 at 64 px, the last one a Sigmoid
    acts = [kernels.RELU] * 4 + [kernels.SIGMOID]
    b_up = [torch.randn(i, generator=g) for i, _, _ in LAYERS]
    up = [kernels.Step(w, b, True, a) for w, b, a in zip(ws[::-1], b_up[::-1], acts, strict=True)]
    out = torch.empty(11, 1, 64, 64)
    assert kernels.stack(want[-1], up, keep=False, out=out)[0] is out
    ref = want[-1]
    for st in up:
        ref = F.conv_transpose2d(ref, st.weight, st.bias, 2, 1, 1)
        ref = torch.sigmoid(ref) if st.act == kernels.SIGMOID else torch.relu(ref)
    _close(out, ref)


def test_the_loss_and_algorithm_2_are_pytorchs(built) -> None:
    g = torch.Generator().manual_seed(0)
    pred, target = torch.rand(6, 2, 64, 64, generator=g), torch.rand(2, 64, 64, generator=g)
    loss = torch.empty(6, 2)
    grad = kernels.mse_rows(pred, target, loss, 2.0 / 4096, True)
    _close(loss, ((pred - target) ** 2).mean(dim=(-2, -1)))
    _close(grad, 2.0 / 4096 * (pred - target))
    t, dt = (torch.rand(9, 64, 64, generator=g) > 0.9).float(), torch.randn(9, 64, 64, generator=g)
    fast = pixels.optimize_tool(t, dt, workers=1)
    kernels.use_kernels(False)
    assert torch.equal(fast, pixels.optimize_tool(t, dt, workers=1))  # no ties: the same pixels


@pytest.fixture(scope="module")
def paper_model() -> torch.nn.Module:
    return load_model(shipped_model_path("toolnet-paper.pt"))[0]


def test_the_frozen_net_with_kernels_is_the_model_with_its_input_gradients(
    built, paper_model
) -> None:
    g = torch.Generator().manual_seed(0)
    s, t = ((torch.rand(5, 1, 64, 64, generator=g) > 0.95).float() for _ in range(2))
    u = torch.rand(5, 4, generator=g) - 0.5
    fast = FrozenToolNet(paper_model)
    with frozen_eval(paper_model):
        got, want = (_value_and_grads(net, s, t, u) for net in (fast, paper_model))
    for a, b in zip(got, want, strict=True):
        _close(a, b)


def _value_and_grads(net, s, t, u) -> tuple[torch.Tensor, ...]:
    t, u = t.clone().requires_grad_(True), u.clone().requires_grad_(True)
    pred = net.decode(torch.cat([net.encode_s(s), net.encode_t(t), u], dim=1))
    loss = ((pred - 0.25) ** 2).mean(dim=(-2, -1)).sum()
    return (pred.detach(), *torch.autograd.grad(loss, [t, u]))


def _answer(model, problem: Problem):
    cfg = OptimizeConfig(mode="both", variant="paper", batch=12, iters=3, seed=0)
    return optimize(model, problem, cfg)


def test_the_optimiser_gives_the_same_answer_with_and_without_them(built, paper_model) -> None:
    two = Problem.from_layout(Layout.from_dict(TWO))
    fast = _answer(paper_model, two)
    kernels.use_kernels(False)
    plain = _answer(paper_model, two)
    assert kernels.status() == "pytorch (TOOLSTUDIO_KERNELS=0)"
    assert (fast.iteration, fast.index) == (plain.iteration, plain.index)
    np.testing.assert_array_equal(fast.tool, plain.tool)
    np.testing.assert_allclose(fast.u, plain.u, atol=1e-5)
    for key in ("best", "mean"):
        np.testing.assert_allclose(fast.history[key], plain.history[key], rtol=1e-4)


def test_without_a_compiler_pytorchs_kernels_run_and_say_why(
    monkeypatch, tmp_path, paper_model
) -> None:
    two = Problem.from_layout(Layout.from_dict(TWO))
    kernels.use_kernels(False)
    plain = _answer(paper_model, two)
    monkeypatch.setenv(kernels.CACHE_ENV, str(tmp_path / "cache"))
    monkeypatch.setenv("CXX", str(tmp_path / "no-such-compiler"))
    kernels.use_kernels(None)
    try:
        fallback = _answer(paper_model, two)
        assert kernels.status().startswith("pytorch (FileNotFoundError"), kernels.status()
    finally:
        kernels.use_kernels(None)
    assert (fallback.loss, fallback.iteration, fallback.index) == (
        plain.loss,
        plain.iteration,
        plain.index,
    )
    np.testing.assert_array_equal(fallback.tool, plain.tool)


def test_two_processes_building_at_once_both_get_the_library(tmp_path) -> None:
    if kernels.compiler() is None:
        pytest.skip("no C++ compiler")
    env = {**os.environ, kernels.CACHE_ENV: str(tmp_path), "PYTHONPATH": str(ROOT)}
    env.pop(kernels.ENV, None)
    code = "from toolstudio.optimize import kernels; print(kernels.status())"
    procs = [
        subprocess.Popen([sys.executable, "-c", code], env=env, stdout=subprocess.PIPE, text=True)
        for _ in range(2)
    ]
    outs = [p.communicate(timeout=300)[0].strip() for p in procs]
    assert [p.returncode for p in procs] == [0, 0]
    assert outs == ["small_conv", "small_conv"] or all(o.startswith("pytorch (a CPU") for o in outs)
    if outs[0] == "small_conv":
        assert [p.name for p in tmp_path.iterdir()] == [next(tmp_path.glob("small_conv-*.so")).name]
