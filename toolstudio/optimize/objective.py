"""The optimisation objective: the task images, Tool-Net's prediction and L per candidate.

Step (a) renders s_current / s_target from the layout poses through the rig's camera pipeline;
step (c) computes L = MSE(f(s_current, t, u), blur(s_target)) for every candidate and task.

What makes it cheap: s_current is fixed per task, so its encoder runs once per run; in trajectory
mode t is fixed too, so its encoder runs once as well; the candidates of a multi-task layout share
their tool, so t is encoded once per candidate and reused for every task. The model runs in eval
mode (BatchNorm running statistics: candidates never influence each other) with its weights frozen
for the duration (no weight gradients are computed, only input gradients): in fp32 on a copy with
BatchNorm folded into the weights and hand-written input gradients (`frozen.py`), and
`Objective.evaluate` does forward, L, backward (and Algorithm 2) chunk by chunk in one pass.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from dataclasses import dataclass
from typing import cast

import numpy as np
import torch
from numpy.typing import NDArray

from toolstudio.config import RigConfig
from toolstudio.imaging import blur
from toolstudio.layout import Task
from toolstudio.model import ToolNet
from toolstudio.optimize.evaluation import Evaluation, LostObject, ToolUpdate, evaluate
from toolstudio.optimize.frozen import FrozenToolNet, freeze
from toolstudio.rig.sim import render_object_image


@dataclass
class TaskImages:
    """s_current, s_target (binary) and s'_target (blurred) of each task, (T, H, W)."""

    names: tuple[str, ...]
    s_current: NDArray[np.uint8]
    s_target: NDArray[np.uint8]
    target_blur: NDArray[np.float32]

    @classmethod
    def render(cls, rig: RigConfig, tasks: tuple[Task, ...] | list[Task]) -> TaskImages:
        cur = np.stack([render_object_image(rig, t.start) for t in tasks])
        tgt = np.stack([render_object_image(rig, t.target) for t in tasks])
        return cls(tuple(t.name for t in tasks), cur, tgt, np.stack([blur(x) for x in tgt]))

    @property
    def n_tasks(self) -> int:
        return len(self.names)


@contextlib.contextmanager
def frozen_eval(model: ToolNet) -> Iterator[ToolNet]:
    """Eval mode and no weight gradients while optimising; the model is restored afterwards."""
    was_training = model.training
    flags = [p.requires_grad for p in model.parameters()]
    model.eval()
    model.requires_grad_(False)
    try:
        yield model
    finally:
        for p, f in zip(model.parameters(), flags, strict=True):
            p.requires_grad_(f)
        model.train(was_training)


