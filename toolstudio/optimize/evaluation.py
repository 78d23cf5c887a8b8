"""One evaluation of a batch of candidates through the frozen Tool-Net: f, L and dL/d(t, u).

Each chunk of candidates runs forward, loss and backward while its activations are still in
cache, which the autograd path over the whole batch cannot do; candidates never interact (eval
mode), so chunks and worker threads change nothing but speed (`tests/test_optimize_frozen.py`).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass
from typing import cast

import torch

from toolstudio.optimize import compiled, frozen, kernels
from toolstudio.optimize.frozen import FrozenToolNet
from toolstudio.optimize.rows import default_workers, for_rows


@dataclass
class Evaluation:
    """L per candidate and task, the predictions, and dL/dt, dL/du of Σ L (None if not asked).

    `new_t`: the tools after `tool_update` (Algorithm 2), when one was given; grad_t is then
    consumed chunk by chunk and not kept.
    """

    task_losses: torch.Tensor  # (B, T)
    predictions: torch.Tensor  # (B, T, H, W)
    grad_t: torch.Tensor | None  # (B, H, W)
    grad_u: torch.Tensor | None  # (B, T, 2n)
    new_t: torch.Tensor | None = None  # (B, H, W)


ToolUpdate = Callable[..., torch.Tensor]  # (t_rows, grad_t_rows, out=rows to fill) → new rows


@dataclass(frozen=True)
class LostObject:
    """A term weight · (1 − Σpred / mass)₊² per candidate and task (`Objective.lost_object`)
    added to the L whose gradients `evaluate` computes; Evaluation.task_losses stay the MSE."""

    weight: float
    mass: torch.Tensor  # (T,) each blurred target's mass, clamped above 0


@dataclass
class _Batch:
    """What every chunk of one `evaluate` reads (the inputs) and fills in (the outputs)."""

    net: FrozenToolNet
    z_s: torch.Tensor
    target: torch.Tensor
    u: torch.Tensor
    t: torch.Tensor | None
    z_t: torch.Tensor | None
    grad_t: bool
    grad_u: bool
    tool_update: ToolUpdate | None
    lost: LostObject | None
    step: int
    use_compiled: bool
    losses: torch.Tensor
    preds: torch.Tensor
    g_t: torch.Tensor | None
    new_t: torch.Tensor | None
    g_u: torch.Tensor | None

    @property
    def backward(self) -> bool:
        return self.grad_t or self.grad_u


def evaluate(
    net: FrozenToolNet,
    z_s: torch.Tensor,
    target: torch.Tensor,
    u: torch.Tensor,
    t: torch.Tensor | None = None,
    z_t: torch.Tensor | None = None,
    grad_t: bool = False,
    grad_u: bool = False,
    tool_update: ToolUpdate | None = None,
    chunk: int | None = None,
    workers: int | None = None,
    lost: LostObject | None = None,
) -> Evaluation:
    """f, L = MSE(f, target) and the input gradients of Σ L for a batch, chunk by chunk.

    z_s (T, latent) the encoded task images, target (T, H, W) the blurred targets, u (B, T, 2n);
    the tools as images t (B, H, W) or, when fixed, as z_t (1 or B, latent).
    `tool_update(t_rows, grad_t_rows)` → new t rows (per candidate, e.g. Algorithm 2) runs on
    each chunk as soon as its gradient is known (needs grad_t). `lost`: the gradients are
    those of Σ (L + its term) (the compiled step does not know the term: eager then).
    """
    b, n_tasks, n_u = u.shape
    hw = target.shape[-2:]
    if grad_t and t is None:
        raise ValueError("grad_t needs the tool images t")
    if tool_update is not None and not grad_t:
        raise ValueError("tool_update needs grad_t")
    dev = u.device
    use_compiled = lost is None and _compiled_wanted(net, dev)
    if use_compiled:
        workers = 1  # Dynamo compiles on the calling thread; its kernels use intra-op threads
    batch = _Batch(
        net,
        z_s,
        target,
        u,
        t,
        z_t,
        grad_t,
        grad_u,
        tool_update,
        lost,
        step=max(1, (chunk or frozen.CHUNK) // n_tasks),
        use_compiled=use_compiled,
        losses=torch.empty(b, n_tasks, device=dev),
        preds=torch.empty(b, n_tasks, *hw, device=dev),
        g_t=torch.empty(b, *hw, device=dev) if grad_t and tool_update is None else None,
        new_t=(
            torch.empty(b, *hw, dtype=t.dtype, device=dev)
            if tool_update and t is not None
            else None
        ),
        g_u=torch.empty(b, n_tasks, n_u, device=dev) if grad_u else None,
    )
    rows = functools.partial(_rows, batch)
    for_rows(rows, b, batch.step, default_workers(dev) if workers is None else workers)
    return Evaluation(batch.losses, batch.preds, batch.g_t, batch.g_u, batch.new_t)


def _rows(batch: _Batch, sl: slice) -> None:
    """One chunk of candidates: compiled when it can be, else forward, loss and backward."""
    n_tasks, n_u = batch.u.shape[1:]
    c = sl.stop - sl.start
    uu = batch.u[sl].reshape(c * n_tasks, n_u).float()
    tt = None if batch.t is None else batch.t[sl].float()
    if batch.use_compiled and _compiled_chunk(batch, sl, uu, tt):
        return
    saved = _forward(batch, sl, uu, tt)
    g_pred = _loss(batch, sl)
    if g_pred is not None:
        _backward(batch, sl, g_pred, saved)


def _loss(batch: _Batch, sl: slice) -> torch.Tensor | None:
    """L of the chunk into `batch.losses`; dΣL/dpred = 2·(pred − target)/(H·W) (an ensemble's
    mean shares it among the members) when the backward is asked, else None. One pass in the
    hand-written kernel where it runs (kernels.py), else PyTorch's."""
    hw = batch.target.shape[-2:]
    scale = 2.0 / (hw[0] * hw[1] * len(batch.net.members))
    pred, losses = batch.preds[sl], batch.losses[sl]
    g = kernels.mse_rows(pred, batch.target, losses, scale, batch.backward)
    if g is None:
        diff = pred - batch.target
        batch.losses[sl] = diff.square().mean(dim=(-2, -1))
        g = diff.mul_(scale)
    if batch.backward and batch.lost is not None:
        _add_lost_object_grad(batch.lost, pred, g, len(batch.net.members))
    return g if batch.backward else None


