"""An ordered parallel map on a Ray cluster: the `--ray [ADDRESS]` of collect, evaluate and the suites.

Why Ray and not a scheduler of our own: a lab's cluster already runs it (or starts it with
`ray start --head` on one node and `ray start --address HEAD:6379` on the others), and it
gives what a long run on many machines needs for free: resources per task (`num_cpus`, and
`num_gpus` fractions so several optimisers share one GPU), a task whose worker raised or died
started again (`max_retries`, `retry_exceptions`), and an object store so a model sent to
every task is serialised once.

The callers keep their results independent of the scheduling: every item carries its own seed
and the results come back in the items' order, whatever order the tasks finish in. A task that
still fails after its retries is never dropped: the others run to the end (their work is kept)
and then `PoolError` names every failed item with its error.

Nothing here imports the rest of the package, so any layer may use it; Ray itself is imported
only when a pool starts (the optional extra `toolstudio[ray]`).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import sys
import time
from collections import deque
from collections.abc import Callable, Generator, Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, TypeVar

T = TypeVar("T")
R = TypeVar("R")

LOCAL = "local"  # `--ray` with no address: a Ray cluster on this machine (`ray.init()`)
ADDRESS_HELP = (
    "run the work as Ray tasks: no ADDRESS starts a local Ray cluster, ADDRESS (HOST:PORT, "
    "ray://HOST:PORT or auto) joins a running one (needs `pip install 'toolstudio[ray]'`)"
)
INSTALL = "pip install 'toolstudio[ray]'"


class RayUnavailable(RuntimeError):
    """`--ray` asked for on a Python without Ray, or a cluster that cannot be reached."""


class PoolError(RuntimeError):
    """Items whose Ray task failed after its retries; `failures` holds (label, error) pairs."""

    def __init__(self, failures: list[tuple[str, str]], total: int, retries: int) -> None:
        self.failures = failures
        named = "; ".join(f"{label}: {error}" for label, error in failures)
        super().__init__(
            f"{len(failures)} of {total} Ray task(s) failed after {retries} retr"
            f"{'y' if retries == 1 else 'ies'}: {named}"
        )


def check_address(flag: str, address: str | None) -> str | None:
    """Refuse an `--ray` value that is no Ray address (a path swallowed by the optional value)."""
    if address is None or address in (LOCAL, "auto") or ":" in address:
        return address
    raise ValueError(
        f"{flag} {address!r} is not a Ray address (HOST:PORT, ray://HOST:PORT or auto); "
        f"to start a local cluster put {flag} last or after the positional arguments"
    )


@dataclass(frozen=True)
class Resources:
    """What one task asks of the cluster (Ray's scheduling units, not a limit it enforces)."""

    num_cpus: float = 1.0
    num_gpus: float = 0.0  # a fraction (0.25) lets that many tasks share one GPU

    def __post_init__(self) -> None:
        if self.num_cpus <= 0:
            raise ValueError(f"--ray-cpus must be more than 0, got {self.num_cpus}")
        if self.num_gpus < 0:
            raise ValueError(f"--ray-gpus must be ≥ 0 (a share of one GPU), got {self.num_gpus}")


def gpu_share(device: str, share: float | None) -> float:
    """The GPU fraction per task: `share` if given, else a quarter GPU on CUDA and none on CPU."""
    if share is not None:
        return share
    return 0.25 if device.startswith("cuda") else 0.0


@dataclass(frozen=True)
class RaySettings:
    """Where the tasks run and what each asks for: what `--ray`, `--ray-cpus`, ... say."""

    address: str | None = LOCAL
    resources: Resources = Resources()
    max_retries: int = 2

    def __post_init__(self) -> None:
        if self.max_retries < 0:
            raise ValueError(f"--ray-retries must be ≥ 0, got {self.max_retries}")

    @contextmanager
    def pool(self, log: Callable[[str], None] | None = None) -> Iterator[RayPool]:
        with cluster(self.address) as ray:
            check_fits(ray, self.resources)
            yield RayPool(ray, self.resources, self.max_retries, log)


def check_fits(ray: Any, res: Resources) -> None:
    """RayUnavailable when no node could run a task: Ray would wait for such a node forever."""
    nodes = [n.get("Resources", {}) for n in ray.nodes() if n.get("Alive")]
    for unit, want, flag in (
        ("CPU", res.num_cpus, "--ray-cpus"),
        ("GPU", res.num_gpus, "--ray-gpus"),
    ):
        most = max((float(n.get(unit, 0.0)) for n in nodes), default=0.0)
        if want > 0 and want > most:
            have = f"its largest node has {most:g}" if most else "it has none"
            raise RayUnavailable(
                f"each task asks for {want:g} {unit}(s) ({flag}) but {have}: "
                + (
                    "ask for fewer"
                    if most
                    else f"drop {flag} (and --device cuda) or add {unit} nodes"
                )
            )


def add_ray_arguments(p: argparse.ArgumentParser, gpus: bool = False) -> None:
    """The `--ray [ADDRESS]` options (and `--ray-gpus` where the work can run on CUDA)."""
    p.add_argument("--ray", nargs="?", const=LOCAL, metavar="ADDRESS", help=ADDRESS_HELP)
    p.add_argument("--ray-cpus", type=float, default=1.0, help="--ray: CPUs each task asks for")
    if gpus:
        p.add_argument(
            "--ray-gpus",
            type=float,
            help="--ray: GPU share each task asks for (default 0.25 with --device cuda, else 0)",
        )
    p.add_argument(
        "--ray-retries", type=int, default=2, help="--ray: times a failed task is started again"
    )


def ray_settings(args: argparse.Namespace, device: str = "cpu") -> RaySettings | None:
    """The settings the command line asks for (None: no `--ray`); ValueError / RayUnavailable
    before any work starts when they cannot be met."""
    if getattr(args, "ray", None) is None:
        return None
    address = check_address("--ray", args.ray)
    if importlib.util.find_spec("ray") is None:
        raise RayUnavailable(f"--ray needs Ray, which is not installed: {INSTALL}")
    share = gpu_share(device, getattr(args, "ray_gpus", None))
    return RaySettings(address, Resources(args.ray_cpus, share), args.ray_retries)


def _ray() -> Any:
    try:
        import ray
    except ImportError:
        raise RayUnavailable(f"--ray needs Ray, which is not installed: {INSTALL}") from None
    return ray


@contextmanager
def cluster(address: str | None = LOCAL, num_cpus: int | None = None) -> Iterator[Any]:
    """Ray, connected: to a running cluster at `address`, or to a new local one (shut down after).

    A Ray already initialised in this process (a test's cluster, a notebook's) is used as it is
    and left running.
    """
    ray = _ray()
    if ray.is_initialized():
        yield ray
        return
    kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
    if address not in (None, LOCAL):
        kwargs["address"] = address
    elif num_cpus is not None:
        kwargs["num_cpus"] = num_cpus
    try:
        ray.init(**kwargs)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        raise RayUnavailable(f"cannot reach the Ray cluster at {address}: {exc}") from None
    try:
        yield ray
    finally:
        ray.shutdown()


def _call(fn: Callable[[Any], Any], item: Any) -> Any:
    return fn(item)


def _error_line(exc: BaseException) -> str:
    """The original exception of a Ray task, as one line (`ValueError: ...`)."""
    cause = getattr(exc, "cause", None) or exc
    text = str(cause).strip().splitlines()
    last = text[-1] if text else ""
    if type(cause).__name__ in last:
        return last
    return f"{type(cause).__name__}: {last}" if last else type(cause).__name__


@dataclass
class RayPool:
    """`map(fn, items)` as Ray tasks on the cluster of `cluster(...)`, results in item order."""

    ray: Any
    resources: Resources = Resources()
    max_retries: int = 2
    log: Callable[[str], None] | None = None  # one line per finished task (None: stderr)

    def _remote(self) -> Any:
        return self.ray.remote(_call).options(
            num_cpus=self.resources.num_cpus,
            num_gpus=self.resources.num_gpus,
            max_retries=self.max_retries,
            retry_exceptions=True,
        )

    def slots(self) -> int:
        """How many of these tasks the cluster runs at once (its CPUs over each task's)."""
        cpus = float(self.ray.cluster_resources().get("CPU", 1.0))
        return max(1, int(cpus // self.resources.num_cpus))

    def map(
        self, fn: Callable[[Any], Any], items: Sequence[Any], labels: Sequence[str] | None = None
    ) -> list[Any]:
        """fn(item) for every item as one Ray task each; PoolError if any fails for good.

        `fn` is sent to the object store once (a model bound into it is not copied per task).
        Every task runs to its end before a failure is raised, so none is lost with another.
        """
        ray, log = self.ray, self.log or _stderr
        labels = list(labels) if labels is not None else [f"item {i}" for i in range(len(items))]
        remote, fn_ref = self._remote(), ray.put(fn)
        refs = [remote.remote(fn_ref, item) for item in items]
        index = {ref: i for i, ref in enumerate(refs)}
        results: list[Any] = [None] * len(refs)
        failures: list[tuple[int, str]] = []
        pending, done, t0 = list(refs), 0, time.perf_counter()
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            for ref in ready:
                i, done = index[ref], done + 1
                try:
                    results[i] = ray.get(ref)
                    state = "done"
                except Exception as exc:  # a task's own error, after its retries
                    failures.append((i, _error_line(exc)))
                    state = f"FAILED ({failures[-1][1]})"
                log(
                    f"ray {done}/{len(refs)} {labels[i]}: {state} ({time.perf_counter() - t0:.0f} s)"
                )
        if failures:
            failures.sort()
            raise PoolError([(labels[i], err) for i, err in failures], len(refs), self.max_retries)
        return results

    def imap(
        self,
        fn: Callable[[T], R],
        items: Iterable[T],
        in_flight: int,
        on_done: Callable[[T, R], None] | None = None,
        label: Callable[[T], str] = str,
    ) -> Generator[R, None, None]:
        """fn(item) yielded in item order with at most `in_flight` tasks started ahead.

        For long or endless item streams that a consumer may stop early (closing the generator
        cancels the tasks still running). `on_done(item, result)` sees each result as it
        comes, in any order. A task that fails for good raises PoolError when its turn comes.
        """
        ray, log = self.ray, self.log or _stderr
        remote, fn_ref = self._remote(), ray.put(fn)
        source = iter(items)
        pending: deque[tuple[T, Any]] = deque()
        finished: dict[Any, tuple[bool, Any]] = {}
        done, t0 = 0, time.perf_counter()

        def submit() -> None:
            for item in source:
                pending.append((item, remote.remote(fn_ref, item)))
                return

        for _ in range(max(1, in_flight)):
            submit()
        try:
            while pending:
                item, ref = pending[0]
                if ref not in finished:
                    waiting = {r: it for it, r in pending if r not in finished}
                    ready, _ = ray.wait(list(waiting), num_returns=1)
                    for r in ready:
                        done += 1
                        try:
                            finished[r] = (True, ray.get(r))
                        except Exception as exc:  # a task's own error, after its retries
                            finished[r] = (False, _error_line(exc))
                        ok, value = finished[r]
                        if ok and on_done is not None:
                            on_done(waiting[r], value)
                        state = "done" if ok else f"FAILED ({value})"
                        log(
                            f"ray {done} {label(waiting[r])}: {state} ({time.perf_counter() - t0:.0f} s)"
                        )
                    continue
                pending.popleft()
                ok, value = finished.pop(ref)
                if not ok:
                    raise PoolError([(label(item), value)], done, self.max_retries)
                submit()
                yield value
        finally:
            for _, r in pending:
                with contextlib.suppress(Exception):
                    ray.cancel(r, force=True)


def _stderr(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


__all__ = [
    "ADDRESS_HELP",
    "LOCAL",
    "PoolError",
    "RayPool",
    "RaySettings",
    "RayUnavailable",
    "Resources",
    "add_ray_arguments",
    "check_address",
    "check_fits",
    "cluster",
    "gpu_share",
    "ray_settings",
]
