"""Collect a Tool-Net dataset with the paper's procedure (a)-(h) (on the simulator by default).

Examples:
  toolstudio collect --out recordings/sim.tsd --tools 48 --workers 2 --seed 0
  toolstudio collect --out recordings/sim.tsd --tools 96 --resume      # continue or extend
  toolstudio collect --out recordings/sim.tsd --preview recordings/sim.png
  toolstudio collect --preview-only recordings/sim.tsd recordings/sim.png
  toolstudio collect --out parts/sim-1.tsd --tools 480 --shard 1/4   # then `toolstudio merge`
  toolstudio collect --out recordings/sim.tsd --tools 480 --workers 16 --ray HEAD:6379

Each kept move is written and flushed at once: after a crash or Ctrl-C, --resume continues
without losing or duplicating anything. A summary goes to <out>.summary.json.

With --ray, --workers is the number of parts: one Ray task per `--shard I/N` part (written to
<out>.parts/, which every node must be able to write), merged into --out when all have finished,
the same file one process writes for the same seed. A part that failed keeps its moves:
--resume continues the parts and merges.
"""

from __future__ import annotations

import argparse
import functools
import json
import shutil
import sys
import time
from pathlib import Path
from typing import Any

from toolstudio.atomic import is_disk_full, write_text
from toolstudio.cli import UserError, check_writable, number, write_error
from toolstudio.console import one_line_warnings
from toolstudio.limits import SEED, TOOLS
from toolstudio.scale.ray_pool import (
    PoolError,
    RaySettings,
    RayUnavailable,
    add_ray_arguments,
    ray_settings,
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, default=Path("recordings/sim.tsd"), help="dataset file")
    p.add_argument(
        "--tools", type=number(TOOLS), default=48, help="random tools to collect (paper: 48)"
    )
    p.add_argument(
        "--workers",
        type=int,
        help="worker processes, with --ray the parts (Ray tasks); the same data for any "
        "(default 2, real/twin 1)",
    )
    p.add_argument("--seed", type=number(SEED), default=0)
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--resume", action="store_true", help="continue (or extend) --out")
    mode.add_argument("--force", action="store_true", help="replace an existing --out")
    p.add_argument(
        "--backend",
        choices=["sim", "real", "twin"],
        default="sim",
        help="the rig: sim (pymunk), real (Dynamixel + RealSense, a person attaches tools and "
        "places the object), twin (the real code paths against the emulator and simulator)",
    )
    p.add_argument(
        "--rig-config",
        type=Path,
        help="--backend real: the real rig's TOML (copy configs/real-rig.example.toml)",
    )
    p.add_argument("--rig", type=Path, help="rig config TOML (sections [arm], [tool], ...)")
    p.add_argument("--c-changed", type=int, help="changed moves kept per tool (paper: 10)")
    p.add_argument("--c-unchanged", type=int, help="unchanged moves kept per tool (paper: 5)")
    p.add_argument("--c-seq", type=int, help="random sub-moves per kept move (paper: 24)")
    p.add_argument("--max-attempts", type=int, help="attempts per tool before it is capped (200)")
    p.add_argument("--preview", type=Path, metavar="PNG", help="also draw the preview picture")
    p.add_argument(
        "--preview-only",
        nargs=2,
        type=Path,
        metavar=("DATASET", "PNG"),
        help="draw the preview of an existing dataset and exit",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--shard",
        metavar="I/N",
        help="collect only tools k with k mod N = I (one part of N; join them with `merge`)",
    )
    add_ray_arguments(p)


def _parse_shard(text: str | None) -> tuple[int, int] | None:
    if text is None:
        return None
    try:
        i, n = (int(x) for x in text.split("/"))
    except ValueError:
        raise UserError(f"--shard {text!r}: write it as I/N, e.g. 0/4") from None
    if not (n >= 1 and 0 <= i < n):
        raise UserError(f"--shard {text}: need N ≥ 1 and 0 ≤ I < N, e.g. 0/{max(n, 1)}")
    return i, n


