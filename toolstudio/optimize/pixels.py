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

import torch
import torch.nn.functional as F

from toolstudio import paper

_CROSS = torch.tensor([[0.0, 1.0, 0.0], [1.0, 0.0, 1.0], [0.0, 1.0, 0.0]]).view(1, 1, 3, 3)


def count_adjacent_white(t: torch.Tensor) -> torch.Tensor:
    """CountAdjacentWhite for every pixel of (B, H, W) or (B, 1, H, W) tools (borders are black).

    The same 4-neighbourhood as `toolstudio.noise.count_adjacent_white`, as a convolution so it
    stays on the optimiser's device and dtype.
    """
    x = (t > 0.5).to(torch.float32)
    if x.dim() == 3:
        x = x.unsqueeze(1)
    out = F.conv2d(x, _CROSS.to(x.device), padding=1)
    return out.view(t.shape)


def calc_score(
    t: torch.Tensor,
    g: torch.Tensor,
    c_scale: float = paper.C_scale,
    c_grad: float = paper.C_grad,
) -> torch.Tensor:
    """CalcScore for every pixel at once; t binary (white > 0.5), g = dL/dt, same shape."""
    white = t > 0.5
    c_adj = count_adjacent_white(t)
    grow = (~white) & (g < 0) & (c_adj > 0)
    shrink = white & (g > 0)
    return torch.where(grow, g, torch.where(shrink, g + c_scale * c_adj, c_grad * g))


def optimize_tool(
    t: torch.Tensor,
    g: torch.Tensor,
    c_add: int = paper.C_add_optimize,
    c_del: int = paper.C_del_optimize,
    c_scale: float = paper.C_scale,
    c_grad: float = paper.C_grad,
) -> torch.Tensor:
    """OptimizeTool for a batch: t (B, H, W) or (B, 1, H, W) binary, g its gradient → new t'.

    Returns a new tensor (same shape and dtype as t); `t` itself is not modified.
    """
    shape = t.shape
    b = shape[0]
    score = calc_score(t, g, c_scale, c_grad).reshape(b, -1)
    out = (t > 0.5).to(t.dtype).reshape(b, -1).clone()
    if c_add > 0:
        front = torch.topk(score, c_add, dim=1, largest=False).indices
        out.scatter_(1, front, 1.0)
    if c_del > 0:
        back = torch.topk(score, c_del, dim=1, largest=True).indices
        out.scatter_(1, back, 0.0)
    return out.view(shape)
