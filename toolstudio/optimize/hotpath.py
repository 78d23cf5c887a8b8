"""The CPU settings the optimiser's hot path runs under, set once and recorded.

Why each (measured on the 2-core CPU machine, B = 256 rows, one thread, CPU seconds per
1000 × 51 batches of the paper variant; benchmarks/hot_path.py):

- **glibc keeps freed memory** (`training.allocator.keep_freed_memory`): a chunk's activations
  (2 MB tensors at 64 × 64 px) were served by fresh `mmap`s and given back on free, so every chunk
  page-faulted and zeroed them again (`fill_` and the first write of each kernel):
  18.9 → 14.6 CPU s. Set once per process; the cost is that memory one batch freed stays for
  the next (tens of MB).
- **Denormals flushed to zero** while a chunk runs: the decoder's Sigmoid saturates on the
  background (outputs ≈ 1e-30), so its input gradient and every convolution behind it run on
  subnormal floats, which the FPU handles in microcode: 14.6 → 13.1 CPU s with the allocator.
  A value below 1.2e-38 becomes 0; no loss, gradient sign or ranking a test pins moves. The
  flag is per thread, so it is set around each chunk on the thread that runs it and cleared after.

`torch.compile` of the step is `compiled.py`'s; it is not on by default (see there why).
"""

from __future__ import annotations

import contextlib
import functools
from collections.abc import Iterator

import torch

from toolstudio.training.allocator import keep_freed_memory


@functools.cache
def allocator_kept() -> bool:
    """glibc's thresholds fixed for this process (once); False where there is no glibc."""
    return keep_freed_memory()


@contextlib.contextmanager
def flush_denormals() -> Iterator[None]:
    """Subnormal floats flushed to zero on this thread inside the block (CPU with SSE3 only).

    Cleared afterwards: PyTorch starts with the flag off and offers no getter, and numpy on the
    same thread must see the IEEE behaviour it expects.
    """
    on = torch.set_flush_denormal(True)
    try:
        yield
    finally:
        if on:
            torch.set_flush_denormal(False)
