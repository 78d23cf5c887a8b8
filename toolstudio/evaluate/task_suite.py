"""Seeded suites of unseen tasks, sorted by what it takes to do them: the optimiser's exam.

Why: a handful of hand-made layouts is what the optimiser was developed on, so its results there
say little about tasks it has not seen. A suite draws start → target pushes at random (seeded),
keeps the ones the geometric reach check admits, and classifies each by brute force in the
simulator: `p_tool`, how often random family tools with contact-aware moves succeed, and whether
the simulator-in-the-loop oracle achieves it. **Shape** tasks are achievable but random tools
almost never do them; **push** tasks many random tools do; **hard** tasks only a long oracle
search finds (drawn from everywhere the reach check admits, on their own random stream): the
class where a learned model has to earn its keep in few executions. Tasks no search achieves are
dropped. Building hard tasks is slow: a benchmark, never a test (`benchmarks/task_suite.py`).
The classes, thresholds and results: docs/evaluation.md ("Unseen tasks").
"""

from __future__ import annotations

import dataclasses
import json
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from toolstudio.atomic import write_text
from toolstudio.config import RigConfig
from toolstudio.evaluate.oracle import OracleConfig, run_oracle
from toolstudio.evaluate.pool import ordered_map
from toolstudio.evaluate.sim_objective import SimObjective, contact_trajectory
from toolstudio.execute import SUCCESS_CHAMFER, execute_task
from toolstudio.layout import Layout, Task
from toolstudio.optimize.chain import random_chain
from toolstudio.optimize.reach import check_task
from toolstudio.scale.ray_pool import RayPool

KINDS = ("shape", "push", "hard")
SCHEMA = "toolstudio-suite/1"


class SuiteError(ValueError):
    """A task suite that cannot be built as asked, or a suite file that cannot be trusted."""


@dataclass(frozen=True)
class SuiteConfig:
    shape: int = 8  # shape tasks wanted
    push: int = 4  # push tasks wanted
    # Development used seed 1; seed 2's run led to two changes; seed 3 was the clean check of the
    # final code (docs/evaluation.md), so the default reproduces that table.
    seed: int = 3
    random_wires: int = 30
    trajectories: int = 6  # contact-aware random moves tried per random wire
    oracle_budget: int = 400
    shape_p_tool: float = 0.05
    push_p_tool: float = 0.25
    achievable: float = 0.8  # oracle success over 5 perturbed trials
    distance: tuple[float, float] = (0.07, 0.13)  # [m] start → target
    start_x: tuple[float, float] = (-0.14, 0.14)
    start_y: tuple[float, float] = (0.26, 0.46)
    max_draws: int = 400  # candidate tasks drawn at most (per class: central, and hard)
    hard: int = 0  # hard tasks wanted (0: the suite has none, as before the class existed)
    hard_budget: int = 20_000  # simulator calls of the large-budget oracle that must achieve it
    hard_seeds: int = 2  # the large-budget oracle gets this many tries (seeds); the best counts
    hard_distance: tuple[float, float] = (0.06, 0.15)  # [m] start → target of a hard task


@dataclass(frozen=True)
class SuiteTask:
    name: str
    kind: str  # "shape" | "push"
    start: tuple[float, float]
    target: tuple[float, float]
    p_tool: float
    p_pair: float
    oracle_chamfer: float  # mean over 5 perturbed trials [px]
    oracle_success: float
    # A hard task keeps the move that achieved it (wire JSON, theta_start, theta_end): a held-out
    # successful hard move, on which the model's predicted chamfer is checked (docs/model.md).
    solution: dict | None = None

    @property
    def task(self) -> Task:
        return Task("a", self.start, self.target)

    def layout(self, rig: RigConfig) -> Layout:
        return Layout(self.name, (self.task,), rig, f"{self.kind} task of a seeded suite")


