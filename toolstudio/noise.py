"""Algorithm 1 AddNoiseToTool, vectorised over a batch of tool images.

As written in the paper, every test reads the *original* t (CountAdjacentWhite(t, p),
IsBlack(t, p), IsWhite(t, p)) while writes go to t', and pixels are drawn at random *with
replacement*, each successful draw counting once. So the result is: C_add draws (with
replacement) among black pixels with a white 4-neighbour in t turned white, and C_del draws
among white pixels of t turned black. (The paper's listing never initialises c_del; it is 0.)
Drawing directly among the qualifying pixels gives the same distribution as rejection sampling
without the loop, and terminates on an empty tool, where the paper's loop would not.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from toolstudio import paper


def count_adjacent_white(t: NDArray) -> NDArray[np.int8]:
    """CountAdjacentWhite for every pixel: white pixels among the 4 neighbours (borders are black)."""
    w = (np.asarray(t) > 0).astype(np.int8)
    pad = np.pad(w, [(0, 0)] * (w.ndim - 2) + [(1, 1), (1, 1)])
    return (
        pad[..., :-2, 1:-1] + pad[..., 2:, 1:-1] + pad[..., 1:-1, :-2] + pad[..., 1:-1, 2:]
    ).astype(np.int8)


def _draw_among(mask: NDArray[np.bool_], k: int, rng: np.random.Generator) -> NDArray[np.bool_]:
    """For each image of a (B, N) mask, k draws with replacement among its True entries."""
    b, _n = mask.shape
    out = np.zeros_like(mask)
    counts = mask.sum(axis=1)
    if k <= 0:
        return out
    order = np.argsort(~mask, axis=1, kind="stable")  # qualifying pixels first, per row
    picks = np.floor(rng.random((b, k)) * np.maximum(counts, 1)[:, None]).astype(np.int64)
    flat = np.take_along_axis(order, picks, axis=1)
    rows = np.repeat(np.arange(b), k)
    valid = np.repeat(counts > 0, k)
    out[rows[valid], flat.reshape(-1)[valid]] = True
    return out


def add_noise_to_tool(
    t: NDArray,
    rng: np.random.Generator,
    c_add: int = paper.C_add_noise,
    c_del: int = paper.C_del_noise,
) -> NDArray[np.uint8]:
    """Algorithm 1 on one (H, W) tool image or a batch (B, H, W); returns t' as uint8 0/1."""
    t = np.asarray(t)
    single = t.ndim == 2
    batch = (t[None] if single else t) > 0
    b, h, w = batch.shape
    addable = (~batch) & (count_adjacent_white(batch) > 0)
    add = _draw_among(addable.reshape(b, -1), c_add, rng).reshape(b, h, w)
    delete = _draw_among(batch.reshape(b, -1), c_del, rng).reshape(b, h, w)
    out = ((batch | add) & ~delete).astype(np.uint8)
    return out[0] if single else out
