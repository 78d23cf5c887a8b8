"""Training on a tiny dataset made by the real collector: it learns, splits by tool, resumes.

Also the pieces training relies on: the precomputed noise equals Algorithm 1, the light noise
keeps the wire in one piece, and predictions are binarised fairly for chamfer scoring.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy import ndimage

from toolstudio.checkpoint import load_model
from toolstudio.cli import main
from toolstudio.config import DEFAULT_RIG
from toolstudio.data.dataset import Dataset
from toolstudio.imaging import blur, chamfer
from toolstudio.model import ToolNet
from toolstudio.noise import ToolNoise, add_light_noise_to_tool, add_noise_to_tool
from toolstudio.rig.sim import render_object_image
from toolstudio.training import (
    TrainConfig,
    TrainError,
    binarize_prediction,
    evaluate_checkpoint,
    last_path,
    train,
)
from toolstudio.training.data import TrainingDataError, load_split, split_by_tool
from toolstudio.training.evaluation import predict
from toolstudio.training.loop import init_output_bias, target_mean
from toolstudio.wire import random_wire, rasterize

TINY = dict(batch_size=16, lr=1e-3, val_fraction=0.3, val_chamfer_samples=16, precision="fp32")


@pytest.fixture(scope="session")
def dataset(tmp_path_factory) -> Path:
    """24 tools × 4 kept moves × (1 + 1 sub-move) × 2 (mirror) = 384 samples, ≈ 2 s.

    Many tools and moves with few sub-moves each: fewer would let a tiny training memorise the
    training tools without learning anything that holds on unseen ones.
    """
    path = tmp_path_factory.mktemp("data") / "tiny.tsd"
    args = ["collect", "--out", str(path), "--tools", "24", "--workers", "1", "--seed", "3"]
    args += ["--c-changed", "3", "--c-unchanged", "1", "--c-seq", "1", "--no-progress"]
    assert main(args) == 0
    return path


@pytest.fixture(scope="session")
def trained(dataset, tmp_path_factory):
    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("model") / "toolnet.pt"
    result = train(dataset, out, TrainConfig(epochs=20, **TINY), device="cpu", progress=False)
    return out, result


def test_tiny_training_lowers_the_validation_loss(dataset, trained) -> None:
    _, result = trained
    ds = Dataset.open(dataset)
    ids = ds.sample_tool_ids()
    val_idx = np.flatnonzero(np.isin(ids, result.metadata["split"]["val_tool_ids"]))
    val = load_split(ds, val_idx, 0.2)
    torch.manual_seed(0)
    untrained = ToolNet()  # initialised as training does, so only learning can explain a gain
    init_output_bias(
        untrained,
        target_mean(
            load_split(
                ds, np.flatnonzero(~np.isin(ids, result.metadata["split"]["val_tool_ids"])), 0.2
            )
        ),
    )
    preds, sse = predict(untrained, val, np.arange(len(val)), torch.device("cpu"))
    assert result.best_val_loss < 0.85 * sse / preds.size
    losses = result.metadata["history"]["val_loss"]
    assert min(losses) == result.best_val_loss == losses[result.best_epoch - 1]


def test_checkpoint_carries_what_the_model_was_trained_on(dataset, trained) -> None:
    out, result = trained
    model, info = load_model(out, rig=DEFAULT_RIG)
    assert not model.training
    meta = info.metadata
    assert meta["dataset"]["content_hash"] == Dataset.open(dataset).content_hash()
    assert meta["dataset"]["path"] == str(dataset)
    assert meta["epochs_done"] == 20 and len(meta["history"]["train_loss"]) == 20
    assert info.train_config["noise"] == "paper" and info.train_config["c_add"] == 30
    assert meta["code_version"].startswith("0.") and meta["date"]
    v = info.validation
    assert v["n"] == meta["split"]["val_changed_samples"] > 0
    assert {"model_chamfer_mean", "baseline_chamfer_mean"} <= set(v)
    side = json.loads(out.with_suffix(".json").read_text())
    assert side["best_val_loss"] == pytest.approx(result.best_val_loss)
    assert out.with_name("toolnet.curve.png").stat().st_size > 1000
    assert last_path(out).is_file()


def test_figures_are_reproducible_from_the_checkpoint(dataset, trained) -> None:
    out, result = trained
    clean = evaluate_checkpoint(out, dataset)
    assert clean["val_loss"] == pytest.approx(result.best_val_loss, rel=1e-5)
    assert clean["model_chamfer_mean"] == pytest.approx(result.validation["model_chamfer_mean"])
    noisy = evaluate_checkpoint(out, dataset, noise="paper")
    assert noisy["n"] == clean["n"] and noisy["val_loss"] != clean["val_loss"]


def test_split_is_by_tool_and_a_mirror_stays_with_its_tool(dataset, trained) -> None:
    ds = Dataset.open(dataset)
    ids, mirrored = ds.sample_tool_ids(), ds.sample_mirrored()
    train_tools, val_tools = split_by_tool(ids, 0.3, 0)
    assert set(train_tools).isdisjoint(val_tools)
    assert set(train_tools) | set(val_tools) == set(range(ds.n_tools))
    assert len(val_tools) == 7  # 30 % of 24 tools
    in_val = np.isin(ids, val_tools)
    assert mirrored[in_val].any() and (~mirrored[in_val]).any()
    # what training recorded is that split, and its tool images never met the validation ones
    _, result = trained
    assert result.metadata["split"]["val_tool_ids"] == val_tools.tolist()
    train_arr = load_split(ds, np.flatnonzero(~in_val), 0.2)
    val_arr = load_split(ds, np.flatnonzero(in_val), 0.2)
    shared = {t.tobytes() for t in train_arr.tools} & {t.tobytes() for t in val_arr.tools}
    assert not shared
    with pytest.raises(TrainingDataError, match="at least 2"):
        split_by_tool(np.zeros(10, np.int64), 0.2, 0)


def test_resume_continues_where_training_stopped(dataset, tmp_path) -> None:
    torch.set_num_threads(1)
    cfg2, cfg3 = TrainConfig(epochs=2, **TINY), TrainConfig(epochs=3, **TINY)
    straight = train(dataset, tmp_path / "a.pt", cfg3, device="cpu", progress=False)
    first = train(dataset, tmp_path / "b.pt", cfg2, device="cpu", progress=False)
    resumed = train(dataset, tmp_path / "b.pt", cfg3, device="cpu", progress=False, resume=True)
    h0, h1 = first.metadata["history"], resumed.metadata["history"]
    assert h1["epoch"] == [1, 2, 3] and h1["val_loss"][:2] == h0["val_loss"]
    # same optimiser state, RNG and data order: as if it had never stopped
    np.testing.assert_allclose(h1["val_loss"], straight.metadata["history"]["val_loss"], rtol=1e-5)


def test_init_starts_from_a_trained_models_weights_and_says_so(dataset, trained, tmp_path) -> None:
    """Fine-tuning: --init's weights are the start (lr ≈ 0 leaves them), not random ones."""
    torch.set_num_threads(1)
    src, src_result = trained
    cfg = TrainConfig(epochs=1, **{**TINY, "lr": 1e-12})
    tuned = train(dataset, tmp_path / "ft.pt", cfg, device="cpu", progress=False, init=src)
    fresh = train(dataset, tmp_path / "fresh.pt", cfg, device="cpu", progress=False)
    a, b, c = (
        load_model(p)[0].state_dict() for p in (src, tmp_path / "ft.pt", tmp_path / "fresh.pt")
    )
    weights = [k for k in a if k.endswith("weight")]
    for k in weights:
        torch.testing.assert_close(b[k], a[k], atol=1e-8, rtol=0)
    assert any(not torch.allclose(c[k], a[k]) for k in weights)
    # a trained start validates like the trained model, a random one does not
    assert tuned.best_val_loss == pytest.approx(src_result.best_val_loss, rel=0.05)
    assert tuned.best_val_loss < 0.8 * fresh.best_val_loss
    init = tuned.metadata["init"]
    assert init["path"] == str(src) and len(init["sha256"]) == 64
    assert init["epochs_done"] == src_result.metadata["epochs_done"]
    assert fresh.metadata["init"] is None


