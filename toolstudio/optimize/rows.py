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

Why a stop check per chunk: at B = 4096 one iteration takes many seconds, and a Cancel that
waits for the iteration to end took 12.5 s. Inside `stop_between_chunks(should_stop)` every
chunk first asks `should_stop()` and raises `StopRequested` when it says yes, so a stop lands
within one chunk (milliseconds); the optimiser discards the iteration in progress and keeps the
best of the iterations it finished. Asking changes no number: a run that is never stopped is
the same run.
"""

from __future__ import annotations

import contextlib
import contextvars
import threading
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager

import torch

_pools: dict[int, ThreadPoolExecutor] = {}
_lock = threading.Lock()
_should_stop: contextvars.ContextVar[Callable[[], bool] | None] = contextvars.ContextVar(
    "toolstudio_should_stop", default=None
)


class StopRequested(Exception):
    """A stop was asked between two chunks: the work in progress is to be discarded."""


@contextmanager
def stop_between_chunks(should_stop: Callable[[], bool] | None) -> Iterator[None]:
    """Within the block, chunk loops on this thread ask `should_stop()` before every chunk.

    A context variable rather than a parameter: the chunk loops sit several calls below the
    optimiser's iteration loop (objective → frozen network → rows), and each run (the studio's,
    a test's) keeps its own stop in its own thread.
    """
    token = _should_stop.set(should_stop)
    try:
        yield
    finally:
        _should_stop.reset(token)


def check_stop() -> None:
    """Raise `StopRequested` when the enclosing `stop_between_chunks` asks to stop."""
    stop = _should_stop.get()
    if stop is not None and stop():
        raise StopRequested


def checked_slices(n: int, size: int) -> Iterator[slice]:
    """`row_slices`, asking `check_stop()` before each slice is handed out."""
    for sl in row_slices(n, size):
        check_stop()
        yield sl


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


@contextlib.contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """PyTorch's intra-op threads set to `n` inside the block and restored after it (also on an
    exception): small batches run on one thread for the barrier reason above."""
    prev = torch.get_num_threads()
    torch.set_num_threads(max(1, int(n)))
    try:
        yield
    finally:
        torch.set_num_threads(prev)


def row_slices(n: int, size: int) -> list[slice]:
    size = max(1, size)
    return [slice(i, min(i + size, n)) for i in range(0, n, size)]


def default_workers(device: torch.device | str = "cpu") -> int:
    """The optimiser's CPU thread budget (`OptimizeConfig.cpu_threads` sets it); 1 off the CPU."""
    return torch.get_num_threads() if torch.device(device).type == "cpu" else 1


def for_rows(fn: Callable[[slice], None], n: int, size: int, workers: int = 1) -> None:
    """fn(rows) for consecutive slices of `size` rows covering range(n), without autograd.

    fn writes its results into tensors the caller allocated (disjoint rows per call). With
    workers > 1 the slices go to that many threads, each with one intra-op thread. Inside
    `stop_between_chunks`, each slice first asks to stop (on whichever thread runs it).
    """
    slices = row_slices(n, size)
    stop = _should_stop.get()  # the workers do not see this thread's context
    halted = threading.Event()  # once stopped, the queued slices end without asking again

    def run(sl: slice) -> None:
        if stop is not None and (halted.is_set() or stop()):
            halted.set()
            raise StopRequested
        with torch.no_grad():  # grad mode is per thread
            fn(sl)

    if workers <= 1 or len(slices) <= 1:
        for sl in slices:
            run(sl)
        return
    with torch_threads(1):
        for _ in _pool(min(workers, len(slices))).map(run, slices):
            pass
