"""Running tool jobs on worker processes; records come back one kept move at a time.

Why processes: pymunk stepping and OpenCV calls are Python-bound, so threads would not help.
Each worker takes the next tool from a shared queue (load balance) and sends every record as soon
as it exists, so the single writer in the parent can flush it: a crash loses at most the moves in
flight. Records arrive in any order; the file does not need an order (the reader sorts into the
canonical one), so results are identical whatever the number of workers.

Workers ignore Ctrl-C (the parent handles it and stops them) and die with their parent (Linux
`PR_SET_PDEATHSIG`, plus a parent check between tools), so a SIGKILLed collection leaves no
orphans burning CPU.

Start method: `fork` costs milliseconds where `spawn` costs about a second (a third of the
paper-sized collection), but a forked child inherits every lock of the parent's other threads.
OpenCV's thread pool is such a thread (a child deadlocked in its first OpenCV call), so it is shut
down (`cv2.setNumThreads(1)`) while the workers are forked, and they are forked before any queue
feeder thread exists. The idle OpenBLAS pools of numpy and of OpenCV's own OpenBLAS (one thread
each on 2 cores, started at import) shut themselves down in their fork handlers, so a throw-away
fork that exits at once clears them first (`_fork_handlers_ran`). With any other thread alive,
Python or native (a GUI, a web server, torch's OpenMP pool, Rerun), workers are spawned instead.
"""

from __future__ import annotations

import contextlib
import ctypes
import multiprocessing as mp
import os
import queue
import signal
import sys
import threading
import time
import traceback
import warnings
from collections.abc import Generator, Iterator
from dataclasses import dataclass
from typing import Any

import cv2

from toolstudio.data.collect import CollectConfig, RigFactory, ToolJob, collect_tool
from toolstudio.data.fileformat import KIND_MOVE, KIND_TOOL, KIND_TOOL_END
from toolstudio.data.records import MoveEntry, ToolEnd, ToolEntry


class WorkerError(RuntimeError):
    """A worker process failed; the message carries its traceback."""


@dataclass(frozen=True)
class Message:
    """One record for the writer: kind + encoded payload, plus what progress and stats need."""

    kind: bytes
    payload: bytes
    tool: int
    changed: bool | None = None  # for moves
    end: ToolEnd | None = None  # for tool ends


def _message(entry: ToolEntry | MoveEntry | ToolEnd) -> Message:
    if isinstance(entry, ToolEntry):
        return Message(KIND_TOOL, entry.encode(), entry.tool)
    if isinstance(entry, MoveEntry):
        return Message(KIND_MOVE, entry.encode(), entry.tool, changed=entry.changed)
    return Message(KIND_TOOL_END, entry.encode(), entry.tool, end=entry)


def run_inline(
    jobs: list[ToolJob], factory: RigFactory, seed: int, cfg: CollectConfig
) -> Iterator[Message]:
    """One process: the same messages, in job order (for --workers 1, tests and debugging)."""
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        for job in jobs:
            rig = factory(job.tool)
            try:
                for entry in collect_tool(rig, job, seed, cfg):
                    yield _message(entry)
            finally:
                rig.close()
    finally:
        cv2.setNumThreads(threads)


def die_with_parent() -> None:
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG


def _worker(
    jobs: mp.Queue,
    results: mp.Queue,
    factory: RigFactory,
    seed: int,
    cfg: CollectConfig,
) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    parent = os.getppid()  # the collector (fork or spawn): die with it
    die_with_parent()
    cv2.setNumThreads(1)
    try:
        while (job := jobs.get()) is not None:
            if os.getppid() != parent:
                return
            rig = factory(job.tool)
            try:
                for entry in collect_tool(rig, job, seed, cfg):
                    results.put(_message(entry))
            finally:
                rig.close()
    except BaseException:
        results.put(("error", traceback.format_exc()))
        return
    results.put(("done", None))


def _native_threads() -> int:
    """OS threads of this process (Python's, and native pools: torch/OpenMP, Rerun, OpenCV)."""
    try:
        return len(os.listdir("/proc/self/task"))
    except OSError:
        return max(threading.active_count(), 2)  # unknown: assume other threads exist


