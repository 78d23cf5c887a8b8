"""An ordered parallel map over independent, slow evaluation jobs (suite candidates, tasks).

Why: a hard-suite candidate costs minutes of simulator calls and depends on nothing but its own
seed, so candidates can run side by side; but what a suite holds must not depend on how many
workers built it. So results come back in item order whatever order they finish in, and only
`workers` items are in flight at a time: a consumer that stops early (the suite is full) wastes at
most the items already started. `on_done` sees every result the moment it exists, in any order,
so a journal written there loses nothing a crash interrupts except the items still running.
On a Ray cluster (`ray`: a `RayPool`) the items are Ray tasks instead, `workers` of them ahead.

Workers are spawned (not forked: the parent may hold torch's or Rerun's threads), ignore Ctrl-C
(the parent stops them) and die with their parent, so a killed build leaves no orphans.
"""

from __future__ import annotations

import multiprocessing as mp
import signal
from collections import deque
from collections.abc import Callable, Generator, Iterable
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from typing import TypeVar

from toolstudio.data.workers import die_with_parent
from toolstudio.scale.ray_pool import RayPool

T = TypeVar("T")
R = TypeVar("R")


def _worker_init() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    die_with_parent()


def _report(on_done: Callable[[T, R], None], item: T) -> Callable[[Future[R]], None]:
    def done(future: Future[R]) -> None:
        if not future.cancelled() and future.exception() is None:
            on_done(item, future.result())

    return done


def ordered_map(
    fn: Callable[[T], R],
    items: Iterable[T],
    workers: int = 1,
    on_done: Callable[[T, R], None] | None = None,
    ray: RayPool | None = None,
    label: Callable[[T], str] = str,
    lookahead: int | None = None,
) -> Generator[R, None, None]:
    """fn(item) for each item, yielded in item order; `workers` > 1 runs them in processes.

    `fn` and the items must be picklable (a module-level function, plain data) when workers > 1.
    Closing the iterator early cancels what has not started and stops the workers. While the
    oldest item runs, later ones keep the other workers busy, up to `lookahead` items (default
    4 × workers) past it: what an early stop may waste.
    `ray`: run them as Ray tasks on that pool's cluster (`label` names an item in its progress).
    """
    if ray is not None:
        yield from ray.imap(fn, items, workers, on_done, label)
        return
    lookahead = max(lookahead or 4 * workers, workers)
    if workers <= 1:
        for item in items:
            result = fn(item)
            if on_done is not None:
                on_done(item, result)
            yield result
        return
    yield from _in_processes(fn, items, workers, on_done, lookahead)


def _in_processes(
    fn: Callable[[T], R],
    items: Iterable[T],
    workers: int,
    on_done: Callable[[T, R], None] | None,
    lookahead: int,
) -> Generator[R, None, None]:
    """`ordered_map` on `workers` spawned processes; closing it stops them (see there)."""
    source = iter(items)
    pending: deque[tuple[T, Future[R]]] = deque()  # in item order, done or not
    pool = ProcessPoolExecutor(
        workers, mp_context=mp.get_context("spawn"), initializer=_worker_init
    )
    try:

        def fill() -> None:
            """Keep every worker busy, looking at most `lookahead` items past the oldest."""
            while sum(not f.done() for _, f in pending) < workers and len(pending) < lookahead:
                for item in source:
                    future = pool.submit(fn, item)
                    if on_done is not None:
                        future.add_done_callback(_report(on_done, item))
                    pending.append((item, future))
                    break
                else:
                    return  # no items left

        fill()
        while pending:
            future = pending[0][1]
            if not future.done():
                wait([f for _, f in pending if not f.done()], return_when=FIRST_COMPLETED)
                fill()
                continue
            pending.popleft()
            result = future.result()  # a worker's exception is raised here, in the parent
            fill()
            yield result
    finally:
        for _, future in pending:
            future.cancel()
        # Items still running after an early stop may take minutes each: stop them rather than
        # wait (the executor has no public way to, hence its process table).
        for proc in list((getattr(pool, "_processes", None) or {}).values()):
            proc.terminate()
        pool.shutdown(wait=True, cancel_futures=True)