class Objective:
    """f and L for a fixed set of tasks; tensors live on `device`."""

    def __init__(
        self,
        model: ToolNet,
        images: TaskImages,
        device: torch.device | str = "cpu",
        bf16: bool = False,
    ) -> None:
        self.model = model
        self.images = images
        self.device = torch.device(device)
        self.bf16 = bf16
        # fp32 runs on the frozen, BatchNorm-folded copy with hand-written input gradients
        # (frozen.py); bf16 autocast needs the modules themselves.
        self.net = model if bf16 else cast(FrozenToolNet | ToolNet, freeze(model))
        dev = self.device
        self.target_blur = torch.as_tensor(images.target_blur, dtype=torch.float32, device=dev)
        self.target_mass = self.target_blur.sum(dim=(-2, -1)).clamp_min(1e-6)  # (T,) > 0
        s = torch.as_tensor(images.s_current, dtype=torch.float32, device=dev).unsqueeze(1)
        with torch.no_grad(), self._autocast():
            self.z_s = self.net.encode_s(s).float()  # (T, latent): fixed for the whole run

    def _autocast(self) -> contextlib.AbstractContextManager:
        if not self.bf16:
            return contextlib.nullcontext()
        return torch.autocast(self.device.type, dtype=torch.bfloat16)

    def encode_tools(self, t: torch.Tensor) -> torch.Tensor:
        """(B, H, W) or (B, 1, H, W) tool images → (B, latent), differentiable in t."""
        if t.dim() == 3:
            t = t.unsqueeze(1)
        with self._autocast():
            return self.net.encode_t(t).float()

    def predict(self, z_t: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """z_t (B, latent) or (1, latent), u (B, T, 2n) → predicted s (B, T, H, W)."""
        b, n_t, _ = u.shape
        z_s = self.z_s.unsqueeze(0).expand(b, n_t, -1)
        z_t = z_t.unsqueeze(1).expand(b, n_t, -1)
        z = torch.cat([z_s, z_t, u.to(torch.float32)], dim=-1).reshape(b * n_t, -1)
        with self._autocast():
            out = self.net.decode(z).float()
        return out.view(b, n_t, *out.shape[-2:])

    def evaluate(
        self,
        u: torch.Tensor,
        t: torch.Tensor | None = None,
        z_t: torch.Tensor | None = None,
        grad_t: bool = False,
        grad_u: bool = False,
        tool_update: ToolUpdate | None = None,
        keep_object: float | None = None,
    ) -> Evaluation:
        """L (B, T), f (B, T, H, W) and the gradients of Σ L w.r.t. t and u, in one pass.

        The tools as images t (B, H, W) or, when fixed, as z_t (1 or B, latent). The same
        numbers as `predict` → `task_losses` → backward, chunk by chunk on the frozen network.
        `tool_update(t, grad_t)` (per candidate, e.g. Algorithm 2) gives `Evaluation.new_t`.
        `keep_object`: the gradients are those of Σ (L + keep_object · `lost_object`) (the
        reported L stays the MSE), on the frozen network without autograd as well.
        """
        if tool_update is not None and not grad_t:
            raise ValueError("tool_update needs grad_t")
        if isinstance(self.net, FrozenToolNet):
            return evaluate(
                self.net,
                self.z_s,
                self.target_blur,
                u,
                t=t,
                z_t=z_t,
                grad_t=grad_t,
                grad_u=grad_u,
                tool_update=tool_update,
                lost=None if keep_object is None else LostObject(keep_object, self.target_mass),
            )
        want = grad_t or grad_u
        with torch.set_grad_enabled(want):
            tv = None if t is None else t.detach().requires_grad_(grad_t)
            uv = u.detach().requires_grad_(grad_u)
            if tv is not None:
                zt = self.encode_tools(tv)
            else:
                assert z_t is not None
                zt = z_t.expand(u.shape[0], -1)
            pred = self.predict(zt, uv)
            losses = self.task_losses(pred)
            total = losses if keep_object is None else losses + keep_object * self.lost_object(pred)
            grads: dict[str, torch.Tensor] = {}
            if want:
                names = [n for n, w in (("t", grad_t), ("u", grad_u)) if w]
                inputs = [cast(torch.Tensor, tv) if n == "t" else uv for n in names]
                grads = dict(zip(names, torch.autograd.grad(total.sum(), inputs), strict=True))
        g_t = grads.get("t")
        new_t = None
        if tool_update is not None and t is not None and g_t is not None:
            with torch.no_grad():
                new_t = tool_update(t.detach(), g_t)
            g_t = None
        return Evaluation(losses.detach(), pred.detach(), g_t, grads.get("u"), new_t)

    def task_losses(self, pred: torch.Tensor) -> torch.Tensor:
        """MSE per candidate and task (B, T) against the blurred targets."""
        return ((pred - self.target_blur) ** 2).mean(dim=(-2, -1))

    def lost_object(self, pred: torch.Tensor) -> torch.Tensor:
        """(1 − predicted mass / target mass)₊² per candidate and task (B, T): 0 … 1.

        Why: against a blurred target, a prediction with *no* object (flung out of view) has a
        lower MSE than one with the object in the wrong place, so minimising L alone drives moves
        to full sweeps that throw the object away (measured: radial pulls ended at 2000 px, three
        times worse than not moving). A pushed rigid object keeps its area, so a prediction that
        loses mass is penalised; a prediction with the mass elsewhere is left to the MSE.
        """
        return (1 - pred.sum(dim=(-2, -1)) / self.target_mass).clamp_min(0) ** 2


def predicted_chamfer(pred: NDArray, s_current: NDArray, s_target: NDArray) -> float:
    """d_chamfer between the binarised prediction and the (binary) target image [px].

    Binarised as training scores it (`toolstudio.training.scoring`: the k brightest pixels, k =
    the object's pixels in s_current, each ≥ 0.5), not at 0.5 on a prediction of a *blurred*
    target, which fattens the object and fails even a perfect prediction.
    """
    from toolstudio.training.scoring import predicted_chamfer as score

    return float(np.asarray(score(pred, s_current, s_target)).reshape(-1)[0])
