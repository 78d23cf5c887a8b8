"""Fixtures shared by the test modules."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from concurrent.futures import Future

import pytest
import torch

from toolstudio.model import ToolNet
from toolstudio.optimize.trial_pool import TrialJob, TrialPool


def _untrained_toolnet(seed: int = 0, joints: int = 2) -> ToolNet:
    """Seeded random weights, BatchNorm statistics of real-looking inputs, in eval mode.

    Non-trivial running statistics make eval mode differ from train mode, as in a trained model.
    """
    torch.manual_seed(seed)
    m = ToolNet()
    with torch.no_grad():
        m.train()
        m(torch.rand(32, 1, 64, 64), torch.rand(32, 1, 64, 64), torch.rand(32, 2 * joints) - 0.5)
    return m.eval()


@pytest.fixture(scope="session")
def untrained_toolnet() -> Callable[..., ToolNet]:
    """Builds a Tool-Net with fixed random weights, for tests that need a real model but no
    training: `untrained_toolnet(seed=0, joints=2)`."""
    return _untrained_toolnet


class CountedPool(TrialPool):
    """The real trial pool (its worker processes), with the jobs it was given kept: where a
    test asks which trials ran in the workers."""

    def __init__(self, workers: int = 2) -> None:
        super().__init__(workers)
        self.jobs: list[TrialJob] = []

    def submit(self, job: TrialJob) -> Future:
        self.jobs.append(job)
        return super().submit(job)


@pytest.fixture
def counted_pool() -> Iterator[CountedPool]:
    """Two workers, spawned by the first job (or `start`), ended after the test."""
    pool = CountedPool(2)
    yield pool
    pool.close()