def _draw(rng: np.random.Generator, cfg: SuiteConfig, rig: RigConfig) -> Task | None:
    start = (float(rng.uniform(*cfg.start_x)), float(rng.uniform(*cfg.start_y)))
    angle, dist = rng.uniform(0, 2 * np.pi), rng.uniform(*cfg.distance)
    target = (start[0] + dist * float(np.cos(angle)), start[1] + dist * float(np.sin(angle)))
    task = Task("a", start, target)
    frame = rig.workspace  # targets well inside the camera's view, beyond the arm's base
    inside = (
        frame.x_range[0] + 0.05 < target[0] < frame.x_range[1] - 0.05
        and frame.y_range[0] + 0.22 < target[1] < frame.y_range[1] - 0.02
    )
    return task if inside and check_task(rig, task).reachable else None


def draw_anywhere(rng: np.random.Generator, cfg: SuiteConfig, rig: RigConfig) -> Task | None:
    """A start → target anywhere the object is fully in view and the reach check admits it."""
    frame, margin = rig.workspace, 1.5 * rig.object.radius

    def point() -> tuple[float, float]:
        return (
            float(rng.uniform(frame.x_range[0] + margin, frame.x_range[1] - margin)),
            float(rng.uniform(frame.y_range[0] + margin, frame.y_range[1] - margin)),
        )

    start = point()
    angle, dist = rng.uniform(0, 2 * np.pi), rng.uniform(*cfg.hard_distance)
    target = (start[0] + dist * float(np.cos(angle)), start[1] + dist * float(np.sin(angle)))
    inside = all(
        lo + margin < v < hi - margin
        for v, (lo, hi) in zip(target, (frame.x_range, frame.y_range), strict=True)
    )
    task = Task("a", start, target)
    return task if inside and check_task(rig, task).reachable else None


def oracle_success(rig: RigConfig, task: Task, budget: int, seed: int) -> tuple[float, float, dict]:
    """(success rate, mean d_chamfer) over 5 perturbed trials of what the oracle finds, and it."""
    found = run_oracle(rig, (task,), OracleConfig(budget=budget, seed=seed))
    n = found.u.shape[1] // 2
    th_s, th_e = found.u[0, :n], found.u[0, n:]
    ex = execute_task(rig, found.wire, th_s, th_e, task, trials=5, seed=1)
    move = {
        "wire": found.wire.to_json(),
        "theta_start": [float(v) for v in th_s],
        "theta_end": [float(v) for v in th_e],
    }
    return float(np.mean(ex.chamfers < SUCCESS_CHAMFER)), float(ex.chamfers.mean()), move


def is_hard(p_tool: float, small_success: float, large_success: float, cfg: SuiteConfig) -> bool:
    """The hard class's definition: rare for random tools, beyond the small oracle, not beyond all."""
    return (
        p_tool <= cfg.shape_p_tool
        and small_success < cfg.achievable
        and large_success >= cfg.achievable
    )


def random_tool_rates(
    rig: RigConfig, task: Task, cfg: SuiteConfig, rng: np.random.Generator
) -> tuple[float, float]:
    """(fraction of random wires with any successful move, fraction of successful pairs)."""
    obj = SimObjective(rig, (task,), cfg.random_wires * cfg.trajectories, cfg.seed)
    wires_ok = pairs_ok = 0
    for _ in range(cfg.random_wires):
        wire = random_chain(rng, rig).wire(rig, "random")
        hits = [
            obj(wire, contact_trajectory(rng, rig, wire, task)[None]) < SUCCESS_CHAMFER
            for _ in range(cfg.trajectories)
        ]
        wires_ok += any(hits)
        pairs_ok += sum(hits)
    return wires_ok / cfg.random_wires, pairs_ok / (cfg.random_wires * cfg.trajectories)


def classify(
    rig: RigConfig, task: Task, cfg: SuiteConfig, rng: np.random.Generator, name: str
) -> SuiteTask | None:
    """The task's SuiteTask, or None when it is neither kind (or no search achieves it)."""
    p_tool, p_pair = random_tool_rates(rig, task, cfg, rng)
    if cfg.shape_p_tool < p_tool < cfg.push_p_tool:
        return None  # in between: neither a clear shape task nor a clear push
    success, chamfer, _ = oracle_success(rig, task, cfg.oracle_budget, cfg.seed)
    if success < cfg.achievable:
        return None
    kind = "shape" if p_tool <= cfg.shape_p_tool else "push"
    return SuiteTask(name, kind, task.start, task.target, p_tool, p_pair, chamfer, success)


