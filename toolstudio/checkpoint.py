"""Tool-Net checkpoints: the weights, the rig, the architecture and how they were trained, in one file.

Why one self-describing file: a model trained on one rig predicts nonsense on another (other link
lengths, another crop), and a loss figure means nothing without the data it was measured on. So
a checkpoint carries the `RigConfig` it was trained for, the `ToolNetConfig` to rebuild the
network, and the training metadata (dataset path and content hash, epochs, losses, validation
chamfer figures, `TrainConfig`, code version, date); loading checks the rig and refuses a file it
cannot trust with a `CheckpointError` that names the problem and the fix.

Content is plain dicts, lists, str, int, float and tensors only, so `torch.load(weights_only=True)`
reads it and a checkpoint from elsewhere cannot run code. A digest of the weights, checked on
load, catches a file whose bytes changed after it was written; writes go to a temporary file that
replaces the target, so an interrupted save never leaves half a checkpoint.

Two kinds share the format: "model" (what `toolstudio train --out` writes: the best weights) and
"training-state" (the periodic `*.last.pt` beside it: current weights, optimiser, epoch, RNG,
for `--resume`).
"""

from __future__ import annotations

import datetime
import functools
import hashlib
import io
import json
import pickle
import re
import subprocess
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

import toolstudio
from toolstudio.atomic import write_bytes, write_text
from toolstudio.config import ConfigError, RigConfig
from toolstudio.inputs import check_input_file
from toolstudio.model import ToolNet, ToolNetConfig

FORMAT = "toolstudio-toolnet-checkpoint"
FORMAT_VERSION = 1
KIND_MODEL = "model"
KIND_TRAINING_STATE = "training-state"
MODELS_DIR = Path(__file__).resolve().parent / "models"
# The default model was trained with toolstudio's light (connectivity-preserving) tool noise: with
# the default (toolstudio) optimiser it succeeded most when executed (docs/optimizer.md). The
# paper-noise model (Algorithm 1, 30 + 30) serves the faithful `--variant paper`.
DEFAULT_MODEL_NAME = "toolnet-default.pt"  # the toolstudio variant's (`optimize.variants`)

_REQUIRED: tuple[str, ...] = (
    "format",
    "format_version",
    "kind",
    "state_dict",
    "weights_sha256",
    "model_config",
)
_REQUIRED += ("rig", "rig_fingerprint", "metadata")


class CheckpointError(ValueError):
    """A checkpoint that cannot be used: foreign, truncated, corrupt, or for another rig."""


@dataclass(frozen=True)
class CheckpointInfo:
    """What a loaded checkpoint says about itself (see `metadata` keys in docs/model.md)."""

    path: Path
    kind: str
    rig: RigConfig
    model_config: ToolNetConfig
    metadata: dict[str, Any] = field(default_factory=dict)

    @property
    def train_config(self) -> dict[str, Any]:
        return dict(self.metadata.get("train_config", {}))

    @property
    def noise(self) -> str | None:
        """The training noise preset ("paper", "light", ...), None if not recorded."""
        return self.train_config.get("noise")

    @property
    def best_val_loss(self) -> float | None:
        return self.metadata.get("best_val_loss")

    @property
    def validation(self) -> dict[str, Any]:
        """Chamfer figures on changed validation samples (model vs no-change baseline)."""
        return dict(self.metadata.get("validation", {}))

    def summary(self) -> str:
        m = self.metadata
        parts = [f"{self.path.name}: Tool-Net n={self.model_config.n_joints}"]
        if m.get("epochs_done") is not None:
            parts.append(f"{m['epochs_done']} epochs")
        if self.noise:
            parts.append(f"noise {self.noise}")
        if self.best_val_loss is not None:
            parts.append(f"val MSE {self.best_val_loss:.5f}")
        v = self.validation
        if "model_chamfer_mean" in v:
            parts.append(
                f"changed-val chamfer {v['model_chamfer_mean']:.1f} px "
                f"(no-change {v['baseline_chamfer_mean']:.1f} px)"
            )
        return ", ".join(parts)


# -- small helpers shared with training and the optimiser -------------------------------------
def shipped_model_path(name: str = DEFAULT_MODEL_NAME) -> Path:
    """Path of a model shipped inside the package (`toolstudio/models/`)."""
    return MODELS_DIR / name


def resolve_device(name: str | torch.device = "auto") -> torch.device:
    """ "auto" → CUDA when there is a GPU, else CPU; "cuda" without a GPU is a clear error."""
    if isinstance(name, torch.device):
        return name
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except RuntimeError as exc:
        raise ValueError(f"unknown device {name!r}: use auto, cpu or cuda[:N]") from exc
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(
            f"device {name!r} asked for, but this torch ({torch.__version__}) sees no CUDA GPU; "
            "use --device cpu (or auto), or install a CUDA build of torch"
        )
    if device.type not in ("cpu", "cuda"):
        raise ValueError(f"unsupported device {name!r}: use auto, cpu or cuda[:N]")
    return device


