"""Tool-Net has the paper's architecture, n is a parameter, and gradients reach t and u."""

from __future__ import annotations

import json

import pytest
import torch
from torch import nn

from toolstudio.model import ToolNet, ToolNetConfig


def inputs(b: int, n: int, grad: bool = False) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(0)
    s = (torch.rand(b, 1, 64, 64, generator=g) > 0.95).float()
    t = (torch.rand(b, 1, 64, 64, generator=g) > 0.95).float().requires_grad_(grad)
    u = (torch.rand(b, 2 * n, generator=g) - 0.5).requires_grad_(grad)
    return s, t, u


@pytest.mark.parametrize("n", [2, 3])
def test_output_is_an_image_in_0_1_for_any_number_of_joints(n: int) -> None:
    model = ToolNet(ToolNetConfig(n_joints=n)).eval()
    with torch.no_grad():
        out = model(*inputs(5, n))
    assert out.shape == (5, 1, 64, 64)
    assert float(out.min()) > 0.0 and float(out.max()) < 1.0
    assert model.fc[0].in_features == 256 + 2 * n  # z = (z_s, z_t, u)
    with pytest.raises(RuntimeError):
        model(*inputs(2, n + 1))  # a u of the wrong size is refused, not silently used


def test_layers_follow_the_paper() -> None:
    model = ToolNet()
    convs = [m for m in model.encode_s.modules() if isinstance(m, nn.Conv2d)]
    assert [c.out_channels for c in convs] == [4, 8, 16, 32, 64]
    assert all(
        c.kernel_size == (3, 3) and c.stride == (2, 2) and c.padding == (1, 1) for c in convs
    )
    # a BatchNorm after every conv; the two encoders are alike but do not share weights
    assert sum(isinstance(m, nn.BatchNorm2d) for m in model.encode_s.modules()) == 5
    assert model.encode_s.conv[0].weight is not model.encode_t.conv[0].weight
    assert model.encode_s.fc[1].out_features == 128
    fc = [m.out_features for m in model.fc if isinstance(m, nn.Linear)]
    assert fc == [260, 128, 128, 128, 256]
    deconvs = [m for m in model.deconv if isinstance(m, nn.ConvTranspose2d)]
    assert [d.out_channels for d in deconvs] == [32, 16, 8, 4, 1]
    # BatchNorm on every deconvolution but the last, which ends in a Sigmoid
    assert sum(isinstance(m, nn.BatchNorm2d) for m in model.deconv) == 4
    assert isinstance(model.deconv[-1], nn.Sigmoid)
    assert isinstance(model.deconv[-2], nn.ConvTranspose2d)


@pytest.mark.parametrize("n", [2, 3])
def test_gradients_reach_tool_image_and_trajectory(n: int) -> None:
    model = ToolNet(ToolNetConfig(n_joints=n)).eval()
    s, t, u = inputs(3, n, grad=True)
    target = torch.zeros(3, 1, 64, 64)
    target[:, :, 30:36, 30:36] = 1
    nn.functional.mse_loss(model(s, t, u), target).backward()
    for g in (t.grad, u.grad):
        assert g is not None and torch.isfinite(g).all() and g.abs().sum() > 0
    # each batch member's loss term depends only on its own inputs (eval-mode BatchNorm)
    s, t, u = inputs(3, n, grad=True)
    model(s, t, u)[0].sum().backward()
    assert t.grad[1:].abs().sum() == 0 and u.grad[1:].abs().sum() == 0


def test_config_round_trips() -> None:
    cfg = ToolNetConfig(n_joints=3)
    assert ToolNetConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
