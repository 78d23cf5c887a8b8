"""A Tool-Net with fixed random weights for tests that need a real model but no training."""

from __future__ import annotations

import torch

from toolstudio.model import ToolNet

# Small layouts shared by the optimiser tests: one lateral push, and the paper's reversed pair
ONE = {"name": "one", "task": [{"name": "a", "start": [-0.08, 0.38], "target": [0.08, 0.38]}]}
TWO = {
    "name": "two",
    "task": [
        {"name": "a", "start": [-0.07, 0.40], "target": [0.07, 0.40]},
        {"name": "b", "start": [0.07, 0.40], "target": [-0.07, 0.40]},
    ],
}


def untrained_toolnet(seed: int = 0, joints: int = 2) -> ToolNet:
    """Seeded random weights, BatchNorm statistics of real-looking inputs, in eval mode.

    Non-trivial running statistics make eval mode differ from train mode, as in a trained model.
    """
    torch.manual_seed(seed)
    m = ToolNet()
    with torch.no_grad():
        m.train()
        m(torch.rand(32, 1, 64, 64), torch.rand(32, 1, 64, 64), torch.rand(32, 2 * joints) - 0.5)
    return m.eval()