def test_init_refuses_another_architecture_and_the_cli_refuses_init_with_resume(
    dataset, trained, tmp_path, capsys
) -> None:
    from toolstudio.checkpoint import save_checkpoint
    from toolstudio.model import ToolNetConfig

    src, _ = trained
    odd = save_checkpoint(
        tmp_path / "odd.pt", ToolNet(ToolNetConfig(n_joints=2, latent=64)), DEFAULT_RIG, {}
    )
    with pytest.raises(TrainError, match="architecture"):
        train(dataset, tmp_path / "x.pt", TrainConfig(epochs=1, **TINY), progress=False, init=odd)
    args = ["train", "--data", str(dataset), "--out", str(tmp_path / "y.pt"), "--init", str(src)]
    assert main([*args, "--resume"]) == 2
    assert "--init and --resume" in capsys.readouterr().err
    assert main([*args[:-1], str(tmp_path / "none.pt")]) == 2
    assert "--init" in capsys.readouterr().err and not (tmp_path / "y.pt").exists()


def test_what_training_refuses(dataset, trained, tmp_path) -> None:
    out, _ = trained
    with pytest.raises(TrainError, match=r"exists; pass --resume.*--force"):
        train(dataset, out, TrainConfig(epochs=1, **TINY), progress=False)
    with pytest.raises(TrainError, match="nothing to resume"):
        train(dataset, tmp_path / "new.pt", TrainConfig(epochs=1, **TINY), resume=True)
    with pytest.raises(TrainError, match=r"other training settings \(noise: paper != light"):
        train(dataset, out, TrainConfig(epochs=21, noise="light", **TINY), resume=True)
    with pytest.raises(TrainError, match="unknown noise"):
        TrainConfig(noise="heavy")


