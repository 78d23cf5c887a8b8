"""The radial / sideways split of an object's travel that tells hard moves from random pushes."""

from __future__ import annotations

import numpy as np
import pytest

from toolstudio.config import DEFAULT_RIG
from toolstudio.evaluate.regime import MIN_RADIAL, displacement, regime_counts


@pytest.mark.parametrize(
    ("start", "end", "regime"),
    [
        ((0.0, 0.40), (0.0, 0.33), "pull"),  # straight towards the base
        ((0.20, 0.20), (0.25, 0.25), "push out"),  # along the diagonal, away from it
        ((0.0, 0.40), (0.07, 0.40), "sideways"),  # across the radius
        ((0.0, 0.40), (0.01, 0.39), "small"),
        ((-0.15, 0.30), (-0.15 + 0.03, 0.30 - 0.06), "pull"),  # radial part 0.067 > sideways
    ],
)
def test_a_moves_regime_follows_its_travel_relative_to_the_base(start, end, regime) -> None:
    assert displacement(DEFAULT_RIG, start, end).regime == regime


def test_the_split_keeps_the_travels_length_and_the_sign_of_its_radial_part() -> None:
    rng = np.random.default_rng(0)
    for _ in range(50):
        p0 = rng.uniform([-0.25, 0.05], [0.25, 0.5])
        p1 = p0 + rng.normal(0, 0.05, 2)
        d = displacement(DEFAULT_RIG, p0, p1)
        assert np.hypot(d.radial, d.sideways) == pytest.approx(np.linalg.norm(p1 - p0))
        assert np.sign(d.radial) == np.sign((p1 - p0) @ p0)


def test_counts_name_every_regime_once_per_move() -> None:
    moves = [
        displacement(DEFAULT_RIG, (0.0, 0.4), (0.0, 0.4 - 2 * MIN_RADIAL)),
        displacement(DEFAULT_RIG, (0.0, 0.4), (2 * MIN_RADIAL, 0.4)),
        displacement(DEFAULT_RIG, (0.0, 0.4), (2 * MIN_RADIAL, 0.4)),
    ]
    assert regime_counts(moves) == {"small": 0, "sideways": 2, "pull": 1, "push out": 0}
