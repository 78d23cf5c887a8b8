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

import dataclasses
import hashlib
import json
import math
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from toolstudio.checkpoint import (
    KIND_TRAINING_STATE,
    CheckpointError,
    build_model,
    code_version,
    info_from_raw,
    load_model,
    now_iso,
    read_checkpoint,
    resolve_device,
    save_checkpoint,
    write_metadata_json,
)
from toolstudio.config import RigConfig
from toolstudio.data.shards import AnyDataset, data_name, open_dataset
from toolstudio.model import ToolNet, ToolNetConfig
from toolstudio.noise import ToolNoise
from toolstudio.training import distributed
from toolstudio.training.allocator import keep_freed_memory
from toolstudio.training.config import TrainConfig, TrainError, last_path, resolve_precision
from toolstudio.training.curve import curve_path, plot_training_curve
from toolstudio.training.data import (
    ExtraSamples,
    JoinedSplit,
    SplitArrays,
    TrainingDataError,
    split_by_tool,
    split_tools,
    without_tools,
)
from toolstudio.training.evaluation import no_change_loss, spread, validate
from toolstudio.training.stream import Prefetcher, open_split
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


def train_step(
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    batch: tuple[torch.Tensor, ...],
    precision: str,
) -> float:
    s, t, u, y = batch
    with torch.autocast(y.device.type, dtype=torch.bfloat16, enabled=precision == "bf16"):
        pred = model(s, t, u)
    loss = torch.nn.functional.mse_loss(pred.float(), y)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()
    return float(loss.detach())


def _rng_state(rng: np.random.Generator, device: torch.device) -> dict[str, Any]:
    state: dict[str, Any] = {
        "numpy": json.dumps(rng.bit_generator.state),
        "torch": torch.get_rng_state(),
    }
    if device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state(device)
    return state


def _set_rng_state(rng: np.random.Generator, state: dict[str, Any], device: torch.device) -> None:
    rng.bit_generator.state = json.loads(state["numpy"])
    torch.set_rng_state(state["torch"])
    if device.type == "cuda" and "cuda" in state:
        torch.cuda.set_rng_state(state["cuda"], device)


