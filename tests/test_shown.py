"""The candidates a person is shown (`optimize.shown.distinct_best`): the best distinct wires.

On hand-drawn one-pixel wires (one moved by a pixel, which the old IoU rule showed again) and
on a real batch of the optimiser with the shipped Tool-Net; distances are checked with
`imaging.chamfer`, the measurement the rule's docstring names.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from wire_images import BENT, MOVED, OTHER, THIRD, mean_chamfer

from toolstudio.checkpoint import load_model
from toolstudio.config import DEFAULT_RIG
from toolstudio.layout import Layout
from toolstudio.optimize.optimizer import OptimizeConfig, Problem, optimize
from toolstudio.optimize.shown import SAME_WIRE_PX, distinct_best, loss_order

LAYOUTS = Path(__file__).resolve().parents[1] / "layouts"


def test_a_wire_moved_by_a_pixel_is_the_same_wire():
    assert mean_chamfer(BENT, MOVED) <= SAME_WIRE_PX < mean_chamfer(BENT, OTHER)
    iou = np.count_nonzero(BENT & MOVED) / np.count_nonzero(BENT | MOVED)
    assert iou == 0.0  # why not IoU: a thin wire moved by a pixel no longer overlaps itself


def test_near_copies_are_skipped_and_the_best_stays_first():
    tools = np.stack([OTHER, MOVED, BENT, THIRD, BENT])
    losses = np.array([0.3, 0.2, 0.1, 0.4, 0.1])  # BENT best (twice: the first one counts)
    assert distinct_best(tools, losses, k=3).tolist() == [2, 0, 3]  # MOVED and the copy skipped


def test_near_copies_fill_up_when_too_few_are_distinct_but_exact_copies_never():
    tools = np.stack([BENT, BENT, MOVED, OTHER, OTHER])
    losses = np.array([0.1, 0.15, 0.2, 0.3, np.nan])  # NaN: last
    assert distinct_best(tools, losses, k=3).tolist() == [0, 3, 2]  # MOVED fills up, after
    assert distinct_best(tools, losses, k=8).tolist() == [0, 3, 2]  # no copy is shown twice
    assert distinct_best(tools, losses, k=1).tolist() == [0]
    np.testing.assert_array_equal(loss_order(losses), [0, 1, 2, 3, 4])


def test_on_a_real_batch_the_pick_is_the_greedy_distinct_best():
    """A short run converges on near copies: the plain top 4 holds some, the pick none (the
    batch holds 4 distinct wires); every candidate it passes over above the last one picked
    is a near copy of a picked one."""
    layout = Layout.load(LAYOUTS / "push-lateral.toml")
    model = load_model(None, rig=DEFAULT_RIG)[0]
    last = []
    cfg = OptimizeConfig(mode="both", batch=12, iters=3, seed=0, verify=0, threads=1)
    optimize(model, Problem.from_layout(layout), cfg, callback=lambda s: last.append(s) and None)
    tools, losses = np.array(last[-1].tools), np.array(last[-1].losses)
    order = loss_order(losses).tolist()
    near = lambda i, j: mean_chamfer(tools[i], tools[j]) <= SAME_WIRE_PX  # noqa: E731
    assert any(near(i, j) for n, i in enumerate(order[:4]) for j in order[n + 1 : 4])

    shown = distinct_best(tools, losses, k=4).tolist()
    assert len(shown) == 4 and shown[0] == order[0]
    assert not any(near(i, j) for n, i in enumerate(shown) for j in shown[n + 1 :])
    passed = [i for i in order[: order.index(shown[-1])] if i not in shown]
    assert passed and all(any(near(i, j) for j in shown) for i in passed)
