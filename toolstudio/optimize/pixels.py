"""Algorithm 2 of the paper (CalcScore + OptimizeTool), vectorised over a batch of tool images.

Semantics, read line by line from the paper's listing (and pinned by `tests/test_optimize_pixels.py`):

- CalcScore(t, g, p), with c_adj = white 4-neighbours of p in t (outside the image is black):
  * black p, g(p) < 0 and c_adj > 0  →  g(p)                (a pixel the tool can grow into)
  * white p, g(p) > 0                →  g(p) + C_scale·c_adj (a pixel the tool should lose)
  * anything else                    →  C_grad·g(p)
- OptimizeTool sorts the scores ascending over *all* pixels; the first C_add^optimize are set white
  and the last C_del^optimize are set black, whatever colour they had (a white pixel at the front
  stays white, a black one at the back stays black).

Consequences the paper's text states or implies: with equal gradients, a black pixel touching the
tool ranks ahead of an isolated one (g < C_grad·g for g < 0), and among white pixels with equal
positive gradients the one with more white neighbours is removed first (larger C_scale·c_adj).
An isolated black pixel with a strongly negative gradient can still reach the front
(C_grad·g), so floating pixels do appear — the fragmentation the paper reports and the toolstudio
variant avoids. Ties are broken arbitrarily, as NumPy's (unstable) argsort would; the selection
uses `torch.topk`, which picks the same sets as a full argsort up to ties at a cut, at a fraction
of the cost.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from toolstudio import paper
from toolstudio.optimize import kernels
from toolstudio.optimize.rows import default_workers, for_rows

ROWS = 64  # candidates per pass: a pass's temporaries (a few images each) stay in cache


def count_adjacent_white(t: torch.Tensor) -> torch.Tensor:
    """CountAdjacentWhite for every pixel of (B, H, W) or (B, 1, H, W) tools (borders are black).

    The same 4-neighbourhood as `toolstudio.noise.count_adjacent_white`, on the optimiser's
    device, as float32.
    """
    return _adjacent(t > 0.5).to(torch.float32)


def _adjacent(white: torch.Tensor) -> torch.Tensor:
    """White 4-neighbours as uint8: four shifted sums of the zero-padded mask (exact integers).

    Not a convolution: oneDNN takes 10× longer on a 1-channel 3×3 kernel than these additions.
    """
    p = F.pad(white.to(torch.uint8), (1, 1, 1, 1))
    c = p[..., :-2, 1:-1] + p[..., 2:, 1:-1]
    c += p[..., 1:-1, :-2]
    c += p[..., 1:-1, 2:]
    return c


def calc_score(
    t: torch.Tensor,
    g: torch.Tensor,
    c_scale: float = paper.C_scale,
    c_grad: float = paper.C_grad,
) -> torch.Tensor:
    """CalcScore for every pixel at once; t binary (white > 0.5), g = dL/dt, same shape."""
    white = t > 0.5
    adj = _adjacent(white)
    grow = (g < 0).logical_and_(adj.bool()).logical_and_(~white)  # black, touching, g < 0
    shrink = (g > 0).logical_and_(white)
    score = torch.where(shrink, g + c_scale * adj.to(torch.float32), c_grad * g)
    return torch.where(grow, g, score)


def optimize_tool(
    t: torch.Tensor,
    g: torch.Tensor,
    c_add: int = paper.C_add_optimize,
    c_del: int = paper.C_del_optimize,
    c_scale: float = paper.C_scale,
    c_grad: float = paper.C_grad,
    workers: int | None = None,
    out: torch.Tensor | None = None,
) -> torch.Tensor:
    """OptimizeTool for a batch: t (B, H, W) or (B, 1, H, W) binary, g its gradient → new t'.

    Returns a new tensor (same shape and dtype as t), or `out` (contiguous, t's shape and dtype:
    the optimiser's rows of its next tools, no copy) filled in; `t` itself is not modified. Candidates go
    through in chunks of `ROWS`, on `workers` threads (None: the optimiser's thread budget).
    """
    shape = t.shape
    b = shape[0]
    flat = (b, math.prod(shape[1:]))
    result: torch.Tensor | None = out
    if out is None:
        out = torch.empty(flat, dtype=t.dtype, device=t.device)
    elif out.shape != shape or out.dtype != t.dtype or not out.is_contiguous():
        raise ValueError(f"out must be a contiguous {tuple(shape)} {t.dtype} tensor")
    out = out.view(flat)
    image = shape[1:]
    t_rows, g_rows = t.reshape(b, out.shape[1]), g.reshape(b, out.shape[1])

    def rows(sl: slice) -> None:
        n = sl.stop - sl.start
        tt = t_rows[sl].view(n, *image)
        if len(image) == 2 and kernels.optimize_tool(
            tt, g_rows[sl].view(n, *image), out[sl].view(n, *image), c_add, c_del, c_scale, c_grad
        ):
            return  # the same selection in one pass (kernels.py), ties to the first pixel
        score = calc_score(tt, g_rows[sl].view(n, *image), c_scale, c_grad).reshape(n, -1)
        part = out[sl]
        torch.gt(tt.reshape(n, -1), 0.5, out=part)  # the binary t (written as t.dtype)
        if c_add > 0:
            front = torch.topk(score, c_add, dim=1, largest=False).indices
            part.scatter_(1, front, 1.0)
        if c_del > 0:
            back = torch.topk(score, c_del, dim=1, largest=True).indices
            part.scatter_(1, back, 0.0)

    for_rows(rows, b, ROWS, default_workers(t.device) if workers is None else workers)
    return out.view(shape) if result is None else result