def _context() -> Any:  # a fork or spawn context (BaseContext declares no Process)
    """fork (instant) from a single-threaded process, else spawn (≈0.5 s of imports per worker).

    A forked child inherits every lock any other thread held at that instant, Python's (a web
    server, a GUI) or native (an OpenMP pool after torch ran, Rerun's sink): it may wait on one
    forever. So fork only when this is the process's only thread (call with OpenCV's pool joined)
    once the threads that stop themselves at fork (OpenBLAS pools) are gone.
    Not forkserver: its workers are the server's children, so they outlive a killed collector
    (and keep its stdout open), where spawned workers die with it (PR_SET_PDEATHSIG).
    """
    if "fork" not in mp.get_all_start_methods():
        return mp.get_context("spawn")
    if _native_threads() > 1 and threading.active_count() == 1:
        _fork_handlers_ran()  # only native threads: maybe pools that stop at fork
    if _native_threads() == 1:
        return mp.get_context("fork")
    return mp.get_context("spawn")


def _fork_handlers_ran(timeout: float = 2.0) -> bool:
    """Fork a child that exits at once, so the libraries' fork handlers run in this process.

    numpy's and OpenCV's OpenBLAS stop their idle thread pools before a fork (and start them
    again when next needed), which leaves this process single-threaded if nothing else runs.
    The child only calls _exit; should it hang all the same (a foreign at-fork hook), it is
    killed after `timeout` and the workers are spawned.
    """
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # 3.12+: fork of a threaded process
        pid = os.fork()
    if pid == 0:  # pragma: no cover - the child
        os._exit(0)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        done, _ = os.waitpid(pid, os.WNOHANG)
        if done:
            return True
        time.sleep(0.001)
    os.kill(pid, signal.SIGKILL)
    os.waitpid(pid, 0)
    return False


def run_parallel(
    jobs: list[ToolJob], factory: RigFactory, seed: int, cfg: CollectConfig, workers: int
) -> Generator[Message, None, None]:
    """Messages from `workers` processes in arrival order; stops them on exit, error or Ctrl-C."""
    if workers <= 1 or len(jobs) <= 1:
        yield from run_inline(jobs, factory, seed, cfg)
        return
    workers = min(workers, len(jobs))
    procs, job_q, result_q = _start_workers(jobs, factory, seed, cfg, workers)
    try:
        running = workers
        while running:
            try:
                msg = result_q.get(timeout=0.5)
            except queue.Empty:
                _check_alive(procs)
                continue
            if isinstance(msg, tuple):
                if msg[0] == "error":
                    raise WorkerError(f"a collection worker failed:\n{msg[1]}")
                running -= 1
                continue
            yield msg
    finally:
        for p in procs:
            if p.is_alive():
                p.terminate()
        for p in procs:
            p.join(timeout=5)
        job_q.close()
        result_q.close()
        job_q.cancel_join_thread()
        result_q.cancel_join_thread()


def _start_workers(
    jobs: list[ToolJob], factory: RigFactory, seed: int, cfg: CollectConfig, workers: int
) -> tuple[list, mp.Queue, mp.Queue]:
    """`workers` started processes, every job queued for them and one stop sign each."""
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)  # joins OpenCV's pool, so a plain CLI run is single-threaded here
    ctx = _context()
    job_q: mp.Queue = ctx.Queue()
    result_q: mp.Queue = ctx.Queue()
    procs = [
        ctx.Process(
            target=_worker,
            args=(job_q, result_q, factory, seed, cfg),
            daemon=True,
            name=f"toolstudio-collect-{i}",
        )
        for i in range(workers)
    ]
    # Fork before any queue feeder thread exists, and without OpenCV's thread pool: a child that
    # inherits the pool's locks deadlocks in its first OpenCV call (setNumThreads(1) joined it).
    try:
        for p in procs:
            p.start()
    finally:
        cv2.setNumThreads(threads)
    for job in jobs:
        job_q.put(job)
    for _ in range(workers):
        job_q.put(None)
    return procs, job_q, result_q


def _check_alive(procs: list) -> None:
    """A `WorkerError` when a worker died, or all exited without saying "done"."""
    dead = [p for p in procs if p.exitcode not in (None, 0)]
    if dead:
        raise WorkerError(
            f"collection worker {dead[0].name} died (exit code {dead[0].exitcode})"
        ) from None
    if all(p.exitcode is not None for p in procs):  # gone without saying "done"
        raise WorkerError("every collection worker exited before finishing its tools") from None
