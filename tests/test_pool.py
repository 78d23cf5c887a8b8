"""The ordered parallel map behind suite builds: order, every result seen, errors not dropped."""

from __future__ import annotations

import math
import multiprocessing

import pytest

from toolstudio.evaluate.pool import ordered_map


def test_results_come_in_item_order_and_each_is_seen_once_as_it_finishes() -> None:
    seen: list[int] = []
    got = list(
        ordered_map(math.factorial, range(12), workers=2, on_done=lambda i, _r: seen.append(i))
    )
    assert got == [math.factorial(i) for i in range(12)]
    assert sorted(seen) == list(range(12))


def test_a_failing_item_is_raised_in_the_caller_not_dropped() -> None:
    with pytest.raises(ValueError, match="math domain error"):
        list(ordered_map(math.sqrt, [4.0, 9.0, -1.0, 16.0], workers=2))


def test_stopping_early_takes_only_what_was_asked() -> None:
    results = ordered_map(math.factorial, range(10_000), workers=2)
    assert [next(results) for _ in range(3)] == [1, 1, 2]
    results.close()
    assert multiprocessing.active_children() == []  # the workers are stopped, none left
