"""Which way a move carries the object: towards or away from the arm base, or sideways.

Why: a rotary arm sweeps its tool sideways, so random pushes (the training data) move objects
sideways, while most hard tasks ask for a pull towards the base or a push away from it, which
only a particular hook or bend and move can do. The split of a displacement into its radial and
sideways parts, relative to the base, is what tells the two regimes apart; counted over a
dataset's kept moves it says how much of the hard regime a model was shown (docs/model.md).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from toolstudio.config import RigConfig

MIN_RADIAL = 0.04  # [m] radial travel that makes a move "radial" (the hard tasks: 5–11 cm)


@dataclass(frozen=True)
class Displacement:
    radial: float  # [m] along the line from the base through the start: + away, − towards it
    sideways: float  # [m] perpendicular to it, unsigned

    @property
    def regime(self) -> str:
        """ "pull" / "push out" when the radial part is ≥ MIN_RADIAL and the larger one, "sideways"
        when the object moved ≥ MIN_RADIAL otherwise, "small" below that."""
        if abs(self.radial) >= MIN_RADIAL and abs(self.radial) > self.sideways:
            return "pull" if self.radial < 0 else "push out"
        return "sideways" if np.hypot(self.radial, self.sideways) >= MIN_RADIAL else "small"


def displacement(rig: RigConfig, start: ArrayLike, end: ArrayLike) -> Displacement:
    """The object's travel from `start` to `end` (table xy [m]) split relative to the arm base."""
    p0 = np.asarray(start, dtype=np.float64)[:2]
    d = np.asarray(end, dtype=np.float64)[:2] - p0
    r = p0 - np.asarray(rig.arm.base, dtype=np.float64)
    n = float(np.linalg.norm(r))
    if n < 1e-9:  # an object on the base itself: every direction is radial
        return Displacement(float(np.linalg.norm(d)), 0.0)
    r /= n
    return Displacement(float(d @ r), float(abs(d[0] * r[1] - d[1] * r[0])))


def regime_counts(moves: Iterable[Displacement]) -> dict[str, int]:
    counts = dict.fromkeys(("small", "sideways", "pull", "push out"), 0)
    for m in moves:
        counts[m.regime] += 1
    return counts
