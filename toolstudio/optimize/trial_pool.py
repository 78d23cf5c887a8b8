"""Simulator trials in a few worker processes, started once and reused (the studio's pool).

Why processes: the optimiser keeps one core busy with its iterations while a check or a
confirmation runs beside it, and pymunk's stepping holds the GIL, so a thread would slow both.
Why the results are the same as one after another in one process: trial k of a task draws its
perturbation from (seed, stream, k) alone (`execute.execute_task`), and a simulated rig carries
nothing from one trial to the next (each stages the scene afresh: `execute.run_trial`); so a
task's trials split into ranges (`first_trial` on) give the very chamfers of one call
(`tests/test_early_answer.py`). A job that records (`TrialJob.record`: the closed loop learns
from the round-end check's moves) also sends back each feasible trial's move, and `run_jobs`
hands them on in the order one process would have heard them (`tests/test_closed_loop.py`).
The workers are fresh processes, not forks: the studio's process holds threads (viser,
PyTorch) that a fork would copy mid-lock.
"""

from __future__ import annotations

import contextlib
import functools
import os
import pickle
import queue
import subprocess
import sys
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import Future
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from toolstudio.config import RigConfig
from toolstudio.execute import Perturbation, Stream, execute_task
from toolstudio.layout import Task
from toolstudio.rig.base import MoveRecord
from toolstudio.wire import Wire

TRIAL_WORKERS = 2  # the machine the studio is measured on has two cores


@dataclass(frozen=True)
class TrialJob:
    """Trials `first` .. `first + trials - 1` of one wire and move on one task."""

    rig: RigConfig
    wire: Wire
    theta_start: NDArray[np.float64]
    theta_end: NDArray[np.float64]
    task: Task
    trials: int
    seed: int
    perturbation: Perturbation
    stream: Stream
    first: int = 0
    engine: str = "pymunk"
    record: bool = False  # send back each feasible trial's move (θ and s at every frame)

    def split(self, parts: int) -> list[TrialJob]:
        """The same trials in up to `parts` consecutive ranges (the first ones one longer)."""
        parts = max(1, min(parts, self.trials))
        size, extra = divmod(self.trials, parts)
        out, first = [], self.first
        for i in range(parts):
            n = size + (i < extra)
            out.append(replace(self, trials=n, first=first))
            first += n
        return out


@dataclass(frozen=True)
class JobResult:
    """A job's d_chamfer per trial [px] and, where it records, its feasible trials' moves in
    trial order (≈ 4.2 kB pickled per frame: 64×64 uint8 images, `benchmarks/pool_check.py`)."""

    chamfers: NDArray[np.float64]
    moves: tuple[MoveRecord, ...] = ()


_rigs: dict[bytes, Any] = {}  # a worker's simulated rigs, one per (rig, engine)


def run_job(job: TrialJob, rig: Any = None) -> JobResult:
    """The job's trials on `rig` or the worker's own simulator."""
    if rig is None:
        from toolstudio.rig.backends import simulator

        key = pickle.dumps((job.rig, job.engine))
        rig = _rigs.get(key)
        if rig is None:
            rig = _rigs[key] = simulator(job.rig, job.engine)
    moves: list[MoveRecord] = []
    ex = execute_task(
        job.rig, job.wire, job.theta_start, job.theta_end, job.task, trials=job.trials,
        seed=job.seed, perturbation=job.perturbation, rig=rig, first_trial=job.first,
        stream=job.stream, on_move=moves.append if job.record else None,
    )  # fmt: skip
    return JobResult(np.asarray(ex.chamfers, dtype=float), tuple(moves))


class TrialPool:
    """`workers` Python processes that run `TrialJob`s, one job at a time each; spawned by
    `start` (or the first job) and ended by `close` (the studio's own `close`).

    Plain subprocesses (`python -m toolstudio.optimize.trial_pool`), not `multiprocessing`:
    its spawned workers re-run the caller's main module, so a script that builds a studio at
    its top level without `if __name__ == "__main__"` would start a studio in every worker.
    """

    def __init__(self, workers: int = TRIAL_WORKERS) -> None:
        self.workers = max(1, int(workers))
        self._jobs: queue.SimpleQueue[tuple[TrialJob, Future] | None] = queue.SimpleQueue()
        self._procs: list[subprocess.Popen] = []
        self._feeders: list[threading.Thread] = []
        self._lock = threading.Lock()
        self.closed = False

    def start(self) -> None:
        """Spawn the workers now, once (they import the simulator while other work goes on)."""
        with self._lock:
            if self.closed:
                raise RuntimeError("the trial pool is closed")
            if self._procs:
                return
            for i in range(self.workers):
                self._procs.append(_spawn())
                feeder = threading.Thread(
                    target=self._feed, args=(i,), name=f"trial-pool-{i}", daemon=True
                )
                feeder.start()
                self._feeders.append(feeder)

    def _feed(self, slot: int) -> None:
        """Hand jobs to one worker, one at a time, and its answers to their futures.

        A worker whose stream broke (it died, or a reply could not be read: an unpickler that
        fails leaves the rest of that reply in the pipe, so every later read would fail on it)
        fails the job it had, and is replaced by a fresh one for the next job: a studio's later
        checks do not fail, or queue behind a jammed pipe, for one lost worker."""
        while (item := self._jobs.get()) is not None:
            job, fut = item
            if not fut.set_running_or_notify_cancel():
                continue
            proc = self._procs[slot]
            assert proc.stdin is not None and proc.stdout is not None
            try:
                pickle.dump(job, proc.stdin)
                proc.stdin.flush()
                ok, value = pickle.load(proc.stdout)
            except Exception as exc:
                replaced = self._replace(slot)  # before the caller hears of it
                fut.set_exception(RuntimeError(f"a trial worker stopped: {exc}"))
                if not replaced:
                    return
                continue
            if ok:
                fut.set_result(value)
            else:
                fut.set_exception(value)

    def _replace(self, slot: int) -> bool:
        """The worker in `slot` ended and a fresh one started in its place (not once closed)."""
        _end(self._procs[slot], kill=True)
        with self._lock:
            if self.closed:
                return False
            self._procs[slot] = _spawn()
        return True

    def submit(self, job: TrialJob) -> Future:
        self.start()
        fut: Future = Future()
        self._jobs.put((job, fut))
        return fut

    def running(self) -> int:
        """How many worker processes are alive (none before `start` and after `close`)."""
        return sum(p.poll() is None for p in self._procs)

    def close(self) -> None:
        """No more jobs: the queued ones cancelled, each worker told to end and waited for."""
        with self._lock:
            self.closed = True
            procs = self._procs
        while True:  # jobs no worker took yet
            try:
                item = self._jobs.get_nowait()
            except queue.Empty:
                break
            if item is not None:
                item[1].cancel()
        for _ in procs:
            self._jobs.put(None)
        for feeder in self._feeders:
            feeder.join()
        for proc in procs:
            _end(proc)