def _add_lost_object_grad(lost: LostObject, pred: torch.Tensor, g: torch.Tensor, n_m: int) -> None:
    """g += d(weight · (1 − Σpred/mass)₊²)/dpred: one value per (candidate, task), the same at
    every pixel, −weight·2·(1 − Σpred/mass)₊ / mass, written in autograd's order of operations
    (the same floats as its backward of `Objective.lost_object`); shared among an ensemble's
    members like the MSE's."""
    short = (1 - pred.sum(dim=(-2, -1)) / lost.mass).clamp_min(0)  # (c, T)
    d = -(lost.weight * (2 * short)) / lost.mass
    if n_m > 1:
        d = d / n_m
    g.add_(d[..., None, None])


def _compiled_chunk(batch: _Batch, sl: slice, uu: torch.Tensor, tt: torch.Tensor | None) -> bool:
    """The chunk through the compiled step; False when compiling failed (then eager)."""
    n_tasks, n_u = batch.u.shape[1:]
    hw = batch.target.shape[-2:]
    c = sl.stop - sl.start
    tools = tt if tt is not None else _rows_of(cast(torch.Tensor, batch.z_t), sl, c)
    size = min(batch.step, batch.u.shape[0])
    out = _compiled_rows(batch.net, tools, uu, batch.z_s, batch.target, size, tt is not None)
    if out is None:
        return False
    batch.losses[sl], batch.preds[sl] = out[0].view(c, n_tasks), out[1].view(c, n_tasks, *hw)
    if batch.g_u is not None:
        batch.g_u[sl] = out[2].view(c, n_tasks, n_u)
    if batch.grad_t and batch.t is not None:
        _store_grad_t(out[3], sl, batch.t, batch.g_t, batch.new_t, batch.tool_update)
    return True


def _forward(
    batch: _Batch, sl: slice, uu: torch.Tensor, tt: torch.Tensor | None
) -> list[tuple[list | None, list | None]]:
    """Every member's prediction for the chunk into `batch.preds` (an ensemble's mean), with
    the activations each member's backward needs."""
    n_tasks = batch.u.shape[1]
    hw = batch.target.shape[-2:]
    c = sl.stop - sl.start
    n_m = len(batch.net.members)
    pred = None
    saved = []
    z_start = 0
    for m in batch.net.members:
        lat = m.latent
        acts_t: list | None = [] if batch.grad_t else None
        if tt is not None:
            zt = m.encode_t.forward(tt.unsqueeze(1), acts_t)
        else:
            assert batch.z_t is not None
            zt = batch.z_t[:, z_start : z_start + lat]
            zt = zt.expand(c, lat) if zt.shape[0] == 1 else zt[sl]
        zs = batch.z_s[:, z_start : z_start + lat]
        z = torch.cat(
            [
                zs.unsqueeze(0).expand(c, n_tasks, lat).reshape(c * n_tasks, lat),
                zt.unsqueeze(1).expand(c, n_tasks, lat).reshape(c * n_tasks, lat),
                uu,
            ],
            dim=1,
        )
        acts_d: list | None = [] if batch.backward else None
        if n_m == 1:  # straight into the result
            pred = m.decode.forward(z, acts_d, out=batch.preds[sl].view(c * n_tasks, 1, *hw))
        else:  # each member's p is kept for its backward: sum into a copy
            p = m.decode.forward(z, acts_d)
            pred = p.clone() if pred is None else pred.add_(p)
        saved.append((acts_t, acts_d))
        z_start += lat
    assert pred is not None
    if n_m > 1:
        batch.preds[sl] = pred.div_(n_m).view(c, n_tasks, *hw)
    return saved


