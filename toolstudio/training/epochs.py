"""The epochs of one training: batches drawn, steps taken, then validation and checkpoints.

`loop._train` opens the data (`Opened`) and starts the model (`Learner`, `Record`) for a `Run`;
`run_epochs` takes it from `Record.start_epoch` to the last epoch. After each epoch rank 0
validates, keeps the best model at `out` and the resumable state at `x.last.pt`; the other ranks
wait at the barrier meanwhile.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from toolstudio.checkpoint import KIND_TRAINING_STATE, code_version, now_iso, save_checkpoint
from toolstudio.data.shards import AnyDataset, data_name
from toolstudio.model import ToolNet
from toolstudio.noise import ToolNoise
from toolstudio.training import distributed
from toolstudio.training.config import TrainConfig, last_path
from toolstudio.training.evaluation import validate
from toolstudio.training.start import rng_state
from toolstudio.training.stream import Prefetcher
from toolstudio.training.targets import TargetCache

Job = tuple[np.ndarray, np.ndarray]  # a batch's rows and their noisy tools


@dataclass(frozen=True)
class Run:
    """What one training is fixed to, the same every epoch: its data, its output, how it runs."""

    data: str | Path | list[str | Path]
    out: Path
    cfg: TrainConfig
    dev: torch.device
    ranks: distributed.Ranks | None
    backend: str | None
    precision: str
    log: Callable[[str], None]

    @property
    def main(self) -> bool:
        """Whether this process validates and writes the files (rank 0, or the only one)."""
        return self.ranks is None or self.ranks.is_main

    @property
    def last(self) -> Path:
        return last_path(self.out)


@dataclass(frozen=True)
class Opened:
    """The dataset as this training reads it: split by tool, extra samples joined to training."""

    ds: AnyDataset
    ds_hash: str
    train_tools: np.ndarray
    val_tools: np.ndarray
    val_idx: np.ndarray
    changed_val: np.ndarray  # validation samples whose object moved
    epoch_chamfer: np.ndarray  # the subset of those scored by chamfer after every epoch
    cache: TargetCache | None  # None: the samples are in RAM
    train_split: Any
    val_split: Any  # None on ranks other than 0
    joined: dict[str, Any] | None  # what the extra samples are
    baseline_mse: float  # the validation loss of predicting no change


@dataclass
class Learner:
    """What takes the steps: the model (and its DDP wrapper), the optimiser, the noise's RNG."""

    model: ToolNet
    stepped: torch.nn.Module  # the model, or its DDP wrapper under several ranks
    optimizer: torch.optim.Optimizer
    rng: np.random.Generator
    noise: ToolNoise


@dataclass
class Record:
    """What the epochs so far have made: saved after each, restored by --resume."""

    history: dict[str, list]
    best_val: float = math.inf
    best_epoch: int = -1
    best_state: dict[str, torch.Tensor] | None = None
    start_epoch: int = 0
    wall_before: float = 0.0  # seconds spent before a resume
    started_from: dict[str, Any] | None = None  # the --init checkpoint, if any


