"""While an arm is held, every signal that would end the process stops the move and the torque.

Python turns only SIGINT into an exception; any other signal whose default ends the process
(SIGTERM from `kill`, SIGHUP from a closed terminal, ...) would end it with no clean-up, the
servos powered and a move running on to its goal. While an arm is held, `hold` installs one
handler (main thread only, once however many arms): every move in progress, in any thread, stops
at its next frame with the torque off, then the previous handler runs (chained, not replaced), or
with the default disposition `StopSignal` unwinds the main thread and the process exits 128 + N.
Further signals are then ignored so the clean-up is not cut short. Which signals (`STOP_SIGNALS`,
`FATAL_BY_DEFAULT`), which are left to the servos' Bus Watchdog and why: docs/reliability.md
("Signals") and docs/hardware.md. An application that opens the arm outside its main
thread calls `install()` from the main thread first.
"""

from __future__ import annotations

import contextlib
import signal
import threading
import weakref
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any, Protocol

# Requests to stop: a move stops whoever handles them (Python, an application, the default).
REQUEST_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
# The other signals whose default action ends the process and that a Python handler can see (the
# names some platforms lack are skipped); caught only while at that default.
_FATAL_NAMES = (
    "SIGQUIT", "SIGUSR1", "SIGUSR2", "SIGPIPE", "SIGALRM", "SIGSTKFLT", "SIGXCPU", "SIGXFSZ",
    "SIGVTALRM", "SIGPROF", "SIGIO", "SIGPWR", "SIGEMT",
)  # fmt: skip
_REALTIME = (
    tuple(range(signal.SIGRTMIN, signal.SIGRTMAX + 1)) if hasattr(signal, "SIGRTMIN") else ()
)
FATAL_BY_DEFAULT: tuple[int, ...] = (
    tuple(dict.fromkeys(getattr(signal, name) for name in _FATAL_NAMES if hasattr(signal, name)))
    + _REALTIME
)
STOP_SIGNALS: tuple[int, ...] = REQUEST_SIGNALS + FATAL_BY_DEFAULT


def signal_name(signum: int) -> str:
    """SIGTERM, or SIGRTMIN+3 for a real-time signal (which `signal.Signals` does not name)."""
    try:
        return signal.Signals(signum).name
    except ValueError:
        return f"SIGRTMIN+{signum - signal.SIGRTMIN}"


class StopSignal(SystemExit):
    """A stop signal arrived while an arm was held; exits with the signal's code 128 + N."""

    def __init__(self, signum: int) -> None:
        super().__init__(128 + signum)
        self.signum = signum

    def __str__(self) -> str:
        return f"stopped by {signal_name(self.signum)}"


class Holder(Protocol):
    def request_stop(self, signum: int) -> None: ...


@dataclass
class _State:
    holders: weakref.WeakSet[Any] = field(default_factory=weakref.WeakSet)
    previous: dict[int, Any] = field(default_factory=dict)  # signal → the handler ours replaced
    terminating: int | None = None  # the signal that is ending the process


_state = _State()


def _in_main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


def install() -> bool:
    """Install the handler for the stop signals (idempotent); False outside the main thread."""
    if not _in_main_thread():
        return False
    for sig in STOP_SIGNALS:
        if sig in _state.previous:
            continue
        current = signal.getsignal(sig)
        if current is signal.SIG_IGN:
            continue
        if sig not in REQUEST_SIGNALS and current is not signal.SIG_DFL:
            continue  # the application's handler (or a C library's): it says what it means
        try:
            signal.signal(sig, _handle)
        except ValueError:  # not the main interpreter
            return False
        _state.previous[sig] = current
    return True


def restore() -> None:
    """Give the signals back to the handlers ours replaced (main thread only).

    Not while a stop signal ends the process: the stop signals stay ignored to its end (a second
    one would kill it with its own code, or dump a core, instead of exiting with the first one's).
    """
    if not _in_main_thread() or _state.terminating is not None:
        return
    for sig, previous in list(_state.previous.items()):
        if signal.getsignal(sig) is _handle:
            signal.signal(sig, previous if previous is not None else signal.SIG_DFL)
        del _state.previous[sig]


def hold(holder: Holder) -> None:
    """`holder.request_stop(signum)` is called on every stop signal until `release(holder)`."""
    _state.holders.add(holder)
    install()


def release(holder: Holder) -> None:
    _state.holders.discard(holder)
    if not _state.holders:
        restore()


def terminating() -> int | None:
    """The signal that is ending the process (moves are refused), or None."""
    return _state.terminating


def _handle(signum: int, frame: Any) -> None:
    for holder in list(_state.holders):
        holder.request_stop(signum)
    if _state.terminating is not None:
        return  # on the way out already, with the first signal's code: let the clean-up finish
    previous = _state.previous.get(signum, signal.SIG_DFL)
    if callable(previous):
        previous(signum, frame)
        return
    if previous is signal.SIG_IGN:
        return
    if signum == signal.SIGINT:
        raise KeyboardInterrupt
    _state.terminating = signum
    _ignore_the_rest()
    raise StopSignal(signum)


def _ignore_the_rest() -> None:
    """The process ends with this signal's code: the later ones are ignored, to the very end.

    Python gives its own handlers back to the default disposition late in its shutdown, so a
    handler that merely returns would still let a second signal kill the process there (with that
    signal's code, or a core file for SIGQUIT); an ignored signal stays ignored.
    """
    for sig in _state.previous:
        if signal.getsignal(sig) is _handle:
            signal.signal(sig, signal.SIG_IGN)


@contextlib.contextmanager
def signals_deferred() -> Iterator[None]:
    """Let a second stop signal wait until the torque is off instead of interrupting the torque-off.

    Afterwards each deferred signal goes to the handler that was in place (ours, an application's,
    or the default disposition, which ends the process: the torque is off by then).
    """
    if not _in_main_thread():
        yield
        return
    received: list[int] = []
    saved: dict[int, Any] = {}
    try:
        for sig in STOP_SIGNALS:
            current = signal.getsignal(sig)
            if current is signal.SIG_IGN or current is None:
                continue
            saved[sig] = signal.signal(sig, lambda s, f: received.append(s))
    except ValueError:  # not the main interpreter
        pass
    try:
        yield
    finally:
        for number, previous in saved.items():
            signal.signal(number, previous)
        for number in dict.fromkeys(received):
            previous = saved[number]
            if callable(previous):
                previous(number, None)
            elif previous == signal.SIG_DFL:
                signal.raise_signal(number)
