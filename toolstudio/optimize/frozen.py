"""Tool-Net frozen for the optimisation phase: BatchNorm folded in, input gradients by hand.

The optimiser needs f and dL/d(t, u) for a whole batch at every iteration with the weights
fixed, and on a CPU the generic autograd path spent most of its time on what that does not need:
eval-mode BatchNorm folds into the preceding convolution (the same function up to rounding), a
stride-2 convolution's input gradient is the transposed convolution with the same weights (no
weight gradients, no graph), and the transposed convolutions into few channels run on PyTorch's
im2col kernel, where oneDNN is slow. What each costs: docs/optimizer.md ("What the time goes to").

`FrozenToolNet` looks like the model to `Objective` and stays differentiable through autograd
(one node per encoder or decoder call); an `Ensemble` is frozen member by member. A batch runs
through it chunk by chunk in `optimize.evaluation`.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, cast

import torch
import torch.nn.functional as F
from torch import nn

from toolstudio.optimize import kernels
from toolstudio.optimize.hotpath import allocator_kept
from toolstudio.optimize.rows import checked_slices

if TYPE_CHECKING:
    from toolstudio.model import ToolNet

CHUNK = 128  # rows per pass through a network (cache-sized; measured in benchmarks/optimize.py)
_SLOW_TRANSPOSED_MAX_OUT = 16  # transposed convolutions with ≤ this many output channels: im2col


class Unfreezable(ValueError):
    """The model is not a Tool-Net this module knows how to fold (the caller uses it as is)."""


@dataclass(frozen=True)
class _Layer:
    weight: torch.Tensor  # Conv2d (out, in, 3, 3) or ConvTranspose2d (in, out, 3, 3), BN folded
    bias: torch.Tensor
    transposed: bool


def _fold(conv: nn.Conv2d | nn.ConvTranspose2d, bn: nn.BatchNorm2d | None) -> _Layer:
    transposed = isinstance(conv, nn.ConvTranspose2d)
    expect_pad = (1, 1) if transposed else (0, 0)
    if (
        conv.kernel_size != (3, 3)
        or conv.stride != (2, 2)
        or conv.padding != (1, 1)
        or conv.dilation != (1, 1)
        or conv.groups != 1
        or getattr(conv, "output_padding", (0, 0)) != expect_pad
        or conv.padding_mode != "zeros"
    ):
        raise Unfreezable(f"unexpected convolution {conv}")
    w = conv.weight.detach().float()
    b = (
        conv.bias.detach().float()
        if conv.bias is not None
        else w.new_zeros(w.shape[1 if transposed else 0])
    )
    if bn is not None:
        if bn.running_mean is None or bn.running_var is None:
            raise Unfreezable("BatchNorm without running statistics")
        scale = bn.running_var.detach().float().add(bn.eps).rsqrt()
        if bn.weight is not None:
            scale = scale * bn.weight.detach().float()
        shift = -bn.running_mean.detach().float() * scale
        if bn.bias is not None:
            shift = shift + bn.bias.detach().float()
        shape = (1, -1, 1, 1) if transposed else (-1, 1, 1, 1)
        w = w * scale.view(shape)
        b = b * scale + shift
    return _Layer(w.contiguous(), b.contiguous(), transposed)


def _conv(x: torch.Tensor, w: torch.Tensor, b: torch.Tensor | None) -> torch.Tensor:
    """The 3×3 stride-2 convolution (padding 1) with weight (out, in, 3, 3)."""
    return F.conv2d(x, w, b, 2, 1)


def _deconv(y: torch.Tensor, w: torch.Tensor, b: torch.Tensor | None) -> torch.Tensor:
    """Its transpose (output padding 1): (B, in, h, w) → (B, out, 2h, 2w), weight (in, out, 3, 3)."""
    n, _, h, wd = y.shape
    c_out = w.shape[1]
    if y.device.type != "cpu" or c_out > _SLOW_TRANSPOSED_MAX_OUT:
        return F.conv_transpose2d(y, w, b, 2, 1, 1)
    # The input gradient of the convolution (out→in channels) whose weight is w: exactly this
    # transposed convolution. Only the shape of the convolution's input is read (an untouched
    # empty tensor: a zero-stride one is made contiguous first, a full copy).
    like = y.new_empty((n, c_out, 2 * h, 2 * wd))
    out = torch.ops.aten._slow_conv2d_backward.output_mask(
        y, like, w, (3, 3), (2, 2), (1, 1), (True, False, False)
    )[0]
    if b is not None:
        out.add_(b.view(1, -1, 1, 1))
    return out


def _forward_conv(
    layer: _Layer, x: torch.Tensor, act: int, out: torch.Tensor | None = None
) -> torch.Tensor:
    """The layer and its activation (kernels.RELU / SIGMOID), into `out` when given: the
    hand-written kernel where it takes the shape (kernels.py), else PyTorch's."""
    if layer.transposed:
        fast = kernels.deconv(x, layer.weight, layer.bias, act, out=out)
    else:
        fast = kernels.conv(x, layer.weight, layer.bias, act) if out is None else None
    if fast is not None:
        return fast
    y = (
        _deconv(x, layer.weight, layer.bias)
        if layer.transposed
        else _conv(x, layer.weight, layer.bias)
    )
    if act == kernels.SIGMOID:
        return torch.sigmoid(y, out=out) if out is not None else torch.sigmoid_(y)
    y = torch.relu_(y) if act == kernels.RELU else y
    return out.copy_(y) if out is not None else y


