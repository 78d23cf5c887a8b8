"""The Tool-Net a run optimises with: a checkpoint, an ensemble, or the variant's shipped model."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from toolstudio.config import RigConfig
from toolstudio.optimize.variants import variant_of


class ModelError(ValueError):
    """A model that cannot be loaded for this rig; the message says which and why."""


def resolve_device(name: str) -> str:
    """ "auto" → "cuda" when there is a GPU, else "cpu"; a device that is not here is refused."""
    from toolstudio.checkpoint import resolve_device as torch_device

    try:
        return str(torch_device(name))
    except ValueError as exc:
        raise ModelError(str(exc)) from exc


def model_name(spec: str | Path | None, variant: str) -> str:
    """What result.json and the recording call the model."""
    return str(spec) if spec else f"shipped ({variant_of(variant).model})"


def load_run_model(spec: str | Path | None, rig: RigConfig, device: str, variant: str) -> Any:
    """`spec` (a checkpoint, or "A.pt,B.pt" for their mean prediction), or the shipped model
    of `variant`, checked against `rig`."""
    from toolstudio.checkpoint import load_model, shipped_model_path

    try:
        text = str(spec) if spec else ""
        if "," in text:
            from toolstudio.optimize.ensemble import load_ensemble

            return load_ensemble([p for p in text.split(",") if p], rig=rig, device=device)
        path = spec or shipped_model_path(variant_of(variant).model)
        return load_model(path, rig=rig, device=device)[0]
    except (OSError, ValueError) as exc:  # CheckpointError is a ValueError
        raise ModelError(f"cannot load the model: {exc}") from exc


def model_device(model: Any) -> str | None:
    """The device a loaded model's weights are on (None: no parameters)."""
    try:
        return str(next(model.parameters()).device.type)
    except (AttributeError, StopIteration):
        return None
