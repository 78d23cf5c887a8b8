"""glibc's malloc thresholds fixed for training: a step's freed memory is reused, not re-faulted."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

CHURN = textwrap.dedent(
    """
    import resource, sys
    import numpy as np
    from toolstudio.training.allocator import keep_freed_memory
    kept = keep_freed_memory() if sys.argv[1] == "kept" else None
    def step():  # a step's activations: 20 blocks of 4 MB alive together, then all freed
        blocks = [np.ones(4 << 20, np.uint8) for _ in range(20)]
        del blocks
    for _ in range(3):  # warm up
        step()
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(10):
        step()
    print(kept, resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
    """
)


def _faults(mode: str) -> tuple[str, int]:
    out = subprocess.run(
        [sys.executable, "-c", CHURN, mode], capture_output=True, text=True, check=True
    ).stdout.split()
    return out[0], int(out[1])


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_freed_blocks_are_reused_instead_of_mapped_and_faulted_again() -> None:
    kept, with_fix = _faults("kept")
    _, default = _faults("default")
    assert kept == "True"
    # by default glibc hands the freed 80 MB back to the system after every step (its trim
    # threshold follows the largest freed block) and faults all of it in again: ≈ 20,000 a step
    assert default > 50_000
    assert with_fix < default / 20
