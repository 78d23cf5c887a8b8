"""One `torch.compile`d optimiser step (forward, L, input gradients), with an automatic fallback.

Why it is opt-in (`TOOLSTUDIO_COMPILE=1`, or `use_compiled(True)`), not the default: measured on
the 2-core CPU machine (benchmarks/hot_path.py, docs/optimizer.md), Inductor compiles this
graph in minutes (187 s with the machine at load 10) and the compiled chunk of 128 rows ran no
faster than the hand-written eager one (45.9 vs 47.1 ms): on the CPU Inductor calls the same
oneDNN / im2col convolutions as the eager code and only fuses the elementwise work around them,
which is a small part of the time. Where it can pay off is a long run or a GPU, so the switch is
kept and its answer pinned to the eager one by tests/test_optimize_compiled.py.

Why the fallback is automatic: compiling needs a C++ compiler on the CPU (Inductor), a Python
that TorchDynamo supports, and can fail on a torch build; any of these turns the step back into
the eager one for the rest of the process, silently for the user and recorded in `status()` (the
benchmark prints it). A chunk is padded to the compiled size so the graph compiles once.
"""

from __future__ import annotations

import os
import shutil
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import torch
import torch.nn.functional as F

ENV = "TOOLSTUDIO_COMPILE"  # "1": compile the step; "0" or unset: eager
Step = Callable[..., tuple[torch.Tensor, ...]]


@dataclass
class _State:
    wanted: bool | None = None  # None: read ENV
    backend: str | Callable = "inductor"
    mode: str = "eager"  # what ran last: "eager", "compiled", or "eager (… why …)"
    steps: dict[tuple, Step] = field(default_factory=dict)


_state = _State()


def use_compiled(on: bool | None, backend: str | Callable = "inductor") -> None:
    """Ask for the compiled step (True), the eager one (False) or what ENV says (None)."""
    _state.wanted, _state.backend = on, backend
    _state.steps.clear()
    _state.mode = "eager"


def status() -> str:
    """Which step the last evaluation ran: "compiled", "eager", or "eager (reason for it)"."""
    return _state.mode


def wanted() -> bool:
    if _state.wanted is not None:
        return _state.wanted
    return os.environ.get(ENV, "0") not in ("", "0")


def unavailable(device: torch.device) -> str | None:
    """Why compiling cannot work here, or None when it may."""
    if not hasattr(torch, "compile"):
        return "torch without torch.compile"
    if sys.version_info >= (3, 14):
        return f"TorchDynamo does not support Python {sys.version_info[:2]}"
    if _state.backend == "inductor" and device.type == "cpu":
        cxx = os.environ.get("CXX") or shutil.which("g++") or shutil.which("clang++")
        if cxx is None:
            return "no C++ compiler (g++ / clang++ / $CXX) for Inductor"
    return None


def fall_back(reason: str) -> None:
    """Eager from now on in this process, with the reason recorded."""
    _state.wanted = False
    _state.mode = f"eager ({reason})"


def compiled_step(key: tuple, make: Callable[[], Step]) -> Step:
    """The compiled form of `make()` for `key` (shapes, flags), compiled on first use."""
    step = _state.steps.get(key)
    if step is None:
        step = torch.compile(make(), backend=_state.backend, dynamic=False, fullgraph=True)
        _state.steps[key] = step
    return step


def mark(mode: str) -> None:
    if not _state.mode.startswith("eager (") or mode == "compiled":
        _state.mode = mode


def _tconv(y: torch.Tensor, w: torch.Tensor, b: torch.Tensor | None = None) -> torch.Tensor:
    return F.conv_transpose2d(y, w, b, 2, 1, 1)


def _conv(x: torch.Tensor, w: torch.Tensor, b: torch.Tensor | None = None) -> torch.Tensor:
    return F.conv2d(x, w, b, 2, 1)


def pure_step(member: object, with_tools: bool) -> Step:
    """The chunk step of one frozen member as plain torch ops (what Dynamo can trace).

    (t rows (c, H, W) or z_t rows (c, latent), u (c·T, 2n), z_s (c·T, latent), target (T, H, W))
    → (L (c·T,), prediction (c·T, 1, H, W), dΣL/dt (c, H, W) or None, dΣL/du (c·T, 2n)).
    """
    enc, dec = getattr(member, "encode_t"), getattr(member, "decode")  # noqa: B009

    def fwd(layer: Any, x: torch.Tensor) -> torch.Tensor:
        return (_tconv if layer.transposed else _conv)(x, layer.weight, layer.bias)

    def back(layer: Any, g: torch.Tensor) -> torch.Tensor:
        return (_conv if layer.transposed else _tconv)(g, layer.weight)

    def step(
        tools: torch.Tensor, u: torch.Tensor, zs: torch.Tensor, target: torch.Tensor
    ) -> tuple[torch.Tensor, ...]:
        n_tasks = u.shape[0] // tools.shape[0]
        acts = []
        if with_tools:
            x = tools.unsqueeze(1)
            for layer in enc.layers:
                x = torch.relu(fwd(layer, x))
                acts.append(x)
            zt = torch.relu(F.linear(x.flatten(1), enc.fc_w, enc.fc_b))
        else:
            zt = tools
        lat = zt.shape[1]
        h = torch.cat([zs, zt.repeat_interleave(n_tasks, 0), u], 1)
        hs = []
        for w, b in dec.fc:
            h = torch.relu(F.linear(h, w, b))
            hs.append(h)
        x = h.view(-1, dec.c0, dec.side, dec.side)
        last = len(dec.layers) - 1
        outs = []
        for i, layer in enumerate(dec.layers):
            x = fwd(layer, x)
            x = torch.sigmoid(x) if i == last else torch.relu(x)
            outs.append(x)
        diff = x - target.repeat(x.shape[0] // target.shape[0], 1, 1).unsqueeze(1)
        loss = diff.square().mean((-3, -2, -1))
        g = diff * (2.0 / (x.shape[-1] * x.shape[-2])) * x * (1 - x)
        for i in range(last, -1, -1):
            g = back(dec.layers[i], g if i == last else g * (outs[i] > 0))
        g = g.flatten(1)
        for j in range(len(dec.fc) - 1, -1, -1):
            g = (g * (hs[j] > 0)) @ dec.fc[j][0]
        g_u = g[:, 2 * lat :]
        if not with_tools:
            return loss, x, g_u
        g_zt = g[:, lat : 2 * lat].reshape(-1, n_tasks, lat).sum(1) * (zt > 0)
        g = (g_zt @ enc.fc_w).view(acts[-1].shape)
        for i in range(len(enc.layers) - 1, -1, -1):
            g = back(enc.layers[i], g * (acts[i] > 0))
        return loss, x, g_u, g.squeeze(1)

    return step
