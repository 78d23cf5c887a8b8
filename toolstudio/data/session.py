"""One collection run into one dataset file: new, resumed or forced, with progress and summary.

Resume rules (what a user who was interrupted wants: nothing lost, nothing twice):
- a truncated tail (the record being written when the run stopped) is cut off, with a warning;
- tools with an end record are done and skipped;
- a tool with kept moves continues at the attempt after its last kept move, with its counts and
  discard statistics restored, which reproduces exactly what an uninterrupted run writes;
- a different seed, rig, backend or collection parameter is refused (the file would mix two
  distributions); a larger `tools` extends the dataset, since tool k depends only on (seed, k).

Shards: `shard=(i, n)` collects only the tools k with k mod n = i, so n processes (on n
machines) collect one dataset together; `toolstudio.data.merge` joins the parts into the file
one process would have written (same content hash). The shard is recorded in the header outside
the content keys, and a shard resumes only as the same shard.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import json
import time
import warnings
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from toolstudio import __version__
from toolstudio.atomic import write_text
from toolstudio.config import ConfigError, RigConfig
from toolstudio.data.collect import (
    DISCARD_REASONS,
    CollectConfig,
    RigFactory,
    SimRigFactory,
    ToolJob,
)
from toolstudio.data.dataset import Dataset, open_quietly
from toolstudio.data.fileformat import FORMAT_VERSION, DatasetError, DatasetWriter
from toolstudio.data.workers import run_parallel


class DatasetExistsError(DatasetError):
    """The output exists and neither resuming nor replacing it was asked for."""


SUMMARY_SCHEMA_VERSION = 1  # of the collection summary JSON written beside a dataset


def summary_path(out: str | Path) -> Path:
    out = Path(out)
    return out.with_name(out.name + ".summary.json")


def make_header(
    rig: RigConfig,
    cfg: CollectConfig,
    seed: int,
    tools: int,
    backend: str,
    shard: tuple[int, int] | None = None,
) -> dict[str, Any]:
    header = {
        "format": "toolstudio-dataset",
        "format_version": FORMAT_VERSION,
        "code_version": __version__,
        "created": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "rig": rig.to_dict(),
        "rig_fingerprint": rig.fingerprint(),
        "seed": int(seed),
        "collect": cfg.to_dict(),
        "backend": backend,
        "task_image_size": rig.workspace.image_size,
        "tool_image_size": rig.tool.image_size,
        "pairs_per_move": cfg.pairs_per_move,
        "samples_per_move": 2 * cfg.pairs_per_move,
        "tools_requested": int(tools),
        "sample_order": (
            "tools by index; a tool's kept moves in kept order; per move its pairs "
            "(pair 0 = s_start→s_end, then C_seq random F_from<F_to) then the same pairs mirrored"
        ),
    }
    if shard is not None:
        header["shard"] = {"index": int(shard[0]), "count": int(shard[1])}
    return header


def check_resumable(path: Path, old: dict[str, Any], new: dict[str, Any]) -> None:
    """Refuse to append to a file collected with other settings; say what differs and the fix."""
    problems: list[str] = []
    if old.get("seed") != new["seed"]:
        problems.append(f"seed {old.get('seed')} (asked: {new['seed']})")
    if old.get("shard") != new.get("shard"):
        problems.append(f"shard {_shard_text(old)} (asked: {_shard_text(new)})")
    if old.get("backend") != new["backend"]:
        problems.append(f"backend {old.get('backend')!r} (asked: {new['backend']!r})")
    try:
        problems += [
            f"rig {d}"
            for d in RigConfig.from_dict(old["rig"]).differences(RigConfig.from_dict(new["rig"]))
        ]
    except (KeyError, ConfigError) as exc:
        problems.append(f"rig unreadable ({exc})")
    old_c = json.loads(json.dumps(old.get("collect")))
    new_c = json.loads(json.dumps(new["collect"]))
    for key in sorted(set(old_c or {}) | set(new_c)):
        if (old_c or {}).get(key) != new_c.get(key):
            problems.append(f"{key} {(old_c or {}).get(key)} (asked: {new_c.get(key)})")
    if problems:
        raise DatasetError(
            f"cannot resume {path}: it was collected with other settings: "
            + "; ".join(problems)
            + ". Resume with the file's settings, or use another --out (or --force to replace it)"
        )
    if old.get("code_version") != new["code_version"]:
        warnings.warn(
            f"{path} was written by toolstudio {old.get('code_version')}, this is "
            f"{new['code_version']}: resumed tools may differ from what the old version would "
            "have collected",
            stacklevel=3,
        )


def _shard_text(header: dict[str, Any]) -> str:
    shard = header.get("shard")
    return f"{shard['index']}/{shard['count']}" if shard else "none"


def shard_tools(tools: int, shard: tuple[int, int] | None) -> list[int]:
    """The tool indices a shard collects: k mod n = i (all of them without a shard)."""
    if shard is None:
        return list(range(tools))
    i, n = shard
    if not (n >= 1 and 0 <= i < n):
        raise ValueError(f"shard {i}/{n}: need 0 ≤ I < N")
    return list(range(i, tools, n))


def plan_jobs(
    ds: Dataset | None, tools: int, shard: tuple[int, int] | None = None
) -> list[ToolJob]:
    """The tool jobs still to do for `tools` tools, given what the file already holds."""
    wanted = shard_tools(tools, shard)
    if ds is None:
        return [ToolJob(t) for t in wanted]
    present = {int(t) for t in ds.tool_indices}
    by_tool: dict[int, list[dict[str, Any]]] = {}
    for meta in ds.move_meta():
        by_tool.setdefault(int(meta["tool"]), []).append(meta)
    jobs = []
    for t in wanted:
        if t in ds.tool_ends:
            continue
        moves = by_tool.get(t, [])
        if not moves:
            jobs.append(ToolJob(t, write_tool=t not in present))
            continue
        discarded: dict[str, int] = {}
        for m in moves:
            for k, v in m.get("skipped", {}).items():
                discarded[k] = discarded.get(k, 0) + int(v)
        jobs.append(
            ToolJob(
                t,
                first_attempt=max(int(m["attempt"]) for m in moves) + 1,
                kept_changed=sum(bool(m["changed"]) for m in moves),
                kept_unchanged=sum(not m["changed"] for m in moves),
                discarded=discarded,
                write_tool=False,
            )
        )
    return jobs


@dataclass
class CollectSummary:
    """What the dataset file holds after a run (all runs of it), and what this run did."""

    path: str
    tools: int  # tools whose collection finished (complete or capped)
    samples: int
    moves: int  # kept moves
    moves_tried: int  # attempts, kept or discarded
    kept_changed: int
    kept_unchanged: int
    discarded: dict[str, int]
    capped_tools: list[int]
    incomplete_tools: list[int]
    wall_s: float  # this run, collection + crash-safe writing, until the file is synced
    workers: int
    seed: int
    resumed: bool
    content_hash: str
    this_run: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {"schema_version": SUMMARY_SCHEMA_VERSION, **asdict(self)}

    def lines(self) -> list[str]:
        d = {k: v for k, v in self.discarded.items() if v}
        run = self.this_run
        rate = run["moves_tried"] / self.wall_s if self.wall_s > 0 else 0.0
        out = [
            f"dataset      {self.path}: {self.samples} samples from {self.moves} kept moves, "
            f"{self.tools} tools",
            f"moves tried  {self.moves_tried} (kept {self.kept_changed} changed + "
            f"{self.kept_unchanged} unchanged)",
            "discarded    " + (", ".join(f"{k} {v}" for k, v in sorted(d.items())) or "none"),
            f"this run     {run['moves_tried']} moves tried, {run['samples']} samples written in "
            f"{self.wall_s:.2f} s ({rate:.0f} moves/s, workers: {self.workers})",
        ]
        if self.capped_tools:
            out.append(
                f"capped tools {self.capped_tools} reached max_attempts without their quotas"
            )
        if self.incomplete_tools:
            out.append(f"unfinished   tools {self.incomplete_tools}: continue with --resume")
        return out


def dataset_stats(ds: Dataset) -> dict[str, Any]:
    """Totals over the whole file (every run that wrote it)."""
    discarded = dict.fromkeys(DISCARD_REASONS, 0)
    attempts = 0
    last_attempt: dict[int, int] = {}
    for meta in ds.move_meta():
        t = int(meta["tool"])
        last_attempt[t] = max(last_attempt.get(t, -1), int(meta["attempt"]))
        if t not in ds.tool_ends:
            for k, v in meta.get("skipped", {}).items():
                discarded[k] = discarded.get(k, 0) + int(v)
    for end in ds.tool_ends.values():
        attempts += end.attempts
        for k, v in end.discarded.items():
            discarded[k] = discarded.get(k, 0) + int(v)
    attempts += sum(a + 1 for t, a in last_attempt.items() if t not in ds.tool_ends)
    changed = sum(bool(m["changed"]) for m in ds.move_meta())
    return {
        "tools": len(ds.tool_ends),
        "samples": len(ds),
        "moves": ds.n_moves,
        "moves_tried": attempts,
        "kept_changed": changed,
        "kept_unchanged": ds.n_moves - changed,
        "discarded": discarded,
        "capped_tools": sorted(t for t, e in ds.tool_ends.items() if e.status == "capped"),
        "incomplete_tools": ds.incomplete_tools,
    }


def collect_dataset(
    out: str | Path,
    tools: int,
    seed: int = 0,
    rig: RigConfig | None = None,
    cfg: CollectConfig | None = None,
    workers: int = 2,
    resume: bool = False,
    force: bool = False,
    progress: bool = True,
    rig_factory: RigFactory | None = None,
    backend: str = "sim",
    write_summary: bool = True,
    shard: tuple[int, int] | None = None,
) -> CollectSummary:
    """Collect (or continue) a dataset of `tools` tools into `out`; see the module docstring.

    `rig_factory(tool)` gives the rig a tool is collected on (default: a fresh noiseless-or-not
    `SimRig` per tool). A physical rig is one rig: pass a factory returning it and workers=1.
    """
    t0 = time.perf_counter()
    out = Path(out)
    rig = rig or RigConfig()
    cfg = cfg or CollectConfig()
    if tools < 0:
        raise ValueError("tools must be ≥ 0")
    if workers < 1:
        raise ValueError("workers must be ≥ 1")
    if backend != "sim" and workers != 1:
        raise ValueError(f"the {backend!r} backend is one physical rig: use workers=1")
    factory = rig_factory or SimRigFactory(rig, seed)
    header = make_header(rig, cfg, seed, tools, backend, shard)
    mine = set(shard_tools(tools, shard))
    existing = _existing(out, header, resume, force)
    jobs = plan_jobs(existing, tools, shard)
    if existing is not None:
        writer = DatasetWriter.append(out, existing._scanned)
    else:
        writer = DatasetWriter.create(out, header)
    per_tool = cfg.moves_per_tool
    have = 0 if existing is None else sum(1 for m in existing.move_meta() if m["tool"] in mine)
    bar = _progress(progress, total=len(mine) * per_tool, initial=have)
    try:
        with writer, contextlib.closing(run_parallel(jobs, factory, seed, cfg, workers)) as msgs:
            counts = _write_messages(writer, msgs, jobs, per_tool, bar)
    finally:
        if bar is not None:
            bar.close()
    summary = _summary(out, time.perf_counter() - t0, workers, seed, existing is not None, counts)
    if write_summary:
        write_text(summary_path(out), json.dumps(summary.to_json(), indent=2) + "\n")
    return summary


def _existing(out: Path, header: dict, resume: bool, force: bool) -> Dataset | None:
    """The dataset at `out` that this run continues (--resume), closed; None: a new one."""
    if not out.exists() or force:
        return None
    if not resume:
        raise DatasetExistsError(
            f"{out} exists; pass --resume to continue it or --force to replace it"
        )
    existing = open_quietly(out)
    check_resumable(out, existing.header, header)
    existing.close()
    return existing


@dataclass
class _Counts:
    """What this run added: tools finished, moves tried, moves kept."""

    tools: int = 0
    tried: int = 0
    moves: int = 0


def _write_messages(
    writer: DatasetWriter, msgs: Iterable[Any], jobs: list[ToolJob], per_tool: int, bar: Any
) -> _Counts:
    """Every worker message into the file, in the order they come; the progress bar told."""
    counts = _Counts()
    for msg in msgs:
        writer.write(msg.kind, msg.payload)
        if msg.changed is not None:
            counts.moves += 1
            if bar is not None:
                bar.update(1)
        if msg.end is not None:
            counts.tools += 1
            job = next(j for j in jobs if j.tool == msg.tool)
            counts.tried += msg.end.attempts - job.first_attempt
            missing = per_tool - msg.end.kept_changed - msg.end.kept_unchanged
            if bar is not None:
                bar.total -= missing
                bar.set_postfix(tools=f"{counts.tools}/{len(jobs)}", refresh=False)
                bar.refresh()
    return counts


def _summary(
    out: Path, wall: float, workers: int, seed: int, resumed: bool, counts: _Counts
) -> CollectSummary:
    """The collection's summary: the whole dataset's figures, and this run's."""
    ds = Dataset.open(out)
    stats = dataset_stats(ds)
    run_moves, run_tried = counts.moves, counts.tried
    summary = CollectSummary(
        path=str(out),
        wall_s=round(wall, 4),
        workers=workers,
        seed=seed,
        resumed=resumed,
        content_hash=ds.content_hash(),
        this_run={
            "tools": counts.tools,
            "moves_tried": run_tried,
            "kept_moves": run_moves,
            "samples": run_moves * ds.samples_per_move,
            "moves_per_s": round(run_tried / wall, 1) if wall > 0 else None,
            "samples_per_s": round(run_moves * ds.samples_per_move / wall, 1) if wall else None,
        },
        **stats,
    )
    ds.close()
    return summary


def _progress(enabled: bool, total: int, initial: int) -> Any:
    if not enabled:
        return None
    from tqdm import tqdm

    tqdm.monitor_interval = 0  # no monitor thread: worker processes are forked after this
    return tqdm(total=total, initial=initial, unit="move", desc="collect", dynamic_ncols=True)
