"""Training Tool-Net (paper, "Training Phase of Tool-Net"): noisy t, blurred s_final, MSE.

As in the paper: every time a sample is drawn its tool image gets fresh AddNoiseToTool noise
(Algorithm 1, C_add^noise = C_del^noise = 30), the target is s'_final = blur(s_final, C_blur),
the loss is the MSE of f(s_initial, t', u) against it, batches of C_batch^train = 100, C_epoch
epochs, and the model kept is the one with the lowest validation loss. The choices where the
paper is silent are listed in `toolstudio.training.config`; the loop's own:
- the last incomplete batch of an epoch is dropped (BatchNorm on a batch of 1 is undefined);
- the output layer's bias starts at the logit of the targets' mean brightness (≈ 0.03) rather
  than 0 (Sigmoid 0.5 everywhere): otherwise the first thousand steps only learn that the table
  is mostly empty (`init_output_bias`).

The steps, in `_train`'s order: open the dataset and its splits (`_open_data`), start the
model from scratch, `--init` or `--resume` (`_start`, `training.start`), the epochs
(`training.epochs`), the final validation of the best model and its files (`_finish`).

Samples are streamed from the dataset file by default (`toolstudio.training.stream`: memory
stays at indices and tools, whatever the dataset's size) or held in RAM (`in_ram=True`); both
give the same batches. Under torchrun or `--ddp N` each rank trains on its slice of every global
batch (`toolstudio.training.distributed`) and rank 0 writes the files.

Extra samples (`experience`: the moves `optimize --experience` executed) join the training split
only (`training.data.JoinedSplit`); validation stays on the dataset's unseen tools.

A "training-state" checkpoint (`x.last.pt` beside `x.pt`) is written after every epoch; `resume`
continues from it with the same optimiser, RNG and history (more epochs may be asked for).
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from toolstudio.checkpoint import (
    build_model,
    info_from_raw,
    read_checkpoint,
    resolve_device,
    save_checkpoint,
    write_metadata_json,
)
from toolstudio.data.shards import AnyDataset, data_name, open_dataset
from toolstudio.model import ToolNet, ToolNetConfig
from toolstudio.noise import ToolNoise
from toolstudio.training import distributed
from toolstudio.training.allocator import keep_freed_memory
from toolstudio.training.config import TrainConfig, TrainError, resolve_precision
from toolstudio.training.curve import curve_path, plot_training_curve
from toolstudio.training.data import (
    ExtraSamples,
    JoinedSplit,
    TrainingDataError,
    split_by_tool,
    split_tools,
    without_tools,
)
from toolstudio.training.epochs import (
    Batches,
    Learner,
    Opened,
    Record,
    Run,
    metadata,
    progress_bar,
    run_epochs,
)
from toolstudio.training.evaluation import no_change_loss, spread, validate
from toolstudio.training.start import (
    check_out,
    check_resumed_experience,
    extra_hash,
    initial_weights,
    load_resume,
    set_rng_state,
)
from toolstudio.training.stream import open_split
from toolstudio.training.targets import TargetCache

HISTORY_KEYS = (
    "epoch",
    "train_loss",
    "val_loss",
    "val_chamfer_model",
    "val_chamfer_baseline",
    "wall_s",
)
READ_AHEAD = 2  # batches prepared on threads while a step runs (streamed data)


@dataclass
class TrainResult:
    checkpoint: Path
    best_val_loss: float
    best_epoch: int
    epochs_done: int
    validation: dict[str, Any]
    metadata: dict[str, Any]


def init_output_bias(model: ToolNet, target_mean: float) -> None:
    """Start the last deconvolution's bias at logit(target_mean): predictions begin at the data's
    mean brightness instead of 0.5 everywhere (see the module docstring)."""
    last = [m for m in model.deconv if isinstance(m, torch.nn.ConvTranspose2d)][-1]
    p = min(max(float(target_mean), 1e-3), 0.5)
    if last.bias is None:  # a ToolNet's deconvolutions always carry one
        raise ValueError("the last deconvolution has no bias to start")
    with torch.no_grad():
        last.bias.fill_(math.log(p / (1 - p)))


def target_mean(split: Any, n: int = 4096) -> float:
    """Mean target brightness over ≈ n evenly spaced samples of a split."""
    if not len(split):
        return 0.5
    rows = np.arange(0, len(split), max(1, len(split) // n))
    return float(split.take(rows)[1].astype(np.float32).mean())


def make_optimizer(
    model: torch.nn.Module, lr: float, device: torch.device
) -> torch.optim.Optimizer:
    """Adam; the fused kernel where this torch has it (≈10 % faster steps on CPU)."""
    try:
        return torch.optim.Adam(model.parameters(), lr=lr, fused=True)
    except (RuntimeError, TypeError):
        return torch.optim.Adam(model.parameters(), lr=lr)


def _device(device: str | torch.device, ranks: distributed.Ranks | None) -> torch.device:
    dev = resolve_device(device)
    if ranks is not None and dev.type == "cuda" and dev.index is None:
        dev = torch.device("cuda", ranks.local_rank)
        torch.cuda.set_device(dev)
    return dev


def _open_cache(
    ds: AnyDataset, cfg: TrainConfig, ds_hash: str, in_ram: bool, ranks, log
) -> TargetCache | None:
    """The target cache, built by rank 0 alone (the others wait, then open it)."""
    if in_ram:
        return None
    if ranks is None or ranks.is_main:
        cache = TargetCache.open(ds, cfg.c_blur, ds_hash, log=log)
    if ranks is not None:
        distributed.barrier()
        if not ranks.is_main:
            cache = TargetCache.open(ds, cfg.c_blur, ds_hash, log=log)
    return cache


def train(
    data: str | Path | list[str | Path],
    out: str | Path,
    cfg: TrainConfig | None = None,
    *,
    device: str | torch.device = "auto",
    threads: int | None = None,
    resume: bool = False,
    overwrite: bool = False,
    progress: bool = True,
    log: Callable[[str], None] | None = None,
    in_ram: bool = False,
    read_ahead: int = READ_AHEAD,
    ddp_timeout_s: float = distributed.DEFAULT_TIMEOUT_S,
    experience: ExtraSamples | None = None,
    init: str | Path | None = None,
) -> TrainResult:
    """Train on the dataset `data` (a file, or a list of shard files), keep the best model
    (lowest validation MSE) at `out`.

    `init` starts from a checkpoint's weights instead of random ones (its architecture, and the
    rig the dataset was collected on, must match): fine-tuning a trained model on new data costs
    a few epochs instead of a training from scratch. Its BatchNorm statistics are the start too.

    Writes `out` (the best model, after each improvement and at the end with the full
    validation figures), `out.json` (its metadata), `x.last.pt` (resumable state, each epoch)
    and `x.curve.png`. Refuses to replace an existing `out` unless `overwrite` or `resume`.
    Under torchrun (WORLD_SIZE > 1 in the environment) it is one rank of a DDP run.
    """
    cfg = cfg or TrainConfig()
    ranks = distributed.from_env()
    main = ranks is None or ranks.is_main
    say = log or (lambda msg: print(msg, file=sys.stderr))
    log = say if main else (lambda msg: None)
    out = Path(out)
    check_out(out, resume, overwrite)
    _check_ranks(cfg, ranks)
    dev = _device(device, ranks)
    keep_freed_memory()  # streamed and in-RAM training at the same speed (allocator.py)
    if threads:
        torch.set_num_threads(int(threads))
    backend = distributed.init(ranks, dev, ddp_timeout_s) if ranks is not None else None
    try:
        return _train(
            data, out, cfg, dev, ranks, backend, resume, progress and main, log, in_ram,
            read_ahead, experience, init,
        )  # fmt: skip
    except RuntimeError as exc:
        if ranks is not None and not isinstance(exc, TrainError):
            raise distributed.lost_contact(ranks, exc) from exc
        raise
    finally:
        if ranks is not None:
            distributed.close()


def _check_ranks(cfg: TrainConfig, ranks: distributed.Ranks | None) -> None:
    if ranks is not None and cfg.batch_size % ranks.world:
        raise TrainError(
            f"the batch of {cfg.batch_size} does not split evenly over {ranks.world} ranks; "
            "choose --batch divisible by the number of ranks"
        )


def _train(
    data: str | Path | list[str | Path],
    out: Path,
    cfg: TrainConfig,
    dev: torch.device,
    ranks: distributed.Ranks | None,
    backend: str | None,
    resume: bool,
    progress: bool,
    log: Callable[[str], None],
    in_ram: bool,
    read_ahead: int,
    experience: ExtraSamples | None,
    init: str | Path | None,
) -> TrainResult:
    """The training, step by step; `--init` and `--resume` are checked before anything is
    written (the target cache included)."""
    run = Run(data, out, cfg, dev, ranks, backend, resolve_precision(cfg.precision, dev), log)
    t_open = time.perf_counter()
    ds = open_dataset(data)
    ds_hash = ds.content_hash()
    raw_resume = load_resume(run.last, ds_hash, cfg) if resume else None
    arch = ToolNetConfig(n_joints=ds.rig.arm.n_joints)
    start = initial_weights(init, ds.rig, arch) if init and raw_resume is None else None
    opened = _open_data(run, ds, ds_hash, in_ram, progress, experience, raw_resume)
    _log_opened(run, opened, time.perf_counter() - t_open)
    learner, record = _start(run, arch, opened, start, init, raw_resume)
    batches = Batches.plan(len(opened.train_split), cfg, ranks)
    bar = progress_bar(cfg, record.start_epoch, batches) if progress else None
    t0 = run_epochs(run, opened, learner, record, batches, read_ahead, bar)
    samples = (cfg.epochs - record.start_epoch) * batches.steps * batches.size
    samples_per_s = samples / max(time.perf_counter() - t0, 1e-9)
    if not run.main:
        return TrainResult(out, math.nan, -1, len(record.history["epoch"]), {}, {})
    return _finish(run, opened, learner.model, record, t0, samples_per_s)


def _open_data(
    run: Run,
    ds: AnyDataset,
    ds_hash: str,
    in_ram: bool,
    progress: bool,
    experience: ExtraSamples | None,
    raw_resume: dict[str, Any] | None,
) -> Opened:
    """Split the dataset by tool, open both splits (streamed or in RAM), join the extra samples."""
    cfg = run.cfg
    tool_ids = ds.sample_tool_ids()
    train_tools, val_tools = split_by_tool(tool_ids, cfg.val_fraction, cfg.seed)
    train_idx = np.flatnonzero(np.isin(tool_ids, train_tools))
    val_idx = np.flatnonzero(np.isin(tool_ids, val_tools))
    if len(train_idx) < 2:
        raise TrainingDataError(f"{run.data}: only {len(train_idx)} training samples; collect more")
    cache = _open_cache(ds, cfg, ds_hash, in_ram, run.ranks, run.log)
    train_split: Any = open_split(ds, train_idx, cache, cfg.c_blur, progress)
    joined = None
    if experience is not None:
        kept, dropped = without_tools(experience.arrays, split_tools(ds, val_idx))
        joined = {
            **experience.source,
            "samples": len(kept),
            "dropped_validation_tool_samples": dropped,
            "content_hash": extra_hash(kept),
        }
        if len(kept):
            train_split = JoinedSplit(train_split, kept)
    check_resumed_experience(run.last, raw_resume, joined)
    val_split = open_split(ds, val_idx, cache, cfg.c_blur, progress) if run.main else None
    changed_val = np.flatnonzero(ds.sample_changed()[val_idx])
    baseline_mse = no_change_loss(val_split, cfg.c_blur) if val_split is not None else math.nan
    epoch_chamfer = spread(changed_val, cfg.val_chamfer_samples)
    return Opened(
        ds, ds_hash, train_tools, val_tools, val_idx, changed_val, epoch_chamfer, cache,
        train_split, val_split, joined, baseline_mse,
    )  # fmt: skip


def _log_opened(run: Run, opened: Opened, ready_s: float) -> None:
    ds, cache, joined = opened.ds, opened.cache, opened.joined
    train_split, val_split = opened.train_split, opened.val_split
    where = "in RAM" if cache is None else f"streamed from the file ({cache.path.name})"
    held = train_split.nbytes + (val_split.nbytes if val_split is not None else 0)
    run.log(
        f"{data_name(run.data)}: {len(ds)} samples, {ds.n_tools} tools → train "
        f"{len(train_split)} samples ({len(opened.train_tools)} tools), validation "
        f"{len(opened.val_idx)} ({len(opened.val_tools)} tools, {len(opened.changed_val)} changed)"
        + ("" if joined is None else f", + {joined['samples']} experience samples")
        + f"; {where}, {held / 1e9:.2f} GB held, "
        f"ready in {ready_s:.1f} s; device {run.dev}, {run.precision}, "
        f"{torch.get_num_threads()} threads"
        + (f", {run.ranks.world} ranks ({run.backend})" if run.ranks is not None else "")
    )


def _start(
    run: Run,
    arch: ToolNetConfig,
    opened: Opened,
    start: tuple[ToolNet, dict[str, Any]] | None,
    init: str | Path | None,
    raw_resume: dict[str, Any] | None,
) -> tuple[Learner, Record]:
    """The model at its first step: fresh (seeded), `--init`'s weights, or the resumed state."""
    cfg = run.cfg
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed + 1)
    model = ToolNet(arch)
    init_output_bias(model, target_mean(opened.train_split))
    record = Record(history={k: [] for k in HISTORY_KEYS})
    if raw_resume is not None:
        record.started_from = raw_resume["metadata"].get("init")
    if start is not None:
        model, record.started_from = start
        run.log(f"starting from {init}'s weights ({record.started_from['sha256'][:12]}…)")
    optimizer_state = None
    if raw_resume is not None:
        model, optimizer_state = _resume(run, raw_resume, rng, record)
    model = model.to(run.dev)
    stepped: torch.nn.Module = model
    if run.ranks is not None:
        model = distributed.sync_batchnorm(model, run.dev)
        stepped = distributed.wrap(model, run.ranks, run.dev)
    optimizer = make_optimizer(model, cfg.lr, run.dev)
    if optimizer_state is not None:
        optimizer.load_state_dict(optimizer_state)
    noise = ToolNoise(opened.train_split.tools, cfg.noise_kind, cfg.c_add, cfg.c_del)
    return Learner(model, stepped, optimizer, rng, noise), record


