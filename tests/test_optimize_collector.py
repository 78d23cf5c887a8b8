"""The toolstudio variant's generations run with the process's objects frozen out of the cyclic
collector's passes (`hotpath.collector_paused`): a speed setting of the whole process, so it
must be undone however the run ends, and must not change an answer."""

from __future__ import annotations

import gc

import numpy as np
import pytest
from toolnet_fixtures import ONE

from toolstudio.layout import Layout
from toolstudio.optimize.hotpath import collector_paused
from toolstudio.optimize.optimizer import OptimizeConfig, Problem, optimize

CFG = OptimizeConfig(mode="both", batch=6, iters=3, starts=2, verify=0, rounds=1, seed=5)


def test_the_generations_run_frozen_and_the_collector_is_whole_again_after(
    untrained_toolnet,
) -> None:
    frozen_during: list[int] = []

    def watch(state) -> bool:
        frozen_during.append(gc.get_freeze_count())
        return False

    assert gc.get_freeze_count() == 0
    optimize(untrained_toolnet(), Problem.from_layout(Layout.from_dict(ONE)), CFG, callback=watch)
    assert len(frozen_during) == CFG.iters + 1 and min(frozen_during) > 0
    assert gc.get_freeze_count() == 0


def test_a_run_that_fails_mid_generation_leaves_the_collector_whole(untrained_toolnet) -> None:
    def fail(state) -> bool:
        raise RuntimeError("the watcher broke")

    with pytest.raises(RuntimeError, match="the watcher broke"):
        optimize(
            untrained_toolnet(), Problem.from_layout(Layout.from_dict(ONE)), CFG, callback=fail
        )
    assert gc.get_freeze_count() == 0


def test_the_answer_is_the_same_with_the_collector_as_it_was(
    untrained_toolnet, monkeypatch
) -> None:
    """The collector frees memory and decides nothing: the same bits with the pause as without."""
    from toolstudio.optimize import toolstudio_variant

    model, problem = untrained_toolnet(), Problem.from_layout(Layout.from_dict(ONE))
    paused = optimize(model, problem, CFG)
    monkeypatch.setattr(toolstudio_variant, "collector_paused", _no_pause)
    plain = optimize(model, problem, CFG)
    assert paused.loss == plain.loss
    np.testing.assert_array_equal(paused.tool, plain.tool)
    np.testing.assert_array_equal(paused.u, plain.u)


def _no_pause():
    import contextlib

    return contextlib.nullcontext()


def test_collector_paused_restores_on_exception() -> None:
    with pytest.raises(KeyError), collector_paused():
        assert gc.get_freeze_count() > 0
        raise KeyError("x")
    assert gc.get_freeze_count() == 0


def test_a_freeze_the_host_made_is_left_as_it_was() -> None:
    """`gc.unfreeze` thaws everything frozen: a program that froze its objects itself (before
    forking workers, say) must find them frozen after a search."""
    held = [object() for _ in range(10)]
    gc.freeze()
    try:
        host = gc.get_freeze_count()
        with collector_paused():
            assert gc.get_freeze_count() == host
        assert gc.get_freeze_count() == host
    finally:
        gc.unfreeze()
    del held