def _backward(
    batch: _Batch, sl: slice, g: torch.Tensor, saved: list[tuple[list | None, list | None]]
) -> None:
    """dΣL/du and dΣL/dt of the chunk, by hand through every member (`_forward`'s activations)
    from g = dΣL/dpred (`_loss`)."""
    n_tasks, n_u = batch.u.shape[1:]
    hw = batch.target.shape[-2:]
    c = sl.stop - sl.start
    g_pred = g.view(c * n_tasks, 1, *hw)
    gt_sum = None
    gu_sum = None
    for m, (acts_t, acts_d) in zip(batch.net.members, saved, strict=True):
        lat = m.latent
        g_z = m.decode.backward(g_pred, cast(list, acts_d))  # kept: backward was asked
        if batch.grad_u:
            gu = g_z[:, 2 * lat :]
            gu_sum = gu if gu_sum is None else gu_sum + gu
        if batch.grad_t:
            g_zt = g_z[:, lat : 2 * lat].reshape(c, n_tasks, lat).sum(dim=1)
            gt = m.encode_t.backward(g_zt, cast(list, acts_t))
            gt_sum = gt if gt_sum is None else gt_sum.add_(gt)
    if batch.g_u is not None and gu_sum is not None:
        batch.g_u[sl] = gu_sum.view(c, n_tasks, n_u)
    if gt_sum is not None and batch.t is not None:
        _store_grad_t(gt_sum.view(c, *hw), sl, batch.t, batch.g_t, batch.new_t, batch.tool_update)


def _store_grad_t(
    gt_img: torch.Tensor,
    sl: slice,
    t: torch.Tensor,
    g_t: torch.Tensor | None,
    new_t: torch.Tensor | None,
    tool_update: ToolUpdate | None,
) -> None:
    """A chunk's dΣL/dt kept (g_t) or turned into its new tools at once (Algorithm 2)."""
    if g_t is not None:
        g_t[sl] = gt_img
    if new_t is not None and tool_update is not None:
        tool_update(t[sl], gt_img, out=new_t[sl])  # written in place: no copy of the chunk


def _rows_of(z_t: torch.Tensor, sl: slice, c: int) -> torch.Tensor:
    return z_t.expand(c, -1) if z_t.shape[0] == 1 else z_t[sl]


def _compiled_wanted(net: FrozenToolNet, dev: torch.device) -> bool:
    """The compiled step is asked for and can run (else eager, the reason recorded)."""
    if not compiled.wanted():
        compiled.mark("eager")
        return False
    if len(net.members) != 1:
        compiled.mark("eager")  # an ensemble's members run eagerly (not compiled yet)
        return False
    reason = compiled.unavailable(dev)
    if reason is not None:
        compiled.fall_back(reason)
        return False
    return True


def _compiled_rows(
    net: FrozenToolNet,
    tools: torch.Tensor,
    u: torch.Tensor,
    z_s: torch.Tensor,
    target: torch.Tensor,
    size: int,
    with_tools: bool,
) -> tuple[torch.Tensor, ...] | None:
    """One chunk through the compiled step, padded to `size` candidates (one graph); None when
    compiling failed (then eager for the rest of the process)."""
    c, n_tasks = tools.shape[0], target.shape[0]
    if c < size:  # the last chunk: pad with copies of its first row, cut after
        tools = torch.cat([tools, tools[:1].expand(size - c, *tools.shape[1:])])
        u = torch.cat([u, u[:n_tasks].repeat(size - c, 1)])
    zs = z_s.repeat(size, 1)
    member = net.members[0]
    key = (size, n_tasks, with_tools, id(member))
    try:
        step = compiled.compiled_step(key, lambda: compiled.pure_step(member, with_tools))
        out = step(tools.contiguous(), u.contiguous(), zs, target)
    except Exception as e:  # any compile failure means: run eagerly
        compiled.fall_back(f"compile failed: {type(e).__name__}: {str(e)[:160]}")
        return None
    compiled.mark("compiled")
    rows = c * n_tasks
    return (out[0][:rows], out[1][:rows], out[2][:rows], *([out[3][:c]] if with_tools else []))