def test_cli_trains_light_noise_and_reports_bad_input(dataset, tmp_path, capsys) -> None:
    out = tmp_path / "light.pt"
    args = ["train", "--data", str(dataset), "--out", str(out), "--epochs", "1", "--batch", "16"]
    assert main([*args, "--noise", "light", "--threads", "1", "--device", "cpu", "--quiet"]) == 0
    _, info = load_model(out)
    assert info.noise == "light" and info.train_config["c_add"] == 5
    assert main(args) == 2
    assert "exists; pass --resume" in capsys.readouterr().err
    missing = ["train", "--data", str(tmp_path / "none.tsd"), "--out", str(tmp_path / "x.pt")]
    assert main(missing) == 2
    assert "none.tsd" in capsys.readouterr().err
    if not torch.cuda.is_available():
        assert main([*args, "--force", "--device", "cuda"]) == 2
        assert "no CUDA GPU" in capsys.readouterr().err


# -- the pieces ----------------------------------------------------------------------------------
def tools(n: int = 40) -> np.ndarray:
    rng = np.random.default_rng(7)
    return np.stack([rasterize(random_wire(rng, DEFAULT_RIG), DEFAULT_RIG) for _ in range(n)])


def n_parts(img: np.ndarray) -> int:
    return ndimage.label(img, structure=np.ones((3, 3)))[1]


def test_precomputed_noise_is_algorithm_1_pixel_for_pixel() -> None:
    t = tools()
    index = np.random.default_rng(0).integers(0, len(t), 64)
    fast = ToolNoise(t, "paper", 30, 30)(index, np.random.default_rng(5))
    assert np.array_equal(fast, add_noise_to_tool(t[index], np.random.default_rng(5), 30, 30))


def test_light_noise_keeps_one_stroke_and_changes_few_pixels() -> None:
    t = tools()
    assert all(n_parts(x) == 1 for x in t)
    rng = np.random.default_rng(1)
    for _ in range(3):
        noisy = add_light_noise_to_tool(t, rng, 5, 5)
        assert all(n_parts(x) == 1 for x in noisy)
        changed = (noisy != t).sum(axis=(1, 2))
        assert changed.max() <= 10 and changed.mean() > 8
    # the paper's noise, by contrast, cuts most of these wires
    paper = add_noise_to_tool(t, rng, 30, 30)
    assert np.mean([n_parts(x) > 1 for x in paper]) > 0.5


def test_binarize_prediction_keeps_the_object_size() -> None:
    s = render_object_image(DEFAULT_RIG, (0.05, 0.35))
    target = blur(s)  # a perfect prediction of the blurred target
    assert chamfer(binarize_prediction(target, s), s) == 0.0
    assert chamfer((target >= 0.5).astype(np.uint8), s) > 50  # the fattening it avoids
    moved = render_object_image(DEFAULT_RIG, (0.0, 0.30))
    pred = torch.from_numpy(np.stack([blur(moved), np.full_like(target, 0.3)]))
    out = binarize_prediction(pred, np.stack([s, s]))
    assert out[0].sum() == s.sum() and chamfer(out[0], moved) == 0.0
    assert out[1].sum() == 0  # nothing ≥ 0.5: no object is invented
    assert binarize_prediction(target, k=3).sum() == 3
