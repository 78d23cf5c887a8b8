"""The compiled optimiser step gives the eager step's answer, and falls back to it by itself.

`toolstudio.optimize.compiled`: with `TOOLSTUDIO_COMPILE=1` (here `use_compiled(True)`) each
chunk's forward, L and input gradients run as one `torch.compile`d function; where compiling
cannot work (no C++ compiler, a failing backend) the eager step runs instead and `status()`
says why. By default the graph goes through Dynamo and AOTAutograd with the `aot_eager` backend
(tens of seconds on the loaded 2-core machine); `TOOLSTUDIO_TEST_INDUCTOR=1` compiles it with Inductor (minutes on the 2-core machine).
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Iterator

import numpy as np
import pytest
import torch
from toolnet_fixtures import TWO

from toolstudio.layout import Layout
from toolstudio.optimize import compiled, kernels
from toolstudio.optimize.objective import Objective
from toolstudio.optimize.optimizer import OptimizeConfig, Problem, optimize

BACKEND = "inductor" if os.environ.get("TOOLSTUDIO_TEST_INDUCTOR") == "1" else "aot_eager"


@pytest.fixture
def two() -> Problem:
    return Problem.from_layout(Layout.from_dict(TWO))


@pytest.fixture(autouse=True)
def eager_after() -> Iterator[None]:
    """The compiled step is compared with PyTorch's eager kernels (the hand-written ones round
    differently, and this untrained net's near-equal losses pick their best by rounding:
    tests/test_optimize_kernels.py compares those on the trained net)."""
    kernels.use_kernels(False)
    yield
    compiled.use_compiled(None)
    kernels.use_kernels(None)


def _evaluate(model, problem: Problem) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(1)
    t = (torch.rand(5, 64, 64, generator=g) > 0.9).float()
    u = torch.rand(5, problem.n_tasks, 4, generator=g) - 0.5
    ev = Objective(model, problem.images).evaluate(u, t=t, grad_t=True, grad_u=True)
    assert ev.grad_t is not None and ev.grad_u is not None
    return ev.task_losses, ev.predictions, ev.grad_t, ev.grad_u


def _assert_close(a: tuple[torch.Tensor, ...], b: tuple[torch.Tensor, ...]) -> None:
    for x, y in zip(a, b, strict=True):
        scale = float(y.abs().max()) or 1.0
        torch.testing.assert_close(x, y, atol=1e-5 * scale, rtol=1e-4)


def test_compiled_and_eager_steps_give_the_same_answer(untrained_toolnet, two) -> None:
    if reason := compiled.unavailable(torch.device("cpu")) if BACKEND == "inductor" else None:
        pytest.skip(f"compile unavailable: {reason}")
    model = untrained_toolnet()
    cfg = OptimizeConfig(mode="both", variant="paper", batch=5, iters=3, seed=0)
    compiled.use_compiled(False)
    eager = optimize(model, two, cfg)
    assert compiled.status() == "eager"
    compiled.use_compiled(True, BACKEND)
    sol = optimize(model, two, cfg)
    assert compiled.status() == "compiled"
    # the same candidate, iteration, tool and trajectory; L within float rounding, at every
    # iteration (the mean over the batch: every candidate's L, after steps by its gradients)
    assert (sol.iteration, sol.index) == (eager.iteration, eager.index)
    np.testing.assert_array_equal(sol.tool, eager.tool)
    np.testing.assert_allclose(sol.u, eager.u, atol=1e-5)
    for key in ("best", "mean"):
        np.testing.assert_allclose(sol.history[key], eager.history[key], rtol=1e-4)


def test_without_a_compiler_the_eager_step_runs_and_says_why(
    untrained_toolnet, two, monkeypatch: pytest.MonkeyPatch
) -> None:
    model = untrained_toolnet()
    compiled.use_compiled(False)
    eager = _evaluate(model, two)
    monkeypatch.delenv("CXX", raising=False)
    monkeypatch.setattr(shutil, "which", lambda name: None)
    compiled.use_compiled(True, "inductor")
    _assert_close(_evaluate(model, two), eager)
    assert compiled.status() == "eager (no C++ compiler (g++ / clang++ / $CXX) for Inductor)"
    assert not compiled.wanted()  # for the rest of the process


def test_a_failing_compile_falls_back_to_the_eager_step(untrained_toolnet, two) -> None:
    def broken(gm, example_inputs):  # a backend that cannot compile anything
        raise RuntimeError("no code for you")

    model = untrained_toolnet()
    compiled.use_compiled(False)
    eager = _evaluate(model, two)
    compiled.use_compiled(True, broken)
    _assert_close(_evaluate(model, two), eager)
    assert compiled.status().startswith("eager (compile failed: BackendCompilerFailed")