def classify_hard(
    rig: RigConfig, task: Task, cfg: SuiteConfig, rng: np.random.Generator, name: str
) -> tuple[SuiteTask | None, str]:
    """The task as a hard SuiteTask (or None) and why; the cheap tests run first, the long last."""
    p_tool, p_pair = random_tool_rates(rig, task, cfg, rng)
    if p_tool > cfg.shape_p_tool:
        return None, f"random tools do it ({p_tool:.0%})"
    small, small_chamfer, _ = oracle_success(rig, task, cfg.oracle_budget, cfg.seed)
    if small >= cfg.achievable:
        return None, f"the {cfg.oracle_budget}-call oracle does it ({small_chamfer:.0f} px)"
    best: tuple[float, float, dict] = (0.0, float("inf"), {})
    for k in range(cfg.hard_seeds):
        got = oracle_success(rig, task, cfg.hard_budget, cfg.seed + k)
        best = max(best, got, key=lambda sc: (sc[0], -sc[1]))
        if got[0] >= cfg.achievable:
            break
    if not is_hard(p_tool, small, best[0], cfg):
        return None, f"not achieved ({cfg.hard_budget}-call oracle: {best[1]:.0f} px)"
    found = SuiteTask(
        name, "hard", task.start, task.target, p_tool, p_pair, best[1], best[0], best[2]
    )
    return found, (
        f"hard: random tools {p_tool:.0%}, {cfg.oracle_budget}-call oracle {small_chamfer:.0f} px, "
        f"{cfg.hard_budget}-call oracle {best[1]:.0f} px ({best[0]:.0%} of trials)"
    )


@dataclass(frozen=True)
class HardCandidate:
    """One draw of the hard stream and its verdict (what the journal keeps per draw)."""

    draw: int
    task: SuiteTask | None  # None: not a hard task
    note: str
    start: tuple[float, float] | None = None  # None: the draw failed the reach check
    target: tuple[float, float] | None = None


@dataclass(frozen=True)
class _HardJob:
    rig: RigConfig
    cfg: SuiteConfig
    draw: int
    cached: HardCandidate | None = None


def hard_candidate(rig: RigConfig, cfg: SuiteConfig, draw: int) -> HardCandidate:
    """Draw `draw` of the hard stream, classified; it depends on (seed, draw) alone, so draws can
    run in any order, on any worker, and a resumed build continues with the same stream."""
    rng = np.random.default_rng([cfg.seed, 0x4A2D, draw])  # its own stream: central tasks unchanged
    task = draw_anywhere(rng, cfg, rig)
    if task is None:
        return HardCandidate(draw, None, "outside the reach check")
    found, note = classify_hard(rig, task, cfg, rng, "hard")
    return HardCandidate(draw, found, note, task.start, task.target)


def _run_hard_job(job: _HardJob) -> HardCandidate:
    return job.cached or hard_candidate(job.rig, job.cfg, job.draw)


