"""The trial pool when things go wrong: a lost worker is replaced, an error the caller could not
unpickle comes back readable, and a wait that ends early leaves no queued job running. Real
worker processes and the real pymunk simulator."""

from __future__ import annotations

import pickle
from concurrent.futures import Future

import numpy as np
import pytest

from toolstudio.execute import Perturbation, Stream, execute_task
from toolstudio.layout import Layout
from toolstudio.optimize.trial_pool import TrialJob, TrialPool, readable_error, run_jobs
from toolstudio.wire import random_wire

LAYOUT = Layout.from_dict(
    {"name": "pool", "task": [{"name": "a", "start": [0.10, 0.38], "target": [-0.04, 0.40]}]}
)
TH_START, TH_END = np.array([0.3, 0.5]), np.array([0.7, -0.2])


def _job(trials: int = 2) -> TrialJob:
    wire = random_wire(np.random.default_rng(3), LAYOUT.rig)
    task = LAYOUT.tasks[0]
    return TrialJob(
        LAYOUT.rig, wire, TH_START, TH_END, task, trials, 4, Perturbation(), Stream.CONFIRM
    )


def _here(job: TrialJob) -> list[float]:
    return execute_task(
        job.rig, job.wire, job.theta_start, job.theta_end, job.task, trials=job.trials,
        seed=job.seed, stream=job.stream,
    ).chamfers.tolist()  # fmt: skip


def test_a_lost_worker_fails_its_job_and_a_fresh_one_takes_the_next() -> None:
    """Before, the dead worker's feeder failed every later job at once (and, with two workers,
    took them faster than the live one): a studio's checks failed for the rest of its life."""
    job = _job()
    pool = TrialPool(1)
    try:
        pool.start()
        dead = pool._procs[0]
        dead.kill()
        dead.wait()
        with pytest.raises(RuntimeError, match="a trial worker stopped"):
            pool.submit(job).result(timeout=60)
        assert pool._procs[0] is not dead and pool.running() == 1
        assert pool.submit(job).result(timeout=120).chamfers.tolist() == _here(job)
        (again,) = run_jobs([job], pool)
        assert again.tolist() == _here(job)
    finally:
        pool.close()
    assert pool.running() == 0


class _NeedsTwo(Exception):
    def __init__(self, what: str, why: str) -> None:
        super().__init__(f"{what}: {why}")


def test_a_workers_error_the_caller_could_not_unpickle_comes_back_named() -> None:
    """An exception whose `__init__` needs two arguments pickles but does not unpickle; sent as
    it is, the caller's unpickler failed half-way and every later reply of that pipe with it."""
    exc = _NeedsTwo("trial 3", "the object left the table")
    with pytest.raises(TypeError):
        pickle.loads(pickle.dumps(exc))
    sent = readable_error(exc)
    assert isinstance(pickle.loads(pickle.dumps(sent)), RuntimeError)
    assert "_NeedsTwo" in str(sent) and "the object left the table" in str(sent)
    plain = ValueError("a plain one")
    assert readable_error(plain) is plain


class _Kept(TrialPool):
    """The real pool, keeping the futures it hands out."""

    def __init__(self, workers: int) -> None:
        super().__init__(workers)
        self.futures: list[Future] = []

    def submit(self, job: TrialJob) -> Future:
        fut = super().submit(job)
        self.futures.append(fut)
        return fut


def test_a_wait_that_ends_early_cancels_the_jobs_not_yet_run() -> None:
    """A listener's error (or Ctrl-C) while the first job's answer is heard: the jobs still
    queued do not run on, so the next check does not wait behind them."""
    pool = _Kept(1)

    def listener(done: int, total: int) -> None:
        raise KeyError("the listener failed")

    try:
        with pytest.raises(KeyError):
            run_jobs([_job(3) for _ in range(4)], pool, on_job=listener)
        assert len(pool.futures) == 4
        assert pool.futures[0].done() and not pool.futures[0].cancelled()
        assert all(f.cancelled() for f in pool.futures[2:])
    finally:
        pool.close()