def _spawn() -> subprocess.Popen:
    env = os.environ | {"PYTHONPATH": os.pathsep.join(p for p in sys.path if p)}
    return subprocess.Popen(
        [sys.executable, "-m", __name__], stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env
    )


def _end(proc: subprocess.Popen, kill: bool = False) -> None:
    """The worker told to end (its input closed), killed if it does not within 10 s."""
    if kill:
        proc.kill()
    for pipe in (proc.stdin, proc.stdout):
        if pipe is not None:
            with contextlib.suppress(OSError):
                pipe.close()  # stdin's end: the worker exits
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def run_jobs(
    jobs: Sequence[TrialJob],
    pool: TrialPool | None,
    on_job: Callable[[int, int], None] | None = None,
    rig: Any = None,
    on_move: Callable[[int, MoveRecord], None] | None = None,
) -> list[NDArray[np.float64]]:
    """Each job's chamfers, in the order given: spread over `pool`'s workers (a job split in
    ranges only where there are fewer jobs than workers: each range costs a round trip, a
    target image and a tool built, ≈ 10 ms, as much as a trial), else one after another here. `on_job(done, total)` hears the trials
    done so far, as each range ends. `rig`: the simulator to run them on here (no pool).
    `on_move(i, move)` hears each move job i recorded (`TrialJob.record`) in the order one
    process would: job by job, trial by trial, whichever worker ran which range; it is called
    here, in the caller's thread, as each range arrives."""
    total, done = sum(j.trials for j in jobs), 0
    parts: list[list[Callable[[], JobResult]]]  # each job's ranges, to wait for in order
    futures: list[Future] = []  # cancelled if the wait ends early
    if pool is None:
        parts = [[functools.partial(run_job, job, rig)] for job in jobs]
    else:  # every range submitted before the first is waited for
        ranges = -(-pool.workers // max(1, len(jobs)))  # a job split only to fill idle workers
        submitted = [[pool.submit(p) for p in job.split(ranges)] for job in jobs]
        futures = [f for job_futures in submitted for f in job_futures]
        parts = [[f.result for f in job_futures] for job_futures in submitted]
    results = []
    try:
        for i, job_parts in enumerate(parts):
            pieces = []
            for part in job_parts:
                piece = part()
                pieces.append(piece.chamfers)
                if on_move is not None:
                    for move in piece.moves:
                        on_move(i, move)
                done += len(piece.chamfers)
                if on_job is not None:
                    on_job(done, total)
            results.append(np.concatenate(pieces))
    except BaseException:  # a failed range, a listener's error, Ctrl-C: the rest not run
        for f in futures:
            f.cancel()
        raise
    return results


def _serve() -> None:
    """A worker: jobs from stdin, (ok, `JobResult` or the exception) to stdout, until stdin ends;
    anything else the job prints goes to stderr, not into the answers. What a trial imports
    on first use is loaded first, before any job waits for it (the hand-bent wire's bend
    rules bring trimesh: 1.4 s, more under load)."""
    import toolstudio.fabricate.rules
    import toolstudio.rig.sim  # noqa: F401

    answers = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)
    jobs = sys.stdin.buffer
    while True:
        try:
            job = pickle.load(jobs)
        except EOFError:
            return
        try:
            reply: tuple[bool, Any] = (True, run_job(job))
        except Exception as exc:  # the caller's future raises it
            reply = (False, readable_error(exc))
        pickle.dump(reply, answers)
        answers.flush()


def readable_error(exc: BaseException) -> BaseException:
    """`exc`, or a RuntimeError naming it where the caller could not unpickle it (an exception
    whose `__init__` needs more than its message, or of a class only the worker has)."""
    try:
        pickle.loads(pickle.dumps(exc))
    except Exception:
        return RuntimeError(f"{type(exc).__module__}.{type(exc).__qualname__}: {exc}")
    return exc


if __name__ == "__main__":
    # this module's own names, not __main__'s: a reply pickled as `__main__.JobResult` would
    # not load in the caller, whose __main__ is another program
    from toolstudio.optimize.trial_pool import _serve as serve

    serve()