def build_suite(
    rig: RigConfig,
    cfg: SuiteConfig,
    log: Callable[[str], None] | None = None,
    journal: Path | None = None,
    workers: int = 1,
    ray: RayPool | None = None,
) -> list[SuiteTask]:
    """Draw and classify tasks until the suite has the `cfg.shape`, `cfg.push` and `cfg.hard` asked for.

    Hard candidates take minutes each: `workers` classify them side by side, and `journal` (a
    JSON-lines file) keeps every verdict as it comes, so a build that is stopped resumes where it
    was. `ray`: the candidates are Ray tasks on that cluster instead, `workers` at a time.
    Neither changes the suite: it depends on the seed alone.
    """
    rng = np.random.default_rng([cfg.seed, 0x5017E])
    want = {"shape": cfg.shape, "push": cfg.push, "hard": cfg.hard}
    out: list[SuiteTask] = []
    for _ in range(cfg.max_draws):
        if all(sum(t.kind == k for t in out) >= want[k] for k in ("shape", "push")):
            break
        task = _draw(rng, cfg, rig)
        if task is None:
            continue
        found = classify(rig, task, cfg, rng, f"{len(out):02d}")
        if found is None or sum(t.kind == found.kind for t in out) >= want[found.kind]:
            continue
        found = dataclasses.replace(found, name=f"{found.kind}-{len(out):02d}")
        out.append(found)
        if log:
            log(
                f"{found.name}: ({found.start[0]:.3f}, {found.start[1]:.3f}) → "
                f"({found.target[0]:.3f}, {found.target[1]:.3f}), random tools {found.p_tool:.0%}, "
                f"oracle {found.oracle_chamfer:.0f} px"
            )
    out += _build_hard(rig, cfg, log, journal, workers, ray)
    short = {k: (sum(t.kind == k for t in out), want[k]) for k in KINDS if want[k]}
    if any(have < wanted for have, wanted in short.values()):
        counts = ", ".join(f"{have} of {wanted} {k}" for k, (have, wanted) in short.items())
        raise SuiteError(
            f"only {counts} tasks after {cfg.max_draws} draws (seed {cfg.seed}): raise "
            "max_draws, or ask for fewer tasks; a short suite would judge the target on too few"
        )
    return out


def _build_hard(
    rig: RigConfig,
    cfg: SuiteConfig,
    log: Callable[[str], None] | None,
    journal: Path | None,
    workers: int,
    ray: RayPool | None = None,
) -> list[SuiteTask]:
    if not cfg.hard:
        return []
    cached = read_journal(journal, cfg) if journal is not None else {}
    if cached and log:
        log(f"resuming: {len(cached)} draws already classified in {journal}")
    lock = threading.Lock()

    def keep(job: _HardJob, got: HardCandidate) -> None:
        """Every verdict as it comes (in any order): into the journal, and said."""
        if job.cached is not None:
            return
        with lock:
            if journal is not None:
                with journal.open("a") as f:
                    f.write(json.dumps(dataclasses.asdict(got)) + "\n")
            if got.start is not None and got.target is not None and log:
                (sx, sy), (tx, ty) = got.start, got.target
                log(
                    f"hard draw {got.draw}: ({sx:.3f}, {sy:.3f}) → ({tx:.3f}, {ty:.3f}): {got.note}"
                )

    if journal is not None and not journal.exists():
        journal.write_text(json.dumps(_journal_header(cfg)) + "\n")
    elif journal is not None and not journal.read_bytes().endswith(b"\n"):
        with journal.open("a") as f:
            f.write("\n")  # a line cut short by a kill stays alone (and is skipped)
    jobs = (_HardJob(rig, cfg, d, cached.get(d)) for d in range(cfg.max_draws))
    out: list[SuiteTask] = []
    results = ordered_map(
        _run_hard_job, jobs, workers, on_done=keep, ray=ray, label=lambda j: f"hard draw {j.draw}"
    )
    try:
        for got in results:
            if got.task is not None:
                out.append(dataclasses.replace(got.task, name=f"hard-{len(out):02d}"))
                if log:
                    log(f"{out[-1].name} is draw {got.draw} ({len(out)} of {cfg.hard} found)")
                if len(out) >= cfg.hard:
                    break
    finally:
        results.close()
    return out


JOURNAL_SCHEMA = "toolstudio-suite-journal/1"


def _journal_header(cfg: SuiteConfig) -> dict:
    return {"schema": JOURNAL_SCHEMA, "config": dataclasses.asdict(cfg)}


def journal_config(path: Path) -> SuiteConfig:
    """The config a journal was written for (to read a build still in progress)."""
    try:
        header = json.loads(Path(path).read_text().splitlines()[0])
        return _config_from_dict(header["config"])
    except (OSError, ValueError, IndexError, KeyError, TypeError) as exc:
        raise SuiteError(f"{path} is not a readable suite journal ({exc})") from exc


