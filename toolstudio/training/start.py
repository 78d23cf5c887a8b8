"""Where a training starts: its output checked, `--init` weights, a `--resume` state, the RNG.

Each refuses with one line naming the fix before anything is read or written: a bad `--init` or
`--resume` leaves no target cache and no half-written checkpoint behind.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

from toolstudio.checkpoint import KIND_TRAINING_STATE, CheckpointError, load_model, read_checkpoint
from toolstudio.config import RigConfig
from toolstudio.model import ToolNet, ToolNetConfig
from toolstudio.training.config import TrainConfig, TrainError
from toolstudio.training.data import SplitArrays

# settings a resumed training may change: they alter no step already taken
RESUME_FREE = {"epochs", "precision", "val_chamfer_samples"}


def check_out(out: Path, resume: bool, overwrite: bool) -> None:
    if out.suffix != ".pt":
        raise TrainError(f"--out should be a .pt file, got {out}")
    if out.exists() and not (resume or overwrite):
        raise TrainError(
            f"{out} exists; pass --resume to continue its training, --force to replace it, "
            "or choose another --out"
        )


def rng_state(rng: np.random.Generator, device: torch.device) -> dict[str, Any]:
    state: dict[str, Any] = {
        "numpy": json.dumps(rng.bit_generator.state),
        "torch": torch.get_rng_state(),
    }
    if device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state(device)
    return state


def set_rng_state(rng: np.random.Generator, state: dict[str, Any], device: torch.device) -> None:
    rng.bit_generator.state = json.loads(state["numpy"])
    torch.set_rng_state(state["torch"])
    if device.type == "cuda" and "cuda" in state:
        torch.cuda.set_rng_state(state["cuda"], device)


def initial_weights(
    path: str | Path, rig: RigConfig, arch: ToolNetConfig
) -> tuple[ToolNet, dict[str, Any]]:
    """The checkpoint's model (for `rig`, architecture `arch`) and how it is named; checked
    before anything is read or written, so a bad --init leaves no target cache behind."""
    model, info = load_model(path, rig=rig)
    if model.cfg != arch:
        raise TrainError(
            f"--init {path}: its architecture ({model.cfg}) is not this training's "
            f"({arch}); train from scratch without --init"
        )
    digest = hashlib.sha256(Path(path).read_bytes()).hexdigest()
    return model.train(), {
        "path": str(path),
        "sha256": digest,
        "epochs_done": info.metadata.get("epochs_done"),
    }


def load_resume(path: Path, ds_hash: str, cfg: TrainConfig) -> dict[str, Any]:
    """The training state at `path`, if it continues this training (same data, same settings)."""
    if not path.is_file():
        raise TrainError(
            f"nothing to resume: {path} does not exist (it is written after each epoch); "
            "run without --resume to start a new training"
        )
    try:
        raw = read_checkpoint(path)
    except CheckpointError as exc:
        raise TrainError(f"cannot resume: {exc}") from exc
    if raw["kind"] != KIND_TRAINING_STATE:
        raise TrainError(f"{path} is not a training state; run without --resume")
    meta = raw["metadata"]
    if meta["dataset"]["content_hash"] != ds_hash:
        raise TrainError(
            f"cannot resume: {path} was trained on another dataset "
            f"({meta['dataset']['path']}, hash {meta['dataset']['content_hash'][:12]}); "
            "give the same --data, or start a new training without --resume"
        )
    saved = TrainConfig.from_dict(meta["train_config"])
    diffs = [
        f"{f.name}: {getattr(saved, f.name)} != {getattr(cfg, f.name)}"
        for f in dataclasses.fields(TrainConfig)
        if f.name not in RESUME_FREE and getattr(saved, f.name) != getattr(cfg, f.name)
    ]
    if diffs:
        raise TrainError(
            "cannot resume with other training settings (" + "; ".join(diffs) + "): "
            "use the saved ones, or start a new training without --resume"
        )
    return raw


def check_resumed_experience(
    path: Path, raw: dict[str, Any] | None, joined: dict[str, Any] | None
) -> None:
    """A resumed training continues with the extra samples it started with, or not at all."""
    if raw is None:
        return
    before = (raw["metadata"].get("experience") or {}).get("content_hash")
    if before != (joined or {}).get("content_hash"):
        raise TrainError(
            f"cannot resume: {path} was trained with other --experience samples; give the "
            "same --experience files, or start a new training without --resume"
        )


def extra_hash(extra: SplitArrays) -> str:
    """What the extra samples are, for resuming only with the same ones."""
    h = hashlib.sha256()
    for a in (extra.s_initial, extra.target, extra.u, extra.tool_key, extra.tools):
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()[:16]