def run(args: argparse.Namespace) -> int:
    if args.preview_only:
        dataset, png = args.preview_only
        check_writable(png, "--preview-only PNG")
        _preview(dataset, png)
        return 0
    rig, cfg, workers, on_ray = _checked(args)
    if on_ray is not None:
        return _collect_on_ray(args, rig, cfg, workers, on_ray)
    from toolstudio.rig.real import OperatorAbort, RealRigError

    physical = _physical_rig(args, rig) if args.backend != "sim" else None
    try:
        return _collect(args, rig, cfg, workers, physical)
    except RealRigError as exc:
        raise UserError(str(exc)) from exc
    except OperatorAbort as exc:
        print(
            f"toolstudio collect: {exc}; {args.out} keeps every move written so far; "
            "continue with --resume",
            file=sys.stderr,
        )
        return 130
    finally:
        if physical is not None:
            physical.close()


def _checked(args: argparse.Namespace) -> tuple[Any, Any, int, Any]:
    """The rig, the collection config, the worker count and the Ray settings, every flag
    checked (one `UserError` line) before any rig starts."""
    from toolstudio.config import ConfigError, RigConfig
    from toolstudio.data.collect import CollectConfig

    check_writable(args.out, "--out")
    if args.preview is not None:
        check_writable(args.preview, "--preview")
    _parse_shard(args.shard)  # refuse a malformed --shard before any rig starts
    workers = args.workers if args.workers is not None else (2 if args.backend == "sim" else 1)
    if workers < 1:
        raise UserError(f"--workers must be ≥ 1, got {workers}")
    if args.backend != "sim" and workers != 1:
        raise UserError(f"--backend {args.backend} is one rig: --workers must be 1")
    try:
        on_ray = ray_settings(args)
    except (ValueError, RayUnavailable) as exc:
        raise UserError(str(exc)) from exc
    if on_ray is not None and (args.backend != "sim" or args.shard):
        raise UserError(
            "--ray collects on the simulator in --workers parts of its own: drop "
            + ("--shard" if args.shard else f"--backend {args.backend}")
        )
    try:
        rig = RigConfig.load(args.rig) if args.rig else RigConfig()
    except ConfigError as exc:
        raise UserError(str(exc)) from exc
    overrides = {
        "C_changed": args.c_changed,
        "C_unchanged": args.c_unchanged,
        "C_seq": args.c_seq,
        "max_attempts": args.max_attempts,
    }
    try:
        cfg = CollectConfig(**{k: v for k, v in overrides.items() if v is not None})
    except ValueError as exc:
        raise UserError(str(exc)) from exc
    return rig, cfg, workers, on_ray


def _physical_rig(args: argparse.Namespace, rig: Any) -> Any:
    """The real or twin rig, opened once nothing can refuse the run any more (a person may be
    asked to stand by)."""
    from toolstudio.fabricate import write_wire_template
    from toolstudio.rig.backends import make_rig
    from toolstudio.rig.real import RealRigError

    if args.out.exists() and not (args.resume or args.force):  # before asking any person
        raise UserError(f"{args.out} exists; pass --resume to continue it or --force to replace it")
    try:
        return make_rig(
            args.backend,
            rig,
            real_config=args.rig_config,
            seed=args.seed,
            tool_template=write_wire_template,
        )
    except RealRigError as exc:
        raise UserError(str(exc)) from exc


def _collect(args: argparse.Namespace, rig, cfg, workers: int, physical) -> int:
    from toolstudio.data.fileformat import DatasetError
    from toolstudio.data.session import collect_dataset, summary_path

    factory = None
    if physical is not None:
        from toolstudio.rig.backends import lend

        factory = lend(physical)
    with one_line_warnings("collect"):
        try:
            summary = collect_dataset(
                args.out,
                tools=args.tools,
                seed=args.seed,
                rig=rig,
                cfg=cfg,
                workers=workers,
                resume=args.resume,
                force=args.force,
                progress=not args.no_progress,
                backend=args.backend,
                rig_factory=factory,
                shard=_parse_shard(args.shard),
            )
        except DatasetError as exc:
            raise UserError(str(exc)) from exc
        except OSError as exc:
            if not is_disk_full(exc):
                raise
            raise _disk_full(exc, args) from exc
        except KeyboardInterrupt:
            print(
                f"toolstudio collect: interrupted; {args.out} keeps every move written so far; "
                "continue with --resume",
                file=sys.stderr,
            )
            return 130
    for line in summary.lines():
        print(line)
    print(f"summary      {summary_path(args.out)}")
    if args.preview:
        _preview(args.out, args.preview)
    return 0