def _input_grad(layer: _Layer, g: torch.Tensor, out: torch.Tensor, gate: int) -> torch.Tensor:
    """dL/d(layer input) from dL/d(layer output after its activation): `out` is that output,
    `gate` the activation (kernels.RELU or kernels.SIGMOID), whose derivative the kernel fuses."""
    grad = kernels.conv if layer.transposed else kernels.deconv
    fast = grad(g, layer.weight, None, gate=gate, m=out)
    if fast is not None:
        return fast
    sigmoid = gate == kernels.SIGMOID
    g = torch.ops.aten.sigmoid_backward(g, out) if sigmoid else _relu_grad(g, out)
    return _conv(g, layer.weight, None) if layer.transposed else _deconv(g, layer.weight, None)


def _forward_stack(
    layers: list[_Layer],
    x: torch.Tensor,
    acts: list[int],
    keep: list | None,
    out: torch.Tensor | None = None,
) -> torch.Tensor:
    """The layers with their activations on x, each output appended to `keep` when given, the
    last written into `out` when given: one kernel call for the whole stack where the kernels
    take it (each layer's input still in cache, kernels.stack), else layer by layer."""
    steps = [
        kernels.Step(la.weight, la.bias, la.transposed, a)
        for la, a in zip(layers, acts, strict=True)
    ]
    outs = kernels.stack(x, steps, keep is not None, out) if x.device.type == "cpu" else None
    if outs is None:
        outs = []
        for i, (layer, act) in enumerate(zip(layers, acts, strict=True)):
            x = _forward_conv(layer, x, act, out if i == len(layers) - 1 else None)
            outs.append(x)
    if keep is not None:
        keep.extend(outs)
    return outs[-1]


def _grad_stack(layers: list[_Layer], g: torch.Tensor, outs: list, acts: list[int]) -> torch.Tensor:
    """dL/d(the stack's input) from dL/d(its output): `outs` the layers' outputs (the gates of
    their activations `acts`), in one kernel call where it takes them, else layer by layer."""
    steps = [
        kernels.Step(la.weight, None, not la.transposed, kernels.NONE, a, o)
        for la, a, o in zip(
            reversed(layers), reversed(acts), reversed(outs[: len(layers)]), strict=True
        )
    ]
    got = kernels.stack(g, steps, keep=False) if g.device.type == "cpu" else None
    if got is not None:
        return got[-1]
    for i in range(len(layers) - 1, -1, -1):
        g = _input_grad(layers[i], g, outs[i], acts[i])
    return g


