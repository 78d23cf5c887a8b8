"""Train Tool-Net on a collected dataset (paper, "Training Phase of Tool-Net").

Examples:
  toolstudio train --data recordings/sim.tsd --out recordings/toolnet.pt --epochs 300
  toolstudio train --data recordings/sim.tsd --out recordings/toolnet.pt --epochs 400 --resume
  toolstudio train --data recordings/sim.tsd --out recordings/light.pt --noise light
  toolstudio train --data recordings/sim.tsd --out recordings/toolnet.pt --ddp 2
  toolstudio train --data recordings/sim.tsd --out recordings/v2.pt --experience runs/exp.npz
  torchrun --nproc_per_node=2 -m toolstudio.cli train --data recordings/sim.tsd --out x.pt

Writes OUT (the model with the lowest validation loss, on tools that never train), OUT's .json
metadata, a .curve.png training curve, and a resumable .last.pt state after every epoch. On a
busy machine, --threads 1 is often faster than 2 (threads wait on each other). Samples stream
from the dataset file (blurred targets cached beside it as <data>.blur-<C_blur>.tgt); --in-ram
holds them in RAM instead (same result). --ddp N trains on N local processes (torch DDP:
gloo on CPU, NCCL on GPUs; the batch is split over them), as torchrun does. --experience folds
the moves that `optimize --experience` executed into the training split (docs/optimizer.md).
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

from toolstudio import paper
from toolstudio.atomic import is_disk_full, write_bytes
from toolstudio.cli import (
    SETTINGS_FILE,
    UserError,
    add_config_argument,
    check_range,
    check_writable,
    finite,
    number,
    write_error,
    write_settings,
)
from toolstudio.console import one_line_warnings
from toolstudio.inputs import check_input_file
from toolstudio.limits import SEED

if TYPE_CHECKING:  # imported where used, so --help stays instant
    from toolstudio.training import TrainConfig, TrainResult


# long: a flat list of the command's flags, one add_argument each, read top to bottom as --help
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Every flag of `toolstudio train`, one statement each: long, but a flat list to scan."""
    add_config_argument(parser)
    parser.add_argument(
        "--data",
        nargs="+",
        help="dataset file from `toolstudio collect`, or the shard files of one collection "
        "(required)",
    )
    parser.add_argument("--out", help="checkpoint to write (.pt) (required)")
    parser.add_argument(
        "--experience",
        nargs="+",
        metavar="FILE",
        help="experience files of `optimize --experience`: their executed moves join the "
        "training split (never validation), counted in the checkpoint's metadata",
    )
    parser.add_argument(
        "--init",
        metavar="MODEL.pt",
        help="start from this checkpoint's weights (e.g. the shipped model) instead of random "
        "ones: fine-tuning on new data or experience; same architecture and rig",
    )
    parser.add_argument(
        "--epochs", type=int, default=paper.C_epoch, help="C_epoch (paper: %(default)s)"
    )
    parser.add_argument(
        "--batch", type=int, default=paper.C_batch_train, help="C_batch^train (%(default)s)"
    )
    parser.add_argument(
        "--noise",
        choices=("paper", "light", "none"),
        default="paper",
        help="tool noise: paper = Algorithm 1 with 30+30 px; light = 5+5 px that never cut the "
        "wire; none (default: %(default)s)",
    )
    parser.add_argument("--c-add", type=int, default=None, help="override the preset's C_add")
    parser.add_argument("--c-del", type=int, default=None, help="override the preset's C_del")
    parser.add_argument("--lr", type=float, default=1e-3, help="Adam learning rate (%(default)s)")
    parser.add_argument(
        "--val-fraction",
        type=finite(0.0, 0.9),
        default=0.15,
        help="share of tools held out (%(default)s)",
    )
    parser.add_argument("--seed", type=number(SEED), default=0)
    parser.add_argument("--device", default="auto", help="auto (CUDA if present), cpu or cuda")
    parser.add_argument(
        "--precision",
        choices=("auto", "fp32", "bf16"),
        default="auto",
        help="auto: bf16 autocast where the CPU/GPU has native bf16, else fp32",
    )
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    parser.add_argument("--resume", action="store_true", help="continue from OUT's .last.pt")
    parser.add_argument("--force", action="store_true", help="replace an existing OUT")
    parser.add_argument(
        "--accept-truncated",
        action="store_true",
        help="train on a dataset whose collection stopped early (default: refuse it)",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument(
        "--in-ram", action="store_true", help="hold the samples in RAM instead of streaming them"
    )
    parser.add_argument(
        "--ddp", type=int, metavar="N", help="train on N local processes (torch DDP), like torchrun"
    )
    parser.add_argument(
        "--ddp-timeout",
        type=float,
        default=600.0,
        metavar="S",
        help="give up on a rank that does not answer for S seconds (%(default)s)",
    )


def _rank_argv(args: argparse.Namespace) -> list[str]:
    """This command line without --ddp: what each local rank runs."""
    data = [args.data] if isinstance(args.data, str) else args.data
    argv = ["train", "--data", *map(str, data), "--out", str(args.out)]
    argv += ["--epochs", str(args.epochs), "--batch", str(args.batch), "--noise", args.noise]
    argv += ["--lr", repr(args.lr), "--val-fraction", repr(args.val_fraction)]
    argv += ["--seed", str(args.seed), "--device", args.device, "--precision", args.precision]
    argv += ["--ddp-timeout", repr(args.ddp_timeout)]
    if args.experience:
        argv += ["--experience", *map(str, _listed(args.experience))]
    if args.init:
        argv += ["--init", str(args.init)]
    for flag, value in (("--c-add", args.c_add), ("--c-del", args.c_del)):
        if value is not None:
            argv += [flag, str(value)]
    if args.threads is not None:
        argv += ["--threads", str(args.threads)]
    argv += [f for f, on in (("--resume", args.resume), ("--force", args.force)) if on]
    argv += [f for f, on in (("--quiet", args.quiet), ("--in-ram", args.in_ram)) if on]
    argv += ["--accept-truncated"] if args.accept_truncated else []
    return argv


def run(args: argparse.Namespace) -> int:
    """Check the arguments, then train here (one process, or one rank under torchrun) or
    launch `--ddp N` local ranks that each run this command without --ddp."""
    data, out, rank = _checked(args)
    if args.ddp is not None:
        return _launch(args, data)
    result = _train_here(args, data, out, rank)
    if result.best_epoch >= 0:  # not on the ranks of a DDP run that write nothing
        print(
            f"wrote {result.checkpoint} (best epoch {result.best_epoch}, "
            f"val MSE {result.best_val_loss:.5f})"
        )
    return 0


def _checked(args: argparse.Namespace) -> tuple[list[Any], Path, int]:
    """The dataset files (str, from argparse or --config), the output and this process's rank, once every flag is checked."""
    for flag in ("data", "out"):
        if getattr(args, flag) is None:
            raise UserError(f"--{flag} is required (on the command line or in --config)")
    data = [args.data] if isinstance(args.data, str) else list(args.data)  # a --config string
    check_range("--epochs", args.epochs, 1)
    check_range("--batch", args.batch, 2)
    if not (args.lr > 0 and math.isfinite(args.lr)):  # also NaN and inf
        raise UserError(f"--lr must be a finite number > 0, got {args.lr}")
    check_range("--c-add", args.c_add, 0)
    check_range("--c-del", args.c_del, 0)
    check_range("--threads", args.threads, 1)
    out = Path(args.out)
    if out.suffix != ".pt":
        raise UserError(f"--out should be a .pt file, got {out}")
    if args.init and args.resume:
        raise UserError(
            "--init and --resume both say where the weights come from: --resume continues "
            f"{out}'s training, drop --init"
        )
    if args.init:
        check_input_file(args.init, "--init", UserError, "give a checkpoint (.pt) to start from")
    rank = int(os.environ.get("RANK", "0"))
    if out.exists() and not (args.resume or args.force) and rank == 0:
        raise UserError(
            f"{out} exists; pass --resume to continue its training, --force to replace it, "
            "or choose another --out"
        )
    check_writable(out, "--out")
    return data, out, rank


def _launch(args: argparse.Namespace, data: list[Any]) -> int:
    """`--ddp N`: N local ranks, each this command line without --ddp."""
    from toolstudio.training.distributed import launch

    if args.ddp < 1:
        raise UserError(f"--ddp must be ≥ 1, got {args.ddp}")
    if int(os.environ.get("WORLD_SIZE", "1")) > 1:
        raise UserError("--ddp inside torchrun: give one of them, not both")
    if args.batch % args.ddp:
        raise UserError(
            f"--batch {args.batch} does not split over --ddp {args.ddp} ranks; "
            "choose a batch divisible by the number of ranks"
        )
    for part in data:
        _check_dataset(part, args.accept_truncated)
    try:
        launch(args.ddp, _rank_argv(args))
    except ValueError as exc:  # TrainError: a rank failed
        raise UserError(str(exc)) from exc
    print(f"wrote {args.out} ({args.ddp} ranks)")
    return 0


def _train_here(args: argparse.Namespace, data: list[Any], out: Path, rank: int) -> TrainResult:
    """The training in this process, its settings beside the checkpoint; a refused run leaves
    nothing behind, a full disk leaves the checkpoints already written and their settings."""
    from toolstudio.checkpoint import CheckpointError
    from toolstudio.data.dataset import DatasetError
    from toolstudio.training import TrainError, train
    from toolstudio.training.data import TrainingDataError

    settings = settings_path(out)
    fresh = not settings.exists()
    before = _written(out, settings)
    with one_line_warnings("train"):
        try:
            for part in data:
                _check_dataset(part, args.accept_truncated)
            cfg = _train_config(args)
            extra = experience_samples(_listed(args.experience), data, args.seed, cfg.c_blur)
            if rank == 0:  # also for an interrupted run; the ranks of a DDP run write nothing
                write_settings(args, settings, exclude=_NOT_SETTINGS)
            return train(
                data if len(data) > 1 else data[0],
                out,
                cfg,
                device=args.device,
                threads=args.threads,
                resume=args.resume,
                overwrite=args.force,
                progress=not args.quiet,
                in_ram=args.in_ram,
                ddp_timeout_s=args.ddp_timeout,
                experience=extra,
                init=args.init,
            )
        except (TrainError, TrainingDataError, DatasetError, CheckpointError, ValueError) as exc:
            if fresh and rank == 0:  # a refused run leaves nothing behind
                settings.unlink(missing_ok=True)
            raise UserError(str(exc)) from exc
        except OSError as exc:  # a full disk: the checkpoints already written are whole
            if not is_disk_full(exc):
                raise
            if rank == 0 and _written(out, settings)[0] == before[0]:  # no new checkpoint
                _put_back(settings, before[1])
            raise write_error(exc, args) from exc


def _train_config(args: argparse.Namespace) -> TrainConfig:
    from toolstudio.training import TrainConfig

    return TrainConfig(
        epochs=args.epochs,
        batch_size=args.batch,
        noise=args.noise,
        c_add_noise=args.c_add,
        c_del_noise=args.c_del,
        lr=args.lr,
        val_fraction=args.val_fraction,
        seed=args.seed,
        precision=args.precision,
    )


def _written(out: Path, settings: Path) -> tuple[tuple[int, int] | None, bytes | None]:
    """Which checkpoint is at `out` (inode and mtime; None: none) and the settings beside it."""
    stat = out.stat() if out.exists() else None
    return (
        None if stat is None else (stat.st_ino, stat.st_mtime_ns),
        settings.read_bytes() if settings.is_file() else None,
    )


def _put_back(settings: Path, text: bytes | None) -> None:
    """The settings file as it was before a run that wrote no checkpoint (a full disk), so the
    old model keeps the settings that made it; best effort: the disk is full."""
    with contextlib.suppress(OSError):
        if text is None:
            settings.unlink(missing_ok=True)
        elif settings.read_bytes() != text:
            write_bytes(settings, text)


# How this invocation treats an existing OUT or the terminal, not how the model is trained.
_NOT_SETTINGS = ("force", "resume", "quiet")


def settings_path(out: Path) -> Path:
    """`<out stem>.settings.toml` beside the checkpoint: several models share a folder."""
    return out.with_name(f"{out.stem}.{SETTINGS_FILE}")


def _listed(value: str | list[str] | None) -> list[str]:
    """A flag of several files, from the command line (a list) or --config (a string or list)."""
    return [] if not value else [value] if isinstance(value, str) else list(value)


def experience_samples(paths: list[str], data: list[str], seed: int, c_blur: float):
    """The executed moves of the experience files as training samples, for the dataset's rig
    (a file from another rig, of another version or corrupt is refused by name)."""
    if not paths:
        return None
    from toolstudio.data.shards import open_dataset
    from toolstudio.optimize.experience import Experience
    from toolstudio.optimize.experience_file import ExperienceError, ExperienceFile
    from toolstudio.training.data import ExtraSamples

    ds = open_dataset(data)
    rig = ds.rig
    ds.close()
    exp = Experience(seed=seed)
    files = []
    for path in paths:
        check_input_file(path, "--experience", UserError, "give a file `optimize` wrote")
        try:
            moves = ExperienceFile.open(path, rig).moves
        except ExperienceError as exc:
            raise UserError(f"--experience {exc}") from exc
        for m in moves:
            exp.add(m.tool, m.record)
        files.append({"path": path, "moves": len(moves)})
    if not len(exp):
        raise UserError(
            f"--experience {', '.join(paths)} holds no usable executed move; drop the flag"
        )
    return ExtraSamples(exp.arrays(c_blur), {"files": files, "moves": exp.moves})


def _check_dataset(path: str, accept_truncated: bool) -> None:
    """Refuse a missing, foreign or (unless accepted) truncated dataset before training starts."""
    from toolstudio.data.dataset import open_quietly

    data = check_input_file(
        path, "--data", UserError, "give a dataset file from `toolstudio collect`"
    )
    with open_quietly(data) as ds:  # train's own opening warns of a truncated tail
        if not accept_truncated:
            ds.check_complete("pass --accept-truncated to train on what it holds")
