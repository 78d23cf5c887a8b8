"""The CPU setting the optimiser's hot path runs under, set once per process and recorded.

Why glibc keeps freed memory (`training.allocator.keep_freed_memory`): a chunk's activations
(2 MB tensors at 64 × 64 px for 128 rows) were served by fresh `mmap`s and given back on free,
so every chunk page-faulted and zeroed them again (`fill_` and the first write of each kernel).
Measured on the 2-core CPU machine, B = 256 rows on one thread, CPU seconds per 1000 × 51
batches of the paper variant: 18.9 → 14.6 (benchmarks/hot_path.py, docs/optimizer.md). The
cost is that memory one batch freed stays in the process for the next (tens of MB).

Measured and not kept: flushing denormals to zero (no difference: this model's activations and
gradients stay far from the subnormal range), channels-last, other chunk sizes (docs/optimizer.md).
`torch.compile` of the step is `compiled.py`'s, opt-in.
"""

from __future__ import annotations

import functools

from toolstudio.training.allocator import keep_freed_memory


@functools.cache
def allocator_kept() -> bool:
    """glibc's thresholds fixed for this process (once); False where there is no glibc."""
    return keep_freed_memory()
