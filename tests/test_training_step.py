"""The training step: compiled and eager give the same losses; a compiler failure falls back."""

from __future__ import annotations

import copy

import pytest
import torch

from toolstudio.training.epochs import Stepper
from toolstudio.training.loop import make_optimizer

CPU = torch.device("cpu")


def _batch(seed: int = 0, n: int = 4) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(seed)
    s = (torch.rand(n, 1, 64, 64, generator=g) > 0.9).float()
    t = (torch.rand(n, 1, 64, 64, generator=g) > 0.95).float()
    u = torch.rand(n, 4, generator=g) - 0.5
    return s, t, u, torch.rand(n, 1, 64, 64, generator=g)


def _losses(stepper: Stepper, steps: int = 3) -> list[float]:
    return [float(stepper.step(_batch(k))) for k in range(steps)]


def _pair(untrained_toolnet, **compiled) -> tuple[Stepper, Stepper]:
    eager_model = untrained_toolnet().train()
    other_model = copy.deepcopy(eager_model)
    eager = Stepper(eager_model, make_optimizer(eager_model, 1e-3, CPU), "fp32")
    other = Stepper(other_model, make_optimizer(other_model, 1e-3, CPU), "fp32", **compiled)
    return eager, other


def test_compiled_step_gives_the_eager_losses(untrained_toolnet) -> None:
    """The graph torch.compile captures (dynamo + AOT autograd: forward, backward) takes the
    same steps from the same weights: the losses of 3 steps agree within float rounding."""
    eager, compiled = _pair(untrained_toolnet, compile=True, backend="aot_eager")
    expected, got = _losses(eager), _losses(compiled)
    assert compiled.compiled, "the compiled path ran (no fallback)"
    assert got == pytest.approx(expected, rel=1e-4)
    assert expected[0] != expected[2], "the steps changed the weights"


def test_a_failing_compiler_falls_back_to_eager_steps(untrained_toolnet) -> None:
    def broken(gm, example_inputs):  # a backend that cannot compile anything
        raise RuntimeError("no compiler here")

    said: list[str] = []
    eager, fallback = _pair(untrained_toolnet, compile=True, backend=broken, log=said.append)
    assert _losses(fallback) == pytest.approx(_losses(eager), rel=1e-6)
    assert not fallback.compiled and len(said) == 1 and "eager steps" in said[0]