@functools.cache
def code_version() -> str:
    """Package version, plus the git commit (and "-dirty") when run from a checkout (cached)."""
    version = toolstudio.__version__
    repo = Path(__file__).resolve().parent.parent
    if (repo / ".git").exists():
        try:
            commit = subprocess.run(
                ["git", "-C", str(repo), "rev-parse", "--short", "HEAD"],
                capture_output=True,
                text=True,
                timeout=5,
                check=True,
            ).stdout.strip()
            dirty = subprocess.run(
                ["git", "-C", str(repo), "status", "--porcelain", "--untracked-files=no"],
                capture_output=True,
                text=True,
                timeout=5,
                check=True,
            ).stdout.strip()
            version += f"+g{commit}" + ("-dirty" if dirty else "")
        except (OSError, subprocess.SubprocessError):
            pass
    return version


def now_iso() -> str:
    return datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")


def weights_digest(state_dict: dict[str, torch.Tensor]) -> str:
    """sha256 over names, dtypes, shapes and bytes of the weights, in name order."""
    h = hashlib.sha256()
    for name in sorted(state_dict):
        tensor = state_dict[name].detach().cpu().contiguous()
        h.update(f"{name}|{tensor.dtype}|{tuple(tensor.shape)}|".encode())
        h.update(tensor.reshape(-1).view(torch.uint8).numpy().tobytes() if tensor.numel() else b"")
    return h.hexdigest()


def _plain(value: Any) -> Any:
    """JSON round trip: metadata must be plain (weights_only-loadable, and the sidecar JSON)."""
    return json.loads(json.dumps(value))


# -- writing -------------------------------------------------------------------------------------
def save_checkpoint(
    path: str | Path,
    model: ToolNet,
    rig: RigConfig,
    metadata: dict[str, Any],
    *,
    kind: str = KIND_MODEL,
    extra: dict[str, Any] | None = None,
    state_dict: dict[str, torch.Tensor] | None = None,
) -> Path:
    """Write a checkpoint atomically (temporary file, then rename); returns the path.

    `state_dict` overrides the model's current weights (training saves its best weights while
    the model trains on); `extra` adds tensors/plain values (optimiser and RNG state of a
    training-state file).
    """
    path = Path(path)
    weights = {k: v.detach().cpu().clone() for k, v in (state_dict or model.state_dict()).items()}
    payload: dict[str, Any] = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "kind": kind,
        "state_dict": weights,
        "weights_sha256": weights_digest(weights),
        "model_config": _plain(model.cfg.to_dict()),
        "rig": _plain(rig.to_dict()),
        "rig_fingerprint": rig.fingerprint(),
        "metadata": _plain(metadata),
    }
    if extra:
        payload.update(extra)
    # Serialised in memory, then written whole: torch.save to a file on a full disk raises a
    # RuntimeError from its C++ writer that says nothing of the disk.
    buffer = io.BytesIO()
    torch.save(payload, buffer)
    return write_bytes(path, buffer.getvalue())


def write_metadata_json(path: str | Path, info: CheckpointInfo) -> Path:
    """The metadata beside a checkpoint as JSON (`x.pt` → `x.json`): readable without torch."""
    out = Path(path).with_suffix(".json")
    doc = {
        "checkpoint": Path(path).name,
        "kind": info.kind,
        "model_config": info.model_config.to_dict(),
        "rig_fingerprint": info.rig.fingerprint(),
        "rig": info.rig.to_dict(),
        **info.metadata,
    }
    return write_text(out, json.dumps(doc, indent=2, sort_keys=False) + "\n")


# -- reading -------------------------------------------------------------------------------------
_RETRAIN = "retrain it with `toolstudio train`, or pass another model file"


def _unreadable(path: Path, exc: Exception) -> CheckpointError:
    """The refusal of a file torch cannot load with weights_only=True.

    For a file carrying pickled objects torch advises loading it with weights_only=False; that
    would run whatever code the file carries, so this names the danger and never repeats it.
    """
    found = re.search(r"Unsupported global: GLOBAL (\S+)", str(exc))
    if isinstance(exc, pickle.UnpicklingError) and found:
        return CheckpointError(
            f"{path} holds pickled Python objects ({found.group(1)}), which toolstudio "
            f"checkpoints never contain and which could run code when loaded; it was not "
            f"loaded: {_RETRAIN}"
        )
    detail = str(exc).splitlines()[0] if str(exc) else "no detail"
    if isinstance(exc, pickle.UnpicklingError):  # torch's first line is its unsafe advice
        detail = "not a torch file of plain tensors"
    return CheckpointError(
        f"{path} cannot be read as a checkpoint ({type(exc).__name__}: {detail}); the file "
        f"is truncated, corrupt or not a toolstudio checkpoint: {_RETRAIN}"
    )


