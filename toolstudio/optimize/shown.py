"""Which candidates of a batch a person is shown: the best few distinct wires, best first.

The studio's candidate view and the Rerun recording's top-k view show the same candidates, by
this one rule, so what a person compares in the studio is what the recording replays.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from toolstudio.imaging import distance_to_white

TOP_K = 8  # candidates shown per iteration, in the studio and in the recording
# Two tool images whose mean chamfer distance is at most this are one wire, shown once. Why a
# chamfer and not IoU: the wire is one pixel wide (3 mm on 4.7 mm pixels), so the same wire moved
# by one pixel has an IoU near 0 and an IoU rule shows it again. Why 1.5 px (7 mm): the near
# copies a converging batch holds lie 0.1-0.6 px apart (the top 8 of a 12-iteration
# `push-lateral` run), while a wire bent a few degrees otherwise, which the eye tells apart in a
# 64-pixel tile, lies 1.1 px and more away.
SAME_WIRE_PX = 1.5
# The pick looks at the best SCANNED_PER_SHOWN·k candidates only: further down the batch a wire is
# no longer one of its best, and each look may cost a distance transform (0.1-0.2 ms on a busy
# 2-core machine), so a converged batch of B = 1000 near copies costs ~10 ms, not 200.
SCANNED_PER_SHOWN = 8


def loss_order(losses: ArrayLike) -> NDArray[np.intp]:
    """Batch indices, lowest L first; NaN and inf last; ties in batch order (so the best
    candidate is the one the optimiser reports as best)."""
    values = np.asarray(losses, dtype=np.float64).reshape(-1)
    return np.argsort(np.where(np.isfinite(values), values, np.inf), kind="stable")


def distinct_best(
    tools: ArrayLike, losses: ArrayLike, k: int = TOP_K, same_px: float = SAME_WIRE_PX
) -> NDArray[np.intp]:
    """Batch indices of up to `k` candidates to show, the best always first.

    Greedy by L: a candidate within `same_px` (mean chamfer) of one already picked is skipped,
    since eight near copies of the converged wire say less than the few other wires the batch
    still holds. When fewer than `k` are that distinct, the best skipped ones fill up after
    them (so the first tiles are always the distinct wires, and the view stays full); an
    exact copy of a picked image never does (it shows nothing new), so a batch of one wire
    shows it once. Only the best `SCANNED_PER_SHOWN`·k are looked at.
    """
    apart = _Distances(np.asarray(tools))
    order = loss_order(losses)[: SCANNED_PER_SHOWN * k]
    picked: list[int] = []
    skipped = _pick(order.tolist(), picked, k, lambda i, j: apart.mean_chamfer(i, j) > same_px)
    _pick(skipped, picked, k, lambda i, j: apart.mean_chamfer(i, j) > 0.0)
    return np.array(picked, dtype=np.intp)


def _pick(
    pool: list[int], picked: list[int], k: int, differs: Callable[[int, int], bool]
) -> list[int]:
    """Appends to `picked`, in `pool`'s order until it holds `k`, each candidate that `differs`
    from every one picked; returns those it passed over."""
    passed: list[int] = []
    for i in pool:
        if len(picked) >= k:
            break
        if all(differs(i, j) for j in picked):
            picked.append(i)
        else:
            passed.append(i)
    return passed


class _Distances:
    """Mean chamfer distances between a batch's tool images, each image's distance transform
    computed once and only when asked for: the greedy pick looks at a few candidates of a
    varied batch, and at most the `SCANNED_PER_SHOWN`·k best when it is one wire."""

    def __init__(self, tools: NDArray) -> None:
        self.shape = tools.shape[-2:]
        self.images = tools.reshape(-1, self.shape[0] * self.shape[1]) > 0
        self.keys = [im.tobytes() for im in self.images]
        self.whites: dict[bytes, NDArray[np.intp]] = {}
        self.dts: dict[bytes, NDArray[np.float32]] = {}

    def mean_chamfer(self, i: int, j: int) -> float:
        """`imaging.chamfer` per white pixel: how far a pixel of one wire lies from the other
        wire on average, in px (a length a person can judge, whatever the wires' lengths);
        two empty images are 0 apart, an empty one lies the image diagonal from any wire."""
        a, b = self.keys[i], self.keys[j]
        if a == b:
            return 0.0
        wa, wb = self._whites(i), self._whites(j)
        n = len(wa) + len(wb)
        far = self._dt(j)[wa].sum(dtype=np.float64) + self._dt(i)[wb].sum(dtype=np.float64)
        return float(far / n)

    def _whites(self, i: int) -> NDArray[np.intp]:
        key = self.keys[i]
        if key not in self.whites:
            self.whites[key] = np.flatnonzero(self.images[i])
        return self.whites[key]

    def _dt(self, i: int) -> NDArray[np.float32]:
        key = self.keys[i]
        if key not in self.dts:
            self.dts[key] = distance_to_white(self.images[i].reshape(self.shape)).ravel()
        return self.dts[key]