def _disk_full(exc: OSError, args: argparse.Namespace) -> UserError:
    """A full disk as one line; a dataset cut short keeps its moves for `--resume`."""
    error = write_error(exc, args)
    if Path(args.out).exists():  # the header made it: every whole move is kept
        error = UserError(f"{error}; the moves written so far are kept: continue with --resume")
    return error


def parts_dir(out: Path) -> Path:
    """Where `--ray` keeps the parts of `out` until they are merged."""
    return out.with_name(out.name + ".parts")


def _collect_part(item: tuple[str, tuple[int, int]], **kw: Any) -> dict[str, Any]:
    """One Ray task: one `--shard I/N` part, collected by one process (runs on any node)."""
    from toolstudio.data.session import collect_dataset

    path, shard = item
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    summary = collect_dataset(
        path, workers=1, progress=False, write_summary=False, shard=shard, **kw
    )
    return summary.to_json()


def _collect_on_ray(args: argparse.Namespace, rig, cfg, n: int, on_ray: RaySettings) -> int:
    """--workers parts as Ray tasks, then their merge into --out (the one-process file)."""
    from toolstudio.data.fileformat import DatasetError
    from toolstudio.data.merge import merge
    from toolstudio.data.session import CollectSummary, dataset_stats, summary_path

    t0 = time.perf_counter()
    out, folder = args.out, _parts_folder(args)
    parts: list[str | Path] = [folder / f"part-{i}-of-{n}.tsd" for i in range(n)]
    job = functools.partial(
        _collect_part,
        tools=args.tools,
        seed=args.seed,
        rig=rig,
        cfg=cfg,
        resume=args.resume,
        force=args.force,
    )
    try:
        with on_ray.pool(None if not args.no_progress else (lambda _line: None)) as pool:
            runs = pool.map(
                job,
                [(str(p), (i, n)) for i, p in enumerate(parts)],
                [f"shard {i}/{n}" for i in range(n)],
            )
    except RayUnavailable as exc:
        raise UserError(str(exc)) from exc
    except PoolError as exc:
        print(
            f"toolstudio collect: error: {exc}; the other parts are kept in {folder}: "
            "continue with --resume",
            file=sys.stderr,
        )
        return 1
    try:
        with merge(parts, out, force=True) as ds:
            stats = dataset_stats(ds)
            content = ds.content_hash()
    except DatasetError as exc:
        raise UserError(str(exc)) from exc
    shutil.rmtree(folder)
    keys = ("tools", "moves_tried", "kept_moves", "samples")
    summary = CollectSummary(
        path=str(out),
        wall_s=round(time.perf_counter() - t0, 4),
        workers=n,
        seed=args.seed,
        resumed=any(r["resumed"] for r in runs),
        content_hash=content,
        this_run={k: sum(r["this_run"][k] for r in runs) for k in keys},
        **stats,
    )
    write_text(summary_path(out), json.dumps(summary.to_json(), indent=2) + "\n")
    for line in summary.lines():
        print(line)
    print(f"summary      {summary_path(out)}")
    if args.preview:
        _preview(out, args.preview)
    return 0


def _parts_folder(args: argparse.Namespace) -> Path:
    """The folder of a --ray run's parts, emptied by --force; an --out that exists is continued
    only with --resume and only while its parts are there (a merged one goes on without Ray)."""
    out, folder = args.out, parts_dir(args.out)
    if args.force:
        shutil.rmtree(folder, ignore_errors=True)
    elif out.exists() and not args.resume:
        raise UserError(f"{out} exists; pass --resume to continue it or --force to replace it")
    elif out.exists() and not folder.exists():
        raise UserError(f"{out} is merged already: continue it without --ray (--resume)")
    elif folder.exists() and not args.resume:
        raise UserError(
            f"{folder} holds the parts of an unfinished --ray run: pass --resume to continue "
            "them or --force to start again"
        )
    return folder


def _preview(dataset: Path, png: Path) -> None:
    from toolstudio.data.dataset import Dataset
    from toolstudio.data.fileformat import DatasetError
    from toolstudio.data.preview import draw_preview

    try:
        with Dataset.open(dataset) as ds:
            if ds.n_moves == 0:
                raise UserError(f"{dataset} has no kept moves yet; nothing to preview")
            info = draw_preview(ds, png)
    except DatasetError as exc:
        raise UserError(str(exc)) from exc
    print(f"preview      {png}: {json.dumps(info)}")
