"""Rerun's sink calls, each with a time limit, so a recording that cannot be written never hangs
the run it records.

A file sink whose writer thread died (a full disk) may never answer a flush; its calls run on
one daemon thread (`bounded`) that is given up on after `SINK_TIMEOUT_S`, and `disk_full` tells
a full disk from other failures so the recorder can say which in one line.
"""

from __future__ import annotations

import ctypes
import queue
import re
import tempfile
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import rerun as rr
import rerun_bindings

from toolstudio.atomic import DISK_FULL_ERRNOS, is_disk_full

# Rerun's sink setup, flush and close take milliseconds; a file sink whose writer thread died (a
# full disk) may never answer, so each waits at most this long before the recording is dropped.
SINK_TIMEOUT_S = 10.0
_PROBE_BYTES = 1 << 20  # a failed sink that cannot write 1 MiB beside the file: a full disk
# Streams whose sink stopped answering: never dropped (dropping one flushes, i.e. waits for ever).
ABANDONED: list[Any] = []


def abandon(rec: Any) -> None:
    """Keep `rec` alive for the life of the process, its teardown included.

    A list alone is not enough: at exit Python clears module globals, the stream's `__del__`
    then flushes into the dead sink and the process never ends (seen in 1 of 2 runs of
    tests/test_full_disk.py's driver, all its steps done). One reference that nothing owns keeps
    the stream from ever being finalised; the OS reclaims it with the process."""
    ABANDONED.append(rec)
    ctypes.pythonapi.Py_IncRef(ctypes.py_object(rec))


@dataclass
class _Job:
    call: Callable[[], Any]
    done: threading.Event = field(default_factory=threading.Event)
    error: BaseException | None = None


class _SinkThread:
    """One daemon thread that runs Rerun's sink calls for the whole process, so a call can be
    given up on without a new thread per call (and the thread count stays flat)."""

    def __init__(self) -> None:
        self.jobs: queue.SimpleQueue[_Job] = queue.SimpleQueue()
        threading.Thread(target=self._serve, name="rerun-sink", daemon=True).start()

    def _serve(self) -> None:
        while True:
            job = self.jobs.get()
            try:
                job.call()
            except BaseException as exc:
                job.error = exc
            finally:
                job.done.set()
                del job  # holds the stream: its last reference must be the recorder's


_sink_thread: _SinkThread | None = None
_sink_lock = threading.Lock()


def bounded(call: Callable[[], Any], timeout: float | None = None) -> BaseException | None:
    """Run a Rerun call that may block for ever on the sink thread: the error it raised, a
    TimeoutError when it did not return in time (default `SINK_TIMEOUT_S`; that thread is then
    left to its call and the next one gets a new thread), None when it worked."""
    global _sink_thread
    with _sink_lock:
        worker = _sink_thread = _sink_thread or _SinkThread()
    job = _Job(call)
    worker.jobs.put(job)
    limit = SINK_TIMEOUT_S if timeout is None else timeout
    if not job.done.wait(limit):
        with _sink_lock:
            if _sink_thread is worker:
                _sink_thread = None
        return TimeoutError(f"Rerun's file sink did not answer within {limit:.0f} s")
    return job.error


def close_stream(rec: rr.RecordingStream) -> None:
    """Flush, write the footer and close the sinks (run through `bounded`)."""
    rec.flush(timeout_sec=SINK_TIMEOUT_S)
    rec.disconnect()


def disk_full(path: Path, error: BaseException) -> bool:
    """Whether Rerun's failure to write `path` was a full disk: its own message says so
    ("(os error 28)"), or 1 MiB does not fit beside the file either."""
    match = re.search(r"os error (\d+)", str(error))
    if match:
        return int(match.group(1)) in DISK_FULL_ERRNOS
    try:
        with tempfile.TemporaryFile(dir=path.parent) as f:
            f.write(bytes(_PROBE_BYTES))
            f.flush()
    except OSError as exc:
        return is_disk_full(exc)
    return False


def release_streams() -> None:
    """Have Rerun flush and free every recording stream nothing references any more.

    Without it each closed stream keeps its batcher and sink threads until the process ends.
    """
    rerun_bindings.flush_and_cleanup_orphaned_recordings()