def read_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """The raw checkpoint dict, checked: ours, complete, weights unchanged since written."""
    path = Path(path)
    if path.is_dir():
        raise CheckpointError(f"{path} is a folder, not a checkpoint: give the .pt file inside it")
    if not path.exists():
        raise CheckpointError(
            f"no checkpoint at {path}: train one with `toolstudio train --data DATA --out {path}`"
            " or give the path of an existing .pt file"
        )
    check_input_file(path, "checkpoint", CheckpointError, "give a .pt file")
    try:
        raw = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # torch raises RuntimeError, UnpicklingError, EOFError, ... here
        raise _unreadable(path, exc) from None
    if not isinstance(raw, dict) or raw.get("format") != FORMAT:
        raise CheckpointError(
            f"{path} is a torch file but not a toolstudio Tool-Net checkpoint (no "
            f"format={FORMAT!r} marker); {_RETRAIN}"
        )
    version = raw.get("format_version")
    if not isinstance(version, int) or version > FORMAT_VERSION:
        raise CheckpointError(
            f"{path} has checkpoint format version {version}; this toolstudio "
            f"({toolstudio.__version__}) reads up to {FORMAT_VERSION}: upgrade toolstudio"
        )
    missing = [k for k in _REQUIRED if k not in raw]
    if missing:
        raise CheckpointError(f"{path} lacks {', '.join(missing)}; the file is corrupt: {_RETRAIN}")
    state = raw["state_dict"]
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise CheckpointError(f"{path}: its weights are not a tensor dict; corrupt: {_RETRAIN}")
    if weights_digest(state) != raw["weights_sha256"]:
        raise CheckpointError(
            f"{path}: the weights do not match the digest written with them, so the file changed "
            f"after it was saved (corrupt copy?): {_RETRAIN}"
        )
    return raw


def info_from_raw(path: str | Path, raw: dict[str, Any]) -> CheckpointInfo:
    path = Path(path)
    try:
        rig = RigConfig.from_dict(raw["rig"])
        cfg = ToolNetConfig.from_dict(raw["model_config"])
    except (ConfigError, TypeError, ValueError) as exc:
        raise CheckpointError(
            f"{path}: its rig or architecture is not understood by this toolstudio "
            f"({exc}); use the toolstudio version that wrote it ({raw['metadata'].get('code_version')}) "
            "or retrain"
        ) from exc
    if cfg.n_joints != rig.arm.n_joints:
        raise CheckpointError(
            f"{path}: the network takes u for {cfg.n_joints} joints but its rig has "
            f"{rig.arm.n_joints}; corrupt: {_RETRAIN}"
        )
    return CheckpointInfo(path, str(raw["kind"]), rig, cfg, dict(raw["metadata"]))


def check_rig(info: CheckpointInfo, rig: RigConfig) -> None:
    """Refuse a model trained for another rig, listing what differs."""
    if info.rig.fingerprint() == rig.fingerprint():
        return
    ignored = ("sim.", "camera.noise_sigma", "camera.width", "camera.height")  # as fingerprint()
    diffs = [d for d in info.rig.differences(rig) if not d.startswith(ignored)]
    shown = "; ".join(diffs[:6]) + (f"; and {len(diffs) - 6} more" if len(diffs) > 6 else "")
    raise CheckpointError(
        f"{info.path} was trained for another rig (model's != yours: {shown or 'fingerprint'}); "
        "collect data on this rig and train on it (`toolstudio collect` then `toolstudio train`), "
        "or use the rig config the model was trained for"
    )


def build_model(info: CheckpointInfo, state_dict: dict[str, torch.Tensor]) -> ToolNet:
    model = ToolNet(info.model_config)
    try:
        model.load_state_dict(state_dict, strict=True)
    except RuntimeError as exc:
        raise CheckpointError(
            f"{info.path}: its weights do not fit the architecture it declares "
            f"({str(exc).splitlines()[0]}); corrupt or written by an incompatible version: "
            f"{_RETRAIN}"
        ) from exc
    return model


def load_model(
    path: str | Path | None = None,
    rig: RigConfig | None = None,
    device: str | torch.device = "cpu",
) -> tuple[ToolNet, CheckpointInfo]:
    """A trained Tool-Net in eval mode on `device`, and what its checkpoint says about itself.

    path None loads the shipped default model. With `rig`, a model trained for another rig is
    refused (CheckpointError naming the differing fields); without it nothing is compared and
    `info.rig` says which rig the model expects.
    """
    path = shipped_model_path() if path is None else Path(path)
    try:
        target = resolve_device(device)
    except ValueError as exc:
        raise CheckpointError(str(exc)) from exc
    raw = read_checkpoint(path)
    if raw["kind"] == KIND_TRAINING_STATE:
        best = raw["metadata"].get("best_checkpoint") or "the --out file of that training"
        raise CheckpointError(
            f"{path} is a training state for `toolstudio train --resume`, not a finished model; "
            f"load {best} instead"
        )
    if raw["kind"] != KIND_MODEL:
        raise CheckpointError(f"{path}: unknown checkpoint kind {raw['kind']!r}: {_RETRAIN}")
    info = info_from_raw(path, raw)
    if rig is not None:
        check_rig(info, rig)
    model = build_model(info, raw["state_dict"]).to(target)
    model.eval()
    return model, info
