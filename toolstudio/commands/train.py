"""Train Tool-Net on a collected dataset (paper, "Training Phase of Tool-Net").

Examples:
  toolstudio train --data recordings/sim.tsd --out recordings/toolnet.pt --epochs 300
  toolstudio train --data recordings/sim.tsd --out recordings/toolnet.pt --epochs 400 --resume
  toolstudio train --data recordings/sim.tsd --out recordings/light.pt --noise light

Writes OUT (the model with the lowest validation loss, on tools that never train), OUT's .json
metadata, a .curve.png training curve, and a resumable .last.pt state after every epoch. On a
busy machine, --threads 1 is often faster than 2 (threads wait on each other).
"""

from __future__ import annotations

import argparse

from toolstudio import paper


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument("--data", required=True, help="dataset file from `toolstudio collect`")
    parser.add_argument("--out", required=True, help="checkpoint to write (.pt)")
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
        "--val-fraction", type=float, default=0.15, help="share of tools held out (%(default)s)"
    )
    parser.add_argument("--seed", type=int, default=0)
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
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from toolstudio.checkpoint import CheckpointError
    from toolstudio.cli import UserError
    from toolstudio.data.dataset import DatasetError
    from toolstudio.train import TrainConfig, TrainError, train
    from toolstudio.training.data import TrainingDataError

    if args.threads is not None and args.threads < 1:
        raise UserError(f"--threads must be ≥ 1, got {args.threads}")
    try:
        cfg = TrainConfig(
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
        result = train(
            args.data,
            args.out,
            cfg,
            device=args.device,
            threads=args.threads,
            resume=args.resume,
            overwrite=args.force,
            progress=not args.quiet,
        )
    except FileNotFoundError as exc:
        raise UserError(
            f"{exc.filename or exc}: no such file; collect one with `toolstudio collect`"
        ) from exc
    except (TrainError, TrainingDataError, DatasetError, CheckpointError, ValueError) as exc:
        raise UserError(str(exc)) from exc
    print(
        f"wrote {result.checkpoint} (best epoch {result.best_epoch}, val MSE {result.best_val_loss:.5f})"
    )
    return 0
