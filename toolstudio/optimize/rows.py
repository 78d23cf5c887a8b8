"""Independent rows (candidates) in cache-sized chunks, on one thread or a few worker threads.

Why chunks: a batch of 1000 candidates' activations does not fit in cache, and each operation on
the whole batch streams it through memory (and, for fresh large tensors, through page faults);
chunk by chunk, an operation's output is still in cache for the next one. Candidates never
interact (the model runs in eval mode; Algorithm 2 and eq. (traj-opt) work per candidate), so
chunking changes nothing but speed.

Why worker threads and not PyTorch's intra-op threads: the operations are small, and an OpenMP
team meets at a barrier after every one of them. On a busy two-core machine a team member that
the OS has descheduled stalls every operation (measured: two intra-op threads ten times slower
than one while other jobs ran). Chunks handed to workers that each run single-threaded kernels
need no barrier: a stalled worker delays only its own chunk, and the other takes the rest. A
chunk's result does not depend on which worker ran it, so the run is as deterministic as on one
thread.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

import torch

_pools: dict[int, ThreadPoolExecutor] = {}
_lock = threading.Lock()


def _pool(workers: int) -> ThreadPoolExecutor:
    with _lock:
        pool = _pools.get(workers)
        if pool is None:
            pool = ThreadPoolExecutor(
                workers,
                thread_name_prefix="toolstudio-rows",
                initializer=torch.set_num_threads,
                initargs=(1,),
            )
            _pools[workers] = pool
        return pool


def row_slices(n: int, size: int) -> list[slice]:
    size = max(1, size)
    return [slice(i, min(i + size, n)) for i in range(0, n, size)]


def default_workers(device: torch.device | str = "cpu") -> int:
    """The optimiser's CPU thread budget (`OptimizeConfig.cpu_threads` sets it); 1 off the CPU."""
    return torch.get_num_threads() if torch.device(device).type == "cpu" else 1


def for_rows(fn: Callable[[slice], None], n: int, size: int, workers: int = 1) -> None:
    """fn(rows) for consecutive slices of `size` rows covering range(n), without autograd.

    fn writes its results into tensors the caller allocated (disjoint rows per call). With
    workers > 1 the slices go to that many threads, each with one intra-op thread.
    """
    slices = row_slices(n, size)

    def run(sl: slice) -> None:
        with torch.no_grad():  # grad mode is per thread
            fn(sl)

    if workers <= 1 or len(slices) <= 1:
        for sl in slices:
            run(sl)
        return
    prev = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        for _ in _pool(min(workers, len(slices))).map(run, slices):
            pass
    finally:
        torch.set_num_threads(prev)
