"""Checkpoints round-trip, and a file that cannot be trusted is refused with the problem and the fix."""

from __future__ import annotations

import dataclasses
import json
import pickle
from pathlib import Path

import pytest
import torch

from toolstudio.checkpoint import (
    KIND_TRAINING_STATE,
    CheckpointError,
    load_model,
    resolve_device,
    save_checkpoint,
    shipped_model_path,
    write_metadata_json,
)
from toolstudio.config import DEFAULT_RIG, ArmConfig, RigConfig
from toolstudio.model import ToolNet, ToolNetConfig


def saved(tmp_path: Path, rig: RigConfig = DEFAULT_RIG, **kw) -> tuple[Path, ToolNet]:
    torch.manual_seed(0)
    model = ToolNet(ToolNetConfig(n_joints=rig.arm.n_joints))
    with torch.no_grad():  # non-trivial BatchNorm statistics travel too
        model.encode_s.conv[1].running_mean.uniform_()
    path = save_checkpoint(tmp_path / "m.pt", model, rig, {"epochs_done": 3, "note": "x"}, **kw)
    return path, model


def sample(n: int = 2) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(1)
    return (
        (torch.rand(4, 1, 64, 64, generator=g) > 0.9).float(),
        (torch.rand(4, 1, 64, 64, generator=g) > 0.9).float(),
        torch.rand(4, 2 * n, generator=g),
    )


def test_round_trip_gives_the_same_predictions_and_metadata(tmp_path: Path) -> None:
    path, model = saved(tmp_path)
    loaded, info = load_model(path, rig=DEFAULT_RIG)
    assert not loaded.training
    model.eval()
    with torch.no_grad():
        assert torch.equal(model(*sample()), loaded(*sample()))
    assert info.rig == DEFAULT_RIG and info.model_config == model.cfg
    assert info.metadata == {"epochs_done": 3, "note": "x"}
    # plain content: loads with weights_only=True, so a checkpoint cannot run code
    raw = torch.load(path, weights_only=True)
    assert raw["rig_fingerprint"] == DEFAULT_RIG.fingerprint()
    side = json.loads(write_metadata_json(path, info).read_text())
    assert side["epochs_done"] == 3 and side["model_config"]["n_joints"] == 2


def test_three_joint_model_round_trips(tmp_path: Path) -> None:
    rig = dataclasses.replace(
        DEFAULT_RIG,
        arm=ArmConfig(link_lengths=(0.1, 0.08, 0.06), theta_min=(-0.7,) * 3, theta_max=(0.7,) * 3),
    )
    path, _ = saved(tmp_path, rig)
    model, info = load_model(path, rig=rig)
    assert info.model_config.n_joints == 3
    with torch.no_grad():
        assert model(*sample(3)).shape == (4, 1, 64, 64)


def test_another_rig_is_refused_naming_what_differs(tmp_path: Path) -> None:
    path, _ = saved(tmp_path)
    other = dataclasses.replace(DEFAULT_RIG, arm=ArmConfig(link_lengths=(0.16, 0.10)))
    with pytest.raises(
        CheckpointError, match=r"another rig.*arm\.link_lengths.*toolstudio collect"
    ):
        load_model(path, rig=other)
    # what a model does not depend on (simulation step, camera noise) is not a mismatch
    noisy = dataclasses.replace(
        DEFAULT_RIG, camera=dataclasses.replace(DEFAULT_RIG.camera, noise_sigma=3.0)
    )
    load_model(path, rig=noisy)


def test_truncated_file_is_refused(tmp_path: Path) -> None:
    path, _ = saved(tmp_path)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="truncated, corrupt or not a toolstudio checkpoint"):
        load_model(path)


def test_changed_weight_bytes_are_refused(tmp_path: Path) -> None:
    path, model = saved(tmp_path)
    data = bytearray(path.read_bytes())
    needle = model.fc[0].weight.detach().numpy().tobytes()[:64]
    at = bytes(data).find(needle)
    assert at > 0
    data[at + 10] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match=r"corrupt|do not match the digest"):
        load_model(path)


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (b"hello, I am a text file\n", "cannot be read as a checkpoint"),
        (pickle.dumps({"format": "toolstudio-toolnet-checkpoint"}, protocol=2), "cannot be read"),
    ],
)
def test_foreign_files_are_refused(tmp_path: Path, content: bytes, message: str) -> None:
    path = tmp_path / "foreign.pt"
    path.write_bytes(content)
    with pytest.raises(CheckpointError, match=message):
        load_model(path)


def test_torch_file_of_something_else_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "weights.pt"
    torch.save(ToolNet().state_dict(), path)  # bare weights: no rig, no architecture
    with pytest.raises(CheckpointError, match="not a toolstudio Tool-Net checkpoint"):
        load_model(path)
    torch.save({"format": "toolstudio-toolnet-checkpoint", "format_version": 1}, path)
    with pytest.raises(CheckpointError, match=r"lacks .*state_dict"):
        load_model(path)
    torch.save({"format": "toolstudio-toolnet-checkpoint", "format_version": 99}, path)
    with pytest.raises(CheckpointError, match=r"format version 99.*upgrade"):
        load_model(path)


def test_missing_file_and_training_state_say_what_to_use(tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match=r"no checkpoint at .*toolstudio train"):
        load_model(tmp_path / "nope.pt")
    path, _ = saved(tmp_path, kind=KIND_TRAINING_STATE)
    with pytest.raises(CheckpointError, match=r"training state.*--resume"):
        load_model(path)


def test_devices() -> None:
    assert resolve_device("cpu").type == "cpu"
    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match=r"no CUDA GPU.*--device cpu"):
            resolve_device("cuda")
    with pytest.raises(ValueError, match="unknown device"):
        resolve_device("tpu9")


def test_shipped_default_model_loads_for_the_default_rig() -> None:
    assert shipped_model_path().is_file(), "toolstudio/models/toolnet-default.pt is not shipped"
    model, info = load_model(rig=DEFAULT_RIG)
    assert info.best_val_loss is not None
    v = info.validation
    # the model card's promise: clearly better than doing nothing on changed held-out moves
    assert v["model_chamfer_mean"] < 0.8 * v["baseline_chamfer_mean"]
    with torch.no_grad():
        assert model(*sample()).shape == (4, 1, 64, 64)


def test_each_variant_has_its_shipped_model() -> None:
    from toolstudio.checkpoint import DEFAULT_MODEL_NAME, load_model, shipped_model_path
    from toolstudio.optimize.variants import PAPER, TOOLSTUDIO

    default, paper_model = shipped_model_path(TOOLSTUDIO.model), shipped_model_path(PAPER.model)
    assert default.name == "toolnet-default.pt" and paper_model.name == "toolnet-paper.pt"
    assert shipped_model_path() == default and TOOLSTUDIO.model == DEFAULT_MODEL_NAME
    _, info_default = load_model(default)
    _, info_paper = load_model(paper_model)
    # the default was trained with toolstudio's light noise, the paper's with Algorithm 1's
    kinds = [i.metadata["train_config"]["noise_kind"] for i in (info_default, info_paper)]
    assert kinds == ["light", "paper"]
