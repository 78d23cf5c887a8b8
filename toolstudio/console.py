"""What a long command prints on a terminal: its lines above a progress bar, warnings as one line.

One object prints both the lines and the bar, so a line never tears the bar, and a run without
a terminal (a log file, CI, --quiet) prints exactly its lines and no bar.
"""

from __future__ import annotations

import contextlib
import sys
import threading
import warnings
from collections.abc import Callable, Iterator
from typing import Any


@contextlib.contextmanager
def one_line_warnings(command: str) -> Iterator[None]:
    """Warnings raised inside as one `toolstudio CMD: warning: ...` line each, not file:line."""

    def show(message, category, filename, lineno, file=None, line=None) -> None:
        print(f"toolstudio {command}: warning: {message}", file=sys.stderr)

    with warnings.catch_warnings():
        warnings.simplefilter("always", UserWarning)
        warnings.showwarning = show
        yield


class Progress:
    """Where a long run is, and the lines it prints: above a tqdm bar on a terminal, else plain.

    One object for both, so a line never tears the bar and a run without a terminal (a log
    file, CI, --quiet) prints exactly its lines and no bar.
    """

    def __init__(self, bar: Any = None) -> None:
        self._bar = bar

    def at(self, done: int, total: int | None = None, note: str = "") -> None:
        """`done` of `total` steps (the total may grow: a closed loop adds rounds), and a note."""
        if self._bar is None:
            return
        if total is not None:
            self._bar.total = total
        self._bar.n = done
        if note:
            self._bar.set_postfix_str(note, refresh=False)
        self._bar.refresh()

    def finish(self) -> None:
        """All steps done: a run that ended early on success (a closed loop's first round)."""
        if self._bar is not None and self._bar.total is not None:
            self.at(self._bar.total)

    def step(self) -> None:
        if self._bar is not None:
            self.at(self._bar.n + 1)

    def say(self, line: str, *, err: bool = False) -> None:
        file = sys.stderr if err else sys.stdout
        if self._bar is None:
            print(line, file=file, flush=True)
        else:
            self._bar.write(line, file=file)


@contextlib.contextmanager
def progress(desc: str, unit: str, *, quiet: bool = False) -> Iterator[Progress]:
    """A `Progress` whose bar (on stderr, only on a terminal and without --quiet) shows the
    steps done and the time since the start, refreshed every second, so a long silent step
    still shows the run is alive."""
    if quiet or not sys.stderr.isatty():
        yield Progress()
        return
    from tqdm import tqdm

    bar = tqdm(desc=desc, unit=unit, file=sys.stderr, dynamic_ncols=True)
    stop = threading.Event()

    def tick() -> None:
        while not stop.wait(1.0):
            bar.refresh()

    ticker = threading.Thread(target=tick, name=f"{desc}-progress", daemon=True)
    ticker.start()
    try:
        yield Progress(bar)
    finally:
        stop.set()
        ticker.join()
        bar.close()


@contextlib.contextmanager
def progress_log(desc: str, unit: str, *, quiet: bool = False) -> Iterator[Callable[[str], None]]:
    """A `log(line)` for long runs: each line is printed and counts as one step of the bar."""
    with progress(desc, unit, quiet=quiet) as bar:

        def log(line: str) -> None:
            bar.say(line)
            bar.step()

        yield log