def _initial_weights(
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


def _load_resume(path: Path, ds_hash: str, cfg: TrainConfig) -> dict[str, Any]:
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
    free = {"epochs", "precision", "val_chamfer_samples"}
    diffs = [
        f"{f.name}: {getattr(saved, f.name)} != {getattr(cfg, f.name)}"
        for f in dataclasses.fields(TrainConfig)
        if f.name not in free and getattr(saved, f.name) != getattr(cfg, f.name)
    ]
    if diffs:
        raise TrainError(
            "cannot resume with other training settings (" + "; ".join(diffs) + "): "
            "use the saved ones, or start a new training without --resume"
        )
    return raw


def extra_hash(extra: SplitArrays) -> str:
    """What the extra samples are, for resuming only with the same ones."""
    h = hashlib.sha256()
    for a in (extra.s_initial, extra.target, extra.u, extra.tool_key, extra.tools):
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()[:16]


def _check_out(out: Path, resume: bool, overwrite: bool) -> None:
    if out.suffix != ".pt":
        raise TrainError(f"--out should be a .pt file, got {out}")
    if out.exists() and not (resume or overwrite):
        raise TrainError(
            f"{out} exists; pass --resume to continue its training, --force to replace it, "
            "or choose another --out"
        )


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
    _check_out(out, resume, overwrite)
    if ranks is not None and cfg.batch_size % ranks.world:
        raise TrainError(
            f"the batch of {cfg.batch_size} does not split evenly over {ranks.world} ranks; "
            "choose --batch divisible by the number of ranks"
        )
    dev = _device(device, ranks)
    keep_freed_memory()  # streamed and in-RAM training at the same speed (allocator.py)
    if threads:
        torch.set_num_threads(int(threads))
    backend = distributed.init(ranks, dev, ddp_timeout_s) if ranks is not None else None
    try:
        return _train(
            data,
            out,
            cfg,
            dev,
            ranks,
            backend,
            resume,
            progress and main,
            log,
            in_ram,
            read_ahead,
            experience,
            init,
        )
    except RuntimeError as exc:
        if ranks is not None and not isinstance(exc, TrainError):
            raise distributed.lost_contact(ranks, exc) from exc
        raise
    finally:
        if ranks is not None:
            distributed.close()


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
    main = ranks is None or ranks.is_main
    last = last_path(out)
    precision = resolve_precision(cfg.precision, dev)
    t_open = time.perf_counter()
    ds = open_dataset(data)
    ds_hash = ds.content_hash()
    raw_resume = _load_resume(last, ds_hash, cfg) if resume else None
    arch = ToolNetConfig(n_joints=ds.rig.arm.n_joints)
    start = _initial_weights(init, ds.rig, arch) if init and raw_resume is None else None
    tool_ids = ds.sample_tool_ids()
    train_tools, val_tools = split_by_tool(tool_ids, cfg.val_fraction, cfg.seed)
    train_idx = np.flatnonzero(np.isin(tool_ids, train_tools))
    val_idx = np.flatnonzero(np.isin(tool_ids, val_tools))
    if len(train_idx) < 2:
        raise TrainingDataError(f"{data}: only {len(train_idx)} training samples; collect more")
    cache = _open_cache(ds, cfg, ds_hash, in_ram, ranks, log)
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
    if raw_resume is not None:
        before = (raw_resume["metadata"].get("experience") or {}).get("content_hash")
        if before != (joined or {}).get("content_hash"):
            raise TrainError(
                f"cannot resume: {last} was trained with other --experience samples; give the "
                "same --experience files, or start a new training without --resume"
            )
    val_split = open_split(ds, val_idx, cache, cfg.c_blur, progress) if main else None
    changed_val = np.flatnonzero(ds.sample_changed()[val_idx])
    epoch_chamfer = spread(changed_val, cfg.val_chamfer_samples)
    baseline_mse = no_change_loss(val_split, cfg.c_blur) if val_split is not None else math.nan
    where = "in RAM" if cache is None else f"streamed from the file ({cache.path.name})"
    held = train_split.nbytes + (val_split.nbytes if val_split is not None else 0)
    log(
        f"{data_name(data)}: {len(ds)} samples, {ds.n_tools} tools → train {len(train_split)} samples "
        f"({len(train_tools)} tools), validation {len(val_idx)} ({len(val_tools)} tools, "
        f"{len(changed_val)} changed)"
        + ("" if joined is None else f", + {joined['samples']} experience samples")
        + f"; {where}, {held / 1e9:.2f} GB held, "
        f"ready in {time.perf_counter() - t_open:.1f} s; device {dev}, {precision}, "
        f"{torch.get_num_threads()} threads"
        + (f", {ranks.world} ranks ({backend})" if ranks is not None else "")
    )

    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed + 1)
    model = ToolNet(arch)
    init_output_bias(model, target_mean(train_split))
    started_from = None if raw_resume is None else raw_resume["metadata"].get("init")
    if start is not None:
        model, started_from = start
        log(f"starting from {init}'s weights ({started_from['sha256'][:12]}…)")
    history: dict[str, list] = {k: [] for k in HISTORY_KEYS}
    best_val, best_epoch, best_state = math.inf, -1, None
    start_epoch, wall_before = 0, 0.0
    optimizer_state = None
    if raw_resume is not None:
        info = info_from_raw(last, raw_resume)
        model = build_model(info, raw_resume["state_dict"])
        optimizer_state = raw_resume["optimizer"]
        meta = raw_resume["metadata"]
        history = {k: list(v) for k, v in meta["history"].items()}
        best_val, best_epoch = float(meta["best_val_loss"]), int(meta["best_epoch"])
        best_state = raw_resume["best_state_dict"]
        start_epoch = int(meta["epochs_done"])
        wall_before = float(meta.get("wall_time_s", 0.0))
        _set_rng_state(rng, raw_resume["rng"], dev)
        log(f"resuming {last} after epoch {start_epoch} (best val {best_val:.5f} at {best_epoch})")
    model = model.to(dev)
    stepped: torch.nn.Module = model
    if ranks is not None:
        model = distributed.sync_batchnorm(model, dev)
        stepped = distributed.wrap(model, ranks, dev)
    optimizer = make_optimizer(model, cfg.lr, dev)
    if optimizer_state is not None:
        optimizer.load_state_dict(optimizer_state)
    noise = ToolNoise(train_split.tools, cfg.noise_kind, cfg.c_add, cfg.c_del)

    def metadata(epochs_done: int, wall: float, validation: dict | None) -> dict[str, Any]:
        meta = {
            "dataset": {
                "path": data_name(data),
                "content_hash": ds_hash,
                "n_samples": len(ds),
                "n_tools": ds.n_tools,
                "collect": ds.header.get("collect"),
                "seed": ds.header.get("seed"),
            },
            "split": {
                "val_tool_ids": val_tools.tolist(),
                "train_samples": len(train_split),
                "experience_samples": 0 if joined is None else joined["samples"],
                "val_samples": len(val_idx),
                "val_changed_samples": len(changed_val),
            },
            "experience": joined,
            "init": started_from,
            "train_config": cfg.to_dict(),
            "epochs_done": epochs_done,
            "best_epoch": best_epoch,
            "best_val_loss": best_val if math.isfinite(best_val) else None,
            "no_change_val_loss": baseline_mse,
            "validation": validation or {},
            "history": history,
            "device": str(dev),
            "precision": precision,
            "threads": torch.get_num_threads(),
            "torch_version": torch.__version__,
            "code_version": code_version(),
            "date": now_iso(),
            "wall_time_s": wall,
            "best_checkpoint": out.name,
        }
        if ranks is not None:
            meta["distributed"] = {"world_size": ranks.world, "backend": backend}
        return meta

    n_train = len(train_split)
    bs = min(cfg.batch_size, n_train)
    if ranks is not None:
        bs -= bs % ranks.world
    steps = max(1, n_train // bs)
    share = ranks.slice(bs) if ranks is not None else slice(0, bs)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(
            total=(cfg.epochs - start_epoch) * steps * bs,
            unit="sample",
            unit_scale=True,
            file=sys.stderr,
            dynamic_ncols=True,
        )

    def jobs(perm: np.ndarray) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        """The epoch's batches in order: rows and noisy tools drawn for the global batch."""
        for step in range(steps):
            idx = perm[step * bs : (step + 1) * bs]
            t_noisy = noise(train_split.tool_key[idx], rng)
            yield idx[share], t_noisy[share]

    def read(job: tuple[np.ndarray, np.ndarray]) -> tuple[torch.Tensor, ...]:
        return train_split.batch(job[0], job[1], dev)

    prefetch = Prefetcher(read_ahead if cache is not None else 0)
    t0 = time.perf_counter()
    stepped.train()
    try:
        for epoch in range(start_epoch, cfg.epochs):
            total = 0.0
            batches = prefetch.map(read, jobs(rng.permutation(n_train)))
            for step, batch in enumerate(batches):
                loss = train_step(stepped, optimizer, batch, precision)
                total += loss
                if bar is not None:
                    bar.update(bs)
                    if step % 20 == 0:
                        bar.set_postfix_str(
                            f"epoch {epoch + 1}/{cfg.epochs} loss {loss:.5f} "
                            f"best val {best_val:.5f}"
                        )
            if ranks is not None:
                total = distributed.all_mean(total)
            wall = wall_before + time.perf_counter() - t0
            history["epoch"].append(epoch + 1)
            history["train_loss"].append(total / steps)
            if main:
                assert val_split is not None
                val_loss, report = validate(model, val_split, dev, epoch_chamfer, ds)
                history["val_loss"].append(val_loss)
                history["val_chamfer_model"].append(report.get("model_chamfer_mean"))
                history["val_chamfer_baseline"].append(report.get("baseline_chamfer_mean"))
                history["wall_s"].append(wall)
                if val_loss < best_val:
                    best_val, best_epoch = val_loss, epoch + 1
                    best_state = {
                        k: v.detach().cpu().clone() for k, v in model.state_dict().items()
                    }
                    save_checkpoint(
                        out, model, ds.rig, metadata(epoch + 1, wall, None), state_dict=best_state
                    )
                extra = {
                    "optimizer": optimizer.state_dict(),
                    "best_state_dict": best_state,
                    "rng": _rng_state(rng, dev),
                }
                save_checkpoint(
                    last,
                    model,
                    ds.rig,
                    metadata(epoch + 1, wall, None),
                    kind=KIND_TRAINING_STATE,
                    extra=extra,
                )
                line = f"train {total / steps:.5f}, val {val_loss:.5f}, best {best_val:.5f}"
                if bar is not None:
                    bar.set_postfix_str(f"epoch {epoch + 1}/{cfg.epochs} {line}")
                else:
                    log(f"epoch {epoch + 1}/{cfg.epochs}: {line}")
            if ranks is not None:
                distributed.barrier()  # the others wait while rank 0 validates and saves
    finally:
        prefetch.close()
        if bar is not None:
            bar.close()

    samples_per_s = (cfg.epochs - start_epoch) * steps * bs / max(time.perf_counter() - t0, 1e-9)
    if not main:
        return TrainResult(out, math.nan, -1, len(history["epoch"]), {}, {})
    assert best_state is not None and val_split is not None
    model.load_state_dict(best_state)
    _, validation = validate(model, val_split, dev, changed_val, ds)
    wall = wall_before + time.perf_counter() - t0
    meta = metadata(len(history["epoch"]), wall, validation)
    meta["samples_per_s"] = samples_per_s
    save_checkpoint(out, model, ds.rig, meta, state_dict=best_state)
    info = info_from_raw(out, read_checkpoint(out))
    write_metadata_json(out, info)
    plot_training_curve(meta, curve_path(out))
    if validation.get("n"):
        log(
            f"best epoch {best_epoch}: val MSE {best_val:.5f} (no-change {baseline_mse:.5f}); "
            f"changed val samples: chamfer {validation['model_chamfer_mean']:.1f} px vs no-change "
            f"{validation['baseline_chamfer_mean']:.1f} px, better on "
            f"{100 * validation['fraction_better_than_baseline']:.0f} %"
        )
    return TrainResult(out, best_val, best_epoch, len(history["epoch"]), validation, meta)