@dataclass(frozen=True)
class Batches:
    """How an epoch is cut: `steps` global batches of `size` rows, this rank's `share` of each."""

    size: int
    steps: int
    share: slice

    @classmethod
    def plan(cls, n_train: int, cfg: TrainConfig, ranks: distributed.Ranks | None) -> Batches:
        size = min(cfg.batch_size, n_train)
        if ranks is not None:
            size -= size % ranks.world
        share = ranks.slice(size) if ranks is not None else slice(0, size)
        return cls(size, max(1, n_train // size), share)

    def jobs(self, perm: np.ndarray, split: Any, learner: Learner) -> Iterator[Job]:
        """The epoch's batches in order: rows and noisy tools drawn for the global batch."""
        for step in range(self.steps):
            idx = perm[step * self.size : (step + 1) * self.size]
            t_noisy = learner.noise(split.tool_key[idx], learner.rng)
            yield idx[self.share], t_noisy[self.share]


def metadata(
    run: Run, opened: Opened, record: Record, epochs_done: int, wall: float, validation: dict | None
) -> dict[str, Any]:
    """The checkpoint's metadata: what it was trained on, how, and how far it got."""
    ds = opened.ds
    meta = {
        "dataset": {
            "path": data_name(run.data),
            "content_hash": opened.ds_hash,
            "n_samples": len(ds),
            "n_tools": ds.n_tools,
            "collect": ds.header.get("collect"),
            "seed": ds.header.get("seed"),
        },
        "split": {
            "val_tool_ids": opened.val_tools.tolist(),
            "train_samples": len(opened.train_split),
            "experience_samples": 0 if opened.joined is None else opened.joined["samples"],
            "val_samples": len(opened.val_idx),
            "val_changed_samples": len(opened.changed_val),
        },
        "experience": opened.joined,
        "init": record.started_from,
        "train_config": run.cfg.to_dict(),
        "epochs_done": epochs_done,
        "best_epoch": record.best_epoch,
        "best_val_loss": record.best_val if math.isfinite(record.best_val) else None,
        "no_change_val_loss": opened.baseline_mse,
        "validation": validation or {},
        "history": record.history,
        "device": str(run.dev),
        "precision": run.precision,
        "threads": torch.get_num_threads(),
        "torch_version": torch.__version__,
        "code_version": code_version(),
        "date": now_iso(),
        "wall_time_s": wall,
        "best_checkpoint": run.out.name,
    }
    if run.ranks is not None:
        meta["distributed"] = {"world_size": run.ranks.world, "backend": run.backend}
    return meta


def train_step(
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    batch: tuple[torch.Tensor, ...],
    precision: str,
) -> torch.Tensor:
    """Forward, MSE, backward, Adam; the detached loss as a tensor.

    The loss is not read here: `.item()` every step makes a GPU wait for each step before the
    next batch is queued; the loop sums the tensors and reads them when it reports.
    """
    s, t, u, y = batch
    with torch.autocast(y.device.type, dtype=torch.bfloat16, enabled=precision == "bf16"):
        pred = model(s, t, u)
    loss = torch.nn.functional.mse_loss(pred.float(), y)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()
    return loss.detach()


class Stepper:
    """`train_step` on one model and optimiser, its forward optionally `torch.compile`d.

    Compiling is a lever to measure, not a default: on the 2-core CPU it measured slower than
    eager (docs/model.md) and costs ≈ 30 s before the first step. Where this torch cannot
    compile (no compiler, an unsupported platform), the first step says why and the steps run
    eagerly; the numbers are the same within float rounding (tests/test_training_step.py).
    """

    def __init__(
        self,
        model: torch.nn.Module,
        optimizer: torch.optim.Optimizer,
        precision: str,
        compile: bool = False,
        log: Callable[[str], None] | None = None,
        backend: Any = "inductor",
    ) -> None:
        self.model, self.optimizer, self.precision = model, optimizer, precision
        self.log = log or (lambda msg: print(msg, file=sys.stderr))
        net = torch.compile(model, backend=backend) if compile else model
        self._net: torch.nn.Module = net  # type: ignore[assignment]
        self.compiled = compile  # False again after a fallback
        self._untried = compile

    def step(self, batch: tuple[torch.Tensor, ...]) -> torch.Tensor:
        if not self._untried:
            return train_step(self._net, self.optimizer, batch, self.precision)
        self._untried = False  # compilation happens in the first step, and only there
        try:
            return train_step(self._net, self.optimizer, batch, self.precision)
        except Exception as exc:  # any compiler's failure; a real error recurs eagerly below
            self.log(f"torch.compile failed ({type(exc).__name__}: {exc!s:.120}); eager steps")
            self._net, self.compiled = self.model, False
            return train_step(self._net, self.optimizer, batch, self.precision)


def run_epochs(
    run: Run,
    opened: Opened,
    learner: Learner,
    record: Record,
    batches: Batches,
    read_ahead: int,
    bar: Any,
) -> float:
    """Train from `record.start_epoch` to the last epoch; the `perf_counter` it started at."""
    split = opened.train_split

    def read(job: Job) -> tuple[torch.Tensor, ...]:
        return split.batch(job[0], job[1], run.dev)

    prefetch = Prefetcher(read_ahead if opened.cache is not None else 0)
    t0 = time.perf_counter()
    learner.stepped.train()
    try:
        for epoch in range(record.start_epoch, run.cfg.epochs):
            perm = learner.rng.permutation(len(split))
            steps = prefetch.map(read, batches.jobs(perm, split, learner))
            label = f"epoch {epoch + 1}/{run.cfg.epochs}"
            total = _epoch(run, learner, steps, batches.size, label, record, bar)
            if run.ranks is not None:
                total = distributed.all_mean(total)
            wall = record.wall_before + time.perf_counter() - t0
            record.history["epoch"].append(epoch + 1)
            record.history["train_loss"].append(total / batches.steps)
            if run.main:
                _after_epoch(run, opened, learner, record, epoch + 1, wall, bar)
            if run.ranks is not None:
                distributed.barrier()  # the others wait while rank 0 validates and saves
    finally:
        prefetch.close()
        if bar is not None:
            bar.close()
    return t0


def progress_bar(cfg: TrainConfig, start_epoch: int, batches: Batches) -> Any:
    from tqdm import tqdm

    return tqdm(
        total=(cfg.epochs - start_epoch) * batches.steps * batches.size,
        unit="sample",
        unit_scale=True,
        file=sys.stderr,
        dynamic_ncols=True,
    )


def _epoch(
    run: Run,
    learner: Learner,
    steps: Iterable[tuple[torch.Tensor, ...]],
    size: int,
    epoch: str,
    record: Record,
    bar: Any,
) -> float:
    """One pass over the training split; the sum of its batches' losses."""
    stepper = Stepper(learner.stepped, learner.optimizer, run.precision)
    losses: list[torch.Tensor] = []
    for step, batch in enumerate(steps):
        losses.append(stepper.step(batch))
        if bar is not None:
            bar.update(size)
            if step % 20 == 0:  # the only per-step read of a loss, for the bar
                loss = float(losses[-1])
                bar.set_postfix_str(f"{epoch} loss {loss:.5f} best val {record.best_val:.5f}")
    return float(torch.stack(losses).double().sum()) if losses else 0.0


def _after_epoch(
    run: Run, opened: Opened, learner: Learner, record: Record, done: int, wall: float, bar: Any
) -> None:
    """Validate; keep the model at `out` if it is the best yet, the training state at last."""
    assert opened.val_split is not None
    model, history = learner.model, record.history
    val_loss, report = validate(model, opened.val_split, run.dev, opened.epoch_chamfer, opened.ds)
    history["val_loss"].append(val_loss)
    history["val_chamfer_model"].append(report.get("model_chamfer_mean"))
    history["val_chamfer_baseline"].append(report.get("baseline_chamfer_mean"))
    history["wall_s"].append(wall)
    if val_loss < record.best_val:
        record.best_val, record.best_epoch = val_loss, done
        record.best_state = {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
        meta = metadata(run, opened, record, done, wall, None)
        save_checkpoint(run.out, model, opened.ds.rig, meta, state_dict=record.best_state)
    extra = {
        "optimizer": learner.optimizer.state_dict(),
        "best_state_dict": record.best_state,
        "rng": rng_state(learner.rng, run.dev),
    }
    meta = metadata(run, opened, record, done, wall, None)
    save_checkpoint(run.last, model, opened.ds.rig, meta, kind=KIND_TRAINING_STATE, extra=extra)
    line = f"train {history['train_loss'][-1]:.5f}, val {val_loss:.5f}, best {record.best_val:.5f}"
    if bar is not None:
        bar.set_postfix_str(f"epoch {done}/{run.cfg.epochs} {line}")
    else:
        run.log(f"epoch {done}/{run.cfg.epochs}: {line}")
