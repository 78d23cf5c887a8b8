"""The training-curve picture written beside a checkpoint (`x.pt` → `x.curve.png`).

Two panels, so one glance says whether training worked: MSE per epoch (train with noise,
validation on unseen tools, and the no-change predictor's validation MSE as the bar to clear), and
the chamfer distance on changed validation samples, model vs doing nothing.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from toolstudio.atomic import atomic_path


def curve_path(checkpoint: str | Path) -> Path:
    p = Path(checkpoint)
    return p.with_name(p.stem + ".curve.png")


def plot_training_curve(metadata: dict[str, Any], out: str | Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h = metadata.get("history", {})
    epochs = h.get("epoch", [])
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 4), constrained_layout=True)
    ax1.plot(epochs, h.get("train_loss", []), label="train (noisy t)")
    ax1.plot(epochs, h.get("val_loss", []), label="validation (unseen tools)")
    if metadata.get("no_change_val_loss") is not None:
        ax1.axhline(metadata["no_change_val_loss"], color="grey", ls="--", label="no-change")
    if metadata.get("best_epoch") is not None:
        ax1.axvline(metadata["best_epoch"], color="green", ls=":", label="kept (best val)")
    ax1.set_yscale("log")
    ax1.set_xlabel("epoch")
    ax1.set_ylabel("MSE vs blurred s_final")
    ax1.legend(fontsize=8)
    ax2.plot(epochs, h.get("val_chamfer_model", []), label="model (top-k)")
    ax2.plot(epochs, h.get("val_chamfer_baseline", []), color="grey", ls="--", label="no-change")
    ax2.set_xlabel("epoch")
    ax2.set_ylabel("mean d_chamfer, changed val samples [px]")
    ax2.legend(fontsize=8)
    name = metadata.get("train_config", {}).get("noise", "?")
    fig.suptitle(f"Tool-Net training (noise: {name})")
    out = Path(out)
    try:
        with atomic_path(out) as tmp:
            fig.savefig(tmp, dpi=100, format="png")
    finally:
        plt.close(fig)
    return out