def _relu_grad(g: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
    return torch.ops.aten.threshold_backward(g, out, 0.0)


def _chunks(n: int) -> Iterator[slice]:
    return checked_slices(n, CHUNK)  # a stop asked by the optimiser lands between chunks


class _FrozenEncoder:
    """conv → (BN) → ReLU ×k, flatten, linear → ReLU."""

    def __init__(self, enc: nn.Module) -> None:
        conv, fc = getattr(enc, "conv", None), getattr(enc, "fc", None)
        if not isinstance(conv, nn.Sequential) or not isinstance(fc, nn.Sequential):
            raise Unfreezable("encoder without conv / fc stacks")
        self.layers = _conv_stack(list(conv), last_sigmoid=False)
        mods = [m for m in fc if not isinstance(m, nn.Flatten)]
        if len(mods) != 2 or not isinstance(mods[0], nn.Linear) or not isinstance(mods[1], nn.ReLU):
            raise Unfreezable("encoder head is not Linear → ReLU")
        if mods[0].bias is None:
            raise Unfreezable("encoder Linear without bias")
        self.fc_w = mods[0].weight.detach().float().contiguous()
        self.fc_b = mods[0].bias.detach().float().contiguous()

    def forward(self, x: torch.Tensor, keep: list | None = None) -> torch.Tensor:
        acts = [kernels.RELU] * len(self.layers)
        x = _forward_stack(self.layers, x, acts, keep)
        z = torch.relu_(torch.addmm(self.fc_b, x.flatten(1), self.fc_w.t()))
        if keep is not None:
            keep.append(z)
        return z

    def backward(self, g: torch.Tensor, acts: list) -> torch.Tensor:
        g = _relu_grad(g, acts[-1]) @ self.fc_w
        g = g.view(acts[-2].shape)
        return _grad_stack(self.layers, g, acts, [kernels.RELU] * len(self.layers))


class _FrozenDecoder:
    """(Linear → ReLU) ×k, view, (deconv → BN → ReLU) ×k', deconv → Sigmoid."""

    def __init__(self, model: nn.Module) -> None:
        fc, deconv = getattr(model, "fc", None), getattr(model, "deconv", None)
        if not isinstance(fc, nn.Sequential) or not isinstance(deconv, nn.Sequential):
            raise Unfreezable("model without fc / deconv stacks")
        mods = list(fc)
        if len(mods) % 2 or not all(
            isinstance(a, nn.Linear) and isinstance(r, nn.ReLU)
            for a, r in zip(mods[::2], mods[1::2], strict=True)
        ):
            raise Unfreezable("head is not (Linear → ReLU)×k")
        linears = [cast(nn.Linear, m) for m in mods[::2]]
        if any(m.bias is None for m in linears):
            raise Unfreezable("head Linear without bias")
        self.fc = [
            (m.weight.detach().float().contiguous(), m.bias.detach().float().contiguous())
            for m in linears
        ]
        self.layers = _conv_stack(list(deconv), last_sigmoid=True)
        self.c0 = self.layers[0].weight.shape[0]
        self.side = math.isqrt(self.fc[-1][0].shape[0] // self.c0)  # the bottleneck's H = W
        if self.c0 * self.side**2 != self.fc[-1][0].shape[0]:
            raise Unfreezable("the head does not end in a square deconvolution input")

    def forward(
        self, z: torch.Tensor, keep: list | None = None, out: torch.Tensor | None = None
    ) -> torch.Tensor:
        """The prediction (B, 1, H, W); written into `out` (same shape) when given."""
        h = z
        for w, b in self.fc:
            h = torch.relu_(torch.addmm(b, h, w.t()))
            if keep is not None:
                keep.append(h)
        x = h.view(-1, self.c0, self.side, self.side)
        return _forward_stack(self.layers, x, self._acts(), keep, out)

    def _acts(self) -> list[int]:
        return [kernels.RELU] * (len(self.layers) - 1) + [kernels.SIGMOID]

    def backward(self, g: torch.Tensor, acts: list) -> torch.Tensor:
        n_fc = len(self.fc)
        g = _grad_stack(self.layers, g, acts[n_fc:], self._acts())
        g = g.reshape(g.shape[0], -1)
        for j in range(n_fc - 1, -1, -1):
            g = _relu_grad(g, acts[j]) @ self.fc[j][0]
        return g


def _conv_stack(mods: Sequence[nn.Module], last_sigmoid: bool) -> list[_Layer]:
    layers: list[_Layer] = []
    i = 0
    while i < len(mods):
        conv = mods[i]
        if not isinstance(conv, nn.Conv2d | nn.ConvTranspose2d):
            raise Unfreezable(f"expected a convolution, got {conv}")
        bn = mods[i + 1] if i + 1 < len(mods) and isinstance(mods[i + 1], nn.BatchNorm2d) else None
        j = i + (2 if bn is not None else 1)
        act = mods[j] if j < len(mods) else None
        final = j == len(mods) - 1
        want = nn.Sigmoid if (last_sigmoid and final) else nn.ReLU
        if not isinstance(act, want):
            raise Unfreezable(f"expected {want.__name__} after {conv}, got {act}")
        layers.append(_fold(conv, cast(nn.BatchNorm2d | None, bn)))
        i = j + 1
    if not layers:
        raise Unfreezable("no convolutions")
    return layers


class _Apply(torch.autograd.Function):
    """One frozen network (encoder or decoder) as one autograd node; rows in CHUNK chunks."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, net: _FrozenEncoder | _FrozenDecoder) -> torch.Tensor:
        parts, saved = [], []
        for sl in _chunks(x.shape[0]):
            acts: list = []
            parts.append(net.forward(x[sl], acts))
            saved.append(acts)
        ctx.net, ctx.saved = net, saved
        return parts[0] if len(parts) == 1 else torch.cat(parts)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g: torch.Tensor) -> tuple[torch.Tensor, None]:
        net, saved = ctx.net, ctx.saved  # kept for retain_graph; freed with the graph
        g = g.contiguous()
        n = sum(acts[-1].shape[0] for acts in saved)
        parts = [net.backward(g[sl], acts) for sl, acts in zip(_chunks(n), saved, strict=True)]
        return (parts[0] if len(parts) == 1 else torch.cat(parts)), None


def _run(net: _FrozenEncoder | _FrozenDecoder, x: torch.Tensor) -> torch.Tensor:
    if torch.is_grad_enabled() and x.requires_grad:
        return _Apply.apply(x, net)
    with torch.no_grad():
        parts = [net.forward(x[sl]) for sl in _chunks(x.shape[0])]
    return parts[0] if len(parts) == 1 else torch.cat(parts)


class _Member:
    def __init__(self, model: ToolNet) -> None:
        self.encode_s = _FrozenEncoder(model.encode_s)
        self.encode_t = _FrozenEncoder(model.encode_t)
        self.decode = _FrozenDecoder(model)
        self.latent = self.encode_s.fc_w.shape[0]


class FrozenToolNet:
    """`encode_s`, `encode_t`, `decode` of a ToolNet or an Ensemble, weights fixed at creation."""

    def __init__(self, model: nn.Module) -> None:
        from toolstudio.model import ToolNet
        from toolstudio.optimize.ensemble import Ensemble

        members: list[ToolNet]
        if isinstance(model, Ensemble):
            members = [cast(ToolNet, m) for m in model.members]
        elif isinstance(model, ToolNet):
            members = [model]
        else:
            raise Unfreezable(f"not a ToolNet: {type(model).__name__}")
        self.members = [_Member(m) for m in members]
        allocator_kept()  # the hot path's allocations reuse freed memory (hotpath.py)
        self.cfg = members[0].cfg
        dev = {p.device for m in members for p in m.parameters()}
        if len(dev) != 1:
            raise Unfreezable("parameters on several devices")

    def encode_s(self, x: torch.Tensor) -> torch.Tensor:
        return self._encode(x, "encode_s")

    def encode_t(self, x: torch.Tensor) -> torch.Tensor:
        return self._encode(x, "encode_t")

    def _encode(self, x: torch.Tensor, which: str) -> torch.Tensor:
        x = x.float().contiguous()
        outs = [_run(getattr(m, which), x) for m in self.members]
        return outs[0] if len(outs) == 1 else torch.cat(outs, dim=-1)

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        z = z.float().contiguous()
        if len(self.members) == 1:
            return _run(self.members[0].decode, z)
        total = sum(m.latent for m in self.members)
        z_s, z_t, u = z[..., :total], z[..., total : 2 * total], z[..., 2 * total :]
        outs, start = [], 0
        for m in self.members:
            sl = slice(start, start + m.latent)
            part = torch.cat([z_s[..., sl], z_t[..., sl], u], dim=-1).contiguous()
            outs.append(_run(m.decode, part))
            start += m.latent
        return torch.stack(outs).mean(dim=0)

    def __call__(self, s: torch.Tensor, t: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return self.decode(torch.cat([self.encode_s(s), self.encode_t(t), u.float()], dim=1))


def freeze(model: nn.Module) -> FrozenToolNet | nn.Module:
    """The frozen fast form of `model`, or `model` itself when it is not a (folded) Tool-Net."""
    try:
        return FrozenToolNet(model)
    except Unfreezable:
        return model
