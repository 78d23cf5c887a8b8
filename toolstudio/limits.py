"""The bounds of every user-given count and seed: one source of truth for CLI, studio and script.

A bound is there because a value outside it is a typo, not a plan: `--batch 1000000000` or
`--trials 1000000000` would run for ever, a layout of 10,000 tasks would not finish loading its
first round, `--tools 1000000000` would fill memory, and a negative seed is no numpy seed. Each
face refuses a value outside with the same range in its message (`Bound.problem`), the command
line through `toolstudio.cli.number`, so what one face refuses every face refuses alike.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class Bound:
    """A closed range [low, high] for a whole number (or a float: `whole=False`); None is open."""

    low: float | None
    high: float | None
    why: str = ""  # said with the refusal, so the range does not look arbitrary
    whole: bool = True

    def problem(self, value: float) -> str | None:
        """None if `value` is inside, else the rest of the sentence "NAME must be ..."."""
        ok = math.isfinite(value) and (self.low is None or value >= self.low)
        if ok and (self.high is None or value <= self.high):
            return None
        return f"must be {self.describe()}, got {value}" + (f" ({self.why})" if self.why else "")

    def describe(self) -> str:
        kind = "a whole number" if self.whole else "a finite number"
        if self.low is not None and self.high is not None:
            return f"{kind} in {_num(self.low)}..{_num(self.high)}"
        if self.low is not None:
            return f"{kind} ≥ {_num(self.low)}"
        if self.high is not None:
            return f"{kind} ≤ {_num(self.high)}"
        return kind


def _num(value: float) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)


SEED = Bound(0, 2**32 - 1, "numpy and torch seeds are unsigned 32-bit")
BATCH = Bound(1, 4096, "beyond this one iteration takes minutes on a CPU")
ITERATIONS = Bound(
    0, 1_000_000, "0: the first candidates as they are; Ctrl-C keeps the best so far"
)
ROUNDS = Bound(1, 10, "1: no closed loop")
VERIFY = Bound(0, BATCH.high, "candidates checked in the simulator; 0 trusts the model alone")
TRIALS = Bound(1, 1000, "executions per task; a rate needs no more")
CONFIRM = Bound(10, 1000, "fewer cannot tell 60 % from 95 %")
TOOLS = Bound(1, 100_000, "random tools of a collection; the paper's is 48")
TASKS = Bound(1, 64, "tasks of one layout share one tool; each adds a trajectory to optimize")
