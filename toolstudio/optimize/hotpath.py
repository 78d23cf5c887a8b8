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

Why the collector's objects are frozen during the toolstudio variant's generations
(`collector_paused`): each generation makes and drops thousands of small objects (chains, bend
plans, wires), so CPython's cyclic collector runs often, and each of its full passes walks every
object the process holds (≈290,000 after torch's import; more in the studio) though none of them
is garbage made by the run. `gc.freeze()` leaves those out of its passes while the run makes its
own; the run's objects are still collected as usual. Measured on the 2-core CPU machine, the
24 × 50 run: 2.24 → 1.91 thread-CPU s (medians of 5 alternated, load 0.7–1.1). The answers are
the same bits: the collector frees memory and decides nothing.
"""

from __future__ import annotations

import contextlib
import functools
import gc
from collections.abc import Iterator

from toolstudio.training.allocator import keep_freed_memory


@functools.cache
def allocator_kept() -> bool:
    """glibc's thresholds fixed for this process (once); False where there is no glibc."""
    return keep_freed_memory()


@contextlib.contextmanager
def collector_paused() -> Iterator[None]:
    """The objects alive at entry left out of the cyclic collector's passes until exit; nothing
    done where something is frozen already (`gc.unfreeze` would thaw what a host program froze
    for itself, e.g. before forking, or what a concurrent search froze)."""
    if gc.get_freeze_count():
        yield
        return
    gc.freeze()
    try:
        yield
    finally:
        gc.unfreeze()