def _resume(
    run: Run, raw: dict[str, Any], rng: np.random.Generator, record: Record
) -> tuple[ToolNet, dict[str, Any]]:
    """Restore `record` and `rng` from a training state; its model and optimiser state."""
    info = info_from_raw(run.last, raw)
    meta = raw["metadata"]
    record.history = {k: list(v) for k, v in meta["history"].items()}
    record.best_val, record.best_epoch = float(meta["best_val_loss"]), int(meta["best_epoch"])
    record.best_state = raw["best_state_dict"]
    record.start_epoch = int(meta["epochs_done"])
    record.wall_before = float(meta.get("wall_time_s", 0.0))
    set_rng_state(rng, raw["rng"], run.dev)
    run.log(
        f"resuming {run.last} after epoch {record.start_epoch} "
        f"(best val {record.best_val:.5f} at {record.best_epoch})"
    )
    return build_model(info, raw["state_dict"]), raw["optimizer"]


def _finish(
    run: Run,
    opened: Opened,
    model: ToolNet,
    record: Record,
    t0: float,
    samples_per_s: float,
) -> TrainResult:
    """The best model validated on every changed sample, written with its metadata and curve."""
    assert record.best_state is not None and opened.val_split is not None
    model.load_state_dict(record.best_state)
    _, validation = validate(model, opened.val_split, run.dev, opened.changed_val, opened.ds)
    wall = record.wall_before + time.perf_counter() - t0
    meta = metadata(run, opened, record, len(record.history["epoch"]), wall, validation)
    meta["samples_per_s"] = samples_per_s
    save_checkpoint(run.out, model, opened.ds.rig, meta, state_dict=record.best_state)
    info = info_from_raw(run.out, read_checkpoint(run.out))
    write_metadata_json(run.out, info)
    plot_training_curve(meta, curve_path(run.out))
    if validation.get("n"):
        run.log(
            f"best epoch {record.best_epoch}: val MSE {record.best_val:.5f} (no-change "
            f"{opened.baseline_mse:.5f}); changed val samples: chamfer "
            f"{validation['model_chamfer_mean']:.1f} px vs no-change "
            f"{validation['baseline_chamfer_mean']:.1f} px, better on "
            f"{100 * validation['fraction_better_than_baseline']:.0f} %"
        )
    return TrainResult(
        run.out, record.best_val, record.best_epoch, len(record.history["epoch"]), validation, meta
    )