def read_journal(path: Path, cfg: SuiteConfig) -> dict[int, HardCandidate]:
    """The draws a stopped build already classified; a journal of another config is refused."""
    if not path.exists():
        return {}
    lines = [ln for ln in path.read_text().splitlines() if ln.strip()]
    try:
        header = json.loads(lines[0]) if lines else {}
    except ValueError:
        header = {}
    # JSON turns tuples into lists: compare through the same round trip
    if header != json.loads(json.dumps(_journal_header(cfg))):
        raise SuiteError(
            f"{path} is a journal of another suite build (its config differs); "
            "delete it or build into another --out"
        )
    done: dict[int, HardCandidate] = {}
    for ln in lines[1:]:
        try:
            raw = json.loads(ln)
        except ValueError:
            continue  # a line cut short by a kill: that draw runs again
        task = raw.get("task")
        done[int(raw["draw"])] = HardCandidate(
            int(raw["draw"]),
            None if task is None else _task_from_dict(task),
            str(raw["note"]),
            None if raw.get("start") is None else (raw["start"][0], raw["start"][1]),
            None if raw.get("target") is None else (raw["target"][0], raw["target"][1]),
        )
    return done


def save_suite(tasks: list[SuiteTask], cfg: SuiteConfig, path: Path) -> None:
    doc = {
        "schema": SCHEMA,
        "config": dataclasses.asdict(cfg),
        "tasks": [dataclasses.asdict(t) for t in tasks],
    }
    write_text(path, json.dumps(doc, indent=2))


def load_suite(path: Path) -> tuple[list[SuiteTask], SuiteConfig]:
    """A saved suite and the config that built it; anything malformed is refused, naming it."""
    try:
        doc = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise SuiteError(f"cannot read task suite {path}: {exc}") from exc
    if not isinstance(doc, dict) or doc.get("schema") != SCHEMA:
        raise SuiteError(f"{path} is not a toolstudio task suite (schema {SCHEMA})")
    try:
        cfg = _config_from_dict(doc["config"])
        tasks = [_task_from_dict(t) for t in doc["tasks"]]
    except (KeyError, TypeError, ValueError) as exc:
        raise SuiteError(
            f"task suite {path} is corrupt ({exc!r}); rebuild it with benchmarks/task_suite.py"
        ) from exc
    names = [t.name for t in tasks]
    if not tasks or len(set(names)) != len(names):
        raise SuiteError(f"task suite {path} has no tasks or repeats a name: {names}")
    return tasks, cfg


def _config_from_dict(config: dict) -> SuiteConfig:
    raw = dict(config)
    for key in ("distance", "start_x", "start_y", "hard_distance"):
        if key in raw:
            raw[key] = tuple(raw[key])
    return SuiteConfig(**raw)


def _task_from_dict(t: dict) -> SuiteTask:
    if t["kind"] not in KINDS:
        raise ValueError(f"task {t.get('name')!r}: kind {t['kind']!r} is not one of {KINDS}")
    xy: dict[str, Any] = {}
    for key in ("start", "target"):
        v = tuple(float(x) for x in t[key])
        if len(v) != 2 or not np.all(np.isfinite(v)):
            raise ValueError(f"task {t.get('name')!r}: {key} {t[key]!r} is not two finite numbers")
        xy[key] = v
    numbers: dict[str, Any] = {
        k: float(t[k]) for k in ("p_tool", "p_pair", "oracle_chamfer", "oracle_success")
    }
    solution = t.get("solution")
    if solution is not None and not (
        isinstance(solution, dict) and {"wire", "theta_start", "theta_end"} <= solution.keys()
    ):
        raise ValueError(f"task {t.get('name')!r}: solution needs wire, theta_start, theta_end")
    return SuiteTask(name=str(t["name"]), kind=t["kind"], **xy, **numbers, solution=solution)
