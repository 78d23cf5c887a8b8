"""The paper's evaluation protocol ("Evaluation of Optimization Phase"), in the simulator.

For each task of a layout:
1. optimise tool and trajectory together (`optimize`, mode "both", for each asked variant);
2. fabricate the wire (the paper's "man-made tool": `run.fabricate_solution`, from memory);
3. re-optimise only the trajectory for the fabricated wire (mode "trajectory");
4. execute `trials` times with the perturbations of `execute` and measure d_chamfer(final,
   target): mean and variance.
Random tools (a)–(d) get steps 3–4 only; the oracle and random search (simulator in the loop)
and do-nothing are scored by the same executions. Every method is executed on the same seeds
(common random numbers: trial k of every method starts from the same perturbed pose and friction),
so differences between methods are not differences in luck.

Why one module of this size: the protocol is one sequence of steps sharing one `Evaluation`'s
state (the seeds, the simulator, the output tree); its pieces that stand alone (baselines, the
oracle, random search, the report) are modules of their own.

Multi-task layouts (several `[[task]]`) follow the paper's "Tool Shape Optimization for Multiple
Tasks": a tool is optimised for each task alone and one for all tasks together; each is
fabricated and executed on every task (trajectory re-optimised per task) → a cross table. The
task's `optimized` entry is then the tool optimised for all tasks (the layout's shared tool).

Decisions:
- A tool that cannot be fabricated (the paper variant's pixels may not touch the mount) is no
  tool: its entry is scored as not moving the object, with `fabrication_error` saying why.
- A task that `reach.check_task` flags is still run (the user sees the best anything can do) but
  is `scored: false` and the report says it is beyond any tool's reach instead of scoring it.
- Every artefact an entry's numbers come from is saved beside it (`tasks/<task>/<method>/`: the
  executed `wire.json`, `execution.json` with θ_start, θ_end, seed, perturbation and each trial),
  so `evaluate.json` can be recomputed by re-executing them (`reexecute_entry`).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from toolstudio import paper
from toolstudio.atomic import write_text
from toolstudio.config import RigConfig
from toolstudio.evaluate.baselines import do_nothing, model_pick, random_tools
from toolstudio.evaluate.oracle import DEFAULT_BUDGET, OracleConfig, run_oracle
from toolstudio.evaluate.random_search import run_random_search
from toolstudio.evaluate.sim_objective import SearchResult, do_nothing_chamfer
from toolstudio.execute import (
    EXECUTION_FILE,
    EXECUTION_SCHEMA_VERSION,
    SUCCESS_CHAMFER,
    Perturbation,
    TaskExecution,
    execute_task,
    execution_record,
    task_record,
    wire_info,
    write_execution,
)
from toolstudio.layout import Layout, Task, layout_to_dict
from toolstudio.model import ToolNet
from toolstudio.optimize.optimizer import VARIANTS
from toolstudio.optimize.reach import check_task
from toolstudio.results import FAILED_CHECK, OUT_OF_REACH, SUCCESS, Confirmation, write_image
from toolstudio.rig.backends import simulator
from toolstudio.run import RunOutcome, RunSettings, fabricate_solution, run_layout
from toolstudio.run.verdict import worst_verdict
from toolstudio.wire import Wire, rasterize
from toolstudio.world import World, world_rig_from_json

SCHEMA = "toolstudio-evaluate/1"
ALL = "all"  # scope name of the tool optimised for every task of a multi-task layout

Log = Callable[[str], None]
# One step of the protocol: an `Evaluation` method's name, its arguments and keyword arguments.
Step = tuple[str, tuple, dict[str, Any]]
# map(fn, items, labels) → [fn(item) ...] in the items' order, wherever each runs.
OrderedMap = Callable[[Callable[[Step], Any], Sequence[Step], Sequence[str]], list[Any]]


class EvaluateError(ValueError):
    """An evaluation that cannot run as asked; the message says what to change."""


@dataclass(frozen=True)
class EvaluateConfig:
    random_tools: int = paper.C_random_tools
    trials: int = paper.C_trials
    seed: int = 0
    variants: tuple[str, ...] = ("toolstudio",)  # the first is the primary ("optimized")
    batch: int | None = None  # None: each variant's default
    iters: int = paper.C_iter
    verify: int | None = None  # toolstudio variant's simulator check (None: its default)
    rounds: int | None = None  # toolstudio variant's closed-loop rounds (None: its default)
    oracle_budget: int = DEFAULT_BUDGET  # simulator calls of the oracle and of random search
    device: str = "cpu"
    perturbation: Perturbation = field(default_factory=Perturbation)
    success_chamfer: float = SUCCESS_CHAMFER
    # a world the model never saw (`toolstudio.world`): every execution of every method happens
    # there, with its trial model (the oracle and random search search with its rig, in pymunk
    # whatever its engine); None: the layout's rig with `perturbation`
    world: World | None = None

    @property
    def trial_model(self) -> Perturbation:
        return self.perturbation if self.world is None else self.world.perturbation

    def __post_init__(self) -> None:
        if self.trials < 1:
            raise EvaluateError(f"trials must be at least 1, got {self.trials}")
        if self.random_tools < 0:
            raise EvaluateError(f"random tools must be ≥ 0, got {self.random_tools}")
        if not self.variants or len(set(self.variants)) != len(self.variants):
            raise EvaluateError(f"variants must be distinct and not empty, got {self.variants}")
        for v in self.variants:
            if v not in VARIANTS:
                raise EvaluateError(f"unknown variant {v!r}; known: {', '.join(VARIANTS)}")
        if self.oracle_budget < 0:
            raise EvaluateError(f"the oracle budget must be ≥ 0 calls, got {self.oracle_budget}")
        if self.iters < 0:
            raise EvaluateError(f"iters must be ≥ 0, got {self.iters}")

    @property
    def primary(self) -> str:
        return self.variants[0]

    def run_settings(self, variant: str, mode: str) -> RunSettings:
        """The run service's settings for one optimisation of the protocol."""
        return RunSettings(
            mode=mode,
            variant=variant,
            batch=self.batch,
            iters=self.iters,
            seed=self.seed,
            verify=self.verify,
            rounds=self.rounds,
            device=self.device,
            world=self.world,
        )


@dataclass
class ToolRecord:
    """An optimised (both) and fabricated tool: what every task then executes."""

    key: str  # "<variant>:<scope>"
    variant: str
    scope: str  # a task name, or ALL
    wire: Wire | None  # None: fabrication failed
    result_dir: str
    fabricated: str | None
    tool_image: str
    fabricated_image: str | None
    fidelity_chamfer: float | None
    optimize_wall_s: float
    fabricate_wall_s: float
    sim_calls: int  # executions inside the optimisation (toolstudio's check)
    predicted_loss: float
    fabrication_error: str | None = None
    warnings: list[str] = field(default_factory=list)
    model: ToolNet | None = None  # closed loop: the fine-tuned model the tool was found with
    loop: dict | None = None  # closed loop: rounds and executions
    u: dict[str, list[float]] = field(default_factory=dict)  # task → the optimised trajectory

    def to_json(self) -> dict:
        d = asdict(replace(self, wire=None, model=None))
        d.pop("wire")
        d.pop("model")
        return d


def single_task_layout(layout: Layout, tasks: tuple[Task, ...], suffix: str) -> Layout:
    return Layout(f"{layout.name}-{suffix}", tasks, layout.rig, layout.description)


def _slug(key: str) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "-" for c in key)


class Evaluation:
    """One run of the protocol on one layout into one directory (see the module docstring)."""

    def __init__(
        self,
        model: ToolNet,
        layout: Layout,
        config: EvaluateConfig,
        out: str | Path,
        model_name: str,
        log: Log | None = None,
        parallel: OrderedMap | None = None,
        variant_models: Mapping[str, tuple[ToolNet, str]] | None = None,
    ) -> None:
        self.parallel = parallel
        self.model = model
        # each variant optimises with its own model (its shipped one unless --model says so)
        self.variant_models = dict(variant_models or {})
        self.layout = layout
        self.rig: RigConfig = layout.rig
        self.cfg = config
        self.out = Path(out)
        self.model_name = model_name
        self.log = log or (lambda _msg: None)
        # where every method executes: the world's rig (the model's, `self.rig`, renders tools)
        self.world_rig: RigConfig = self.rig if config.world is None else config.world.rig
        self._sim = simulator(self.world_rig, World.engine_of(config.world))

    # -- steps -------------------------------------------------------------------------------
    def optimize_tool(self, variant: str, scope: str, tasks: tuple[Task, ...]) -> ToolRecord:
        """Steps 1–2: optimise tool + trajectory for `tasks`, then fabricate the wire."""
        key = f"{variant}:{scope}"
        d = self.out / "tools" / _slug(key)
        sub = single_task_layout(self.layout, tasks, scope)
        t0 = time.perf_counter()
        run = self._run(sub, self.cfg.run_settings(variant, "both"), d / "optimize")
        sol, result = run.answer, run.result
        opt_wall = time.perf_counter() - t0
        t1 = time.perf_counter()
        made = fabricate_solution(sol, sub)
        wire, fab, fab_img, fidelity, error, warnings = None, None, None, None, None, []
        if made.report is None:
            error = made.warnings[0].removeprefix("fabrication failed: ")
        else:
            report = made.report
            wire = report.wire
            fab = d / "fabricated.json"
            fab.write_text(json.dumps(report.to_json() | {"family": "fabricated"}, indent=2))
            fab_img = d / "fabricated.png"
            write_image(fab_img, rasterize(wire, self.rig) * 255)
            fidelity = float(report.fidelity_chamfer)
            warnings = list(report.warnings)
        rec = ToolRecord(
            key=key,
            variant=variant,
            scope=scope,
            wire=wire,
            result_dir=self._rel(d / "optimize"),
            fabricated=None if fab is None else self._rel(fab),
            tool_image=self._rel(d / "optimize" / str(result.tool_image)),
            fabricated_image=None if fab_img is None else self._rel(fab_img),
            fidelity_chamfer=fidelity,
            optimize_wall_s=opt_wall,
            fabricate_wall_s=time.perf_counter() - t1,
            sim_calls=int(sol.stats.get("executions", 0)),
            predicted_loss=float(sol.loss),
            fabrication_error=error,
            warnings=warnings + list(result.warnings),
            model=sol.model,
            loop=sol.stats.get("loop"),
            u={t.name: sol.u[k].tolist() for k, t in enumerate(tasks)},
        )
        self.log(
            f"  tool {key}: L {sol.loss:.4f}, {opt_wall:.1f} s"
            + (f", fabricated (fidelity {fidelity:.0f} px)" if wire is not None else "")
            + (f", NOT fabricated: {error}" if error else "")
        )
        return rec

    def run_entry(
        self,
        key: str,
        wire: Wire | None,
        task: Task,
        variant: str,
        cost_wall_s: float = 0.0,
        cost_calls: int = 0,
        initial_chamfer: float = 0.0,
        extra: dict | None = None,
        model: ToolNet | None = None,
        guess: list[float] | None = None,
    ) -> dict:
        """Steps 3–4 for one tool on one task: trajectory-only optimisation, then `trials` runs.

        `model`: the model the tool was optimised with (a closed loop's fine-tuned one, which
        knows what the tool's checked moves did); None: the evaluation's model. `guess`: the
        trajectory the tool was optimised with, one of the toolstudio variant's starts (the
        paper variant starts from random trajectories, as written).
        """
        d = self.out / "tasks" / _slug(task.name) / _slug(key)
        d.mkdir(parents=True, exist_ok=True)
        entry: dict[str, Any] = {"method": key, "variant": variant, **(extra or {})}
        if wire is None:  # no tool was made: the object stays where it is
            trials = [float(initial_chamfer)] * self.cfg.trials
            entry |= {"no_tool": True, "predicted_loss": float("inf")}
            entry |= self._summary(trials, wall=cost_wall_s, calls=cost_calls)
            return entry
        sub = single_task_layout(self.layout, (task,), task.name)
        settings = self.cfg.run_settings(variant, "trajectory")
        t0 = time.perf_counter()
        init = None if guess is None or variant != "toolstudio" else np.asarray(guess)
        sol = self._run(sub, settings, d / "trajectory", model, tool=wire, trajectory=init).answer
        traj_wall = time.perf_counter() - t0
        th_s, th_e = sol.theta(0)
        entry |= {
            "predicted_loss": float(sol.loss),
            "trajectory_wall_s": traj_wall,
            "trajectory_sim_calls": int(sol.stats.get("executions", 0)),
        }
        return entry | self._execute(
            d,
            wire,
            th_s,
            th_e,
            task,
            wall=cost_wall_s + traj_wall,
            calls=cost_calls + int(sol.stats.get("executions", 0)),
        )

    def _run(
        self, layout: Layout, settings: RunSettings, out: Path, model: ToolNet | None = None, **kw
    ) -> RunOutcome:
        """One optimisation through the run service (a re-run evaluation replaces its files).

        Never refused for a task out of reach: the evaluation measures what every method does
        on it, the impossible case included, and scores it false (docs/optimizer.md)."""
        own, name = self.variant_models.get(settings.variant, (self.model, self.model_name))
        return run_layout(
            layout,
            settings,
            out,
            model=model or own,
            name=name,
            force=True,
            refuse_out_of_reach=False,
            **kw,
        )

    def search_entry(self, search: SearchResult, task: Task) -> dict:
        """An oracle / random-search answer, executed on the evaluation's seeds."""
        d = self.out / "tasks" / _slug(task.name) / search.method
        d.mkdir(parents=True, exist_ok=True)
        n = search.u.shape[1] // 2
        entry = {"method": search.method, "search": search.to_json()}
        return entry | self._execute(
            d, search.wire, search.u[0, :n], search.u[0, n:], task, search.wall_s, search.calls
        )

    def oracle_entry(self, task: Task) -> dict:
        """The CMA-ES oracle's answer for `task`, executed on the evaluation's seeds."""
        cfg = self.cfg
        oracle = run_oracle(
            self.world_rig,
            (task,),
            OracleConfig(budget=cfg.oracle_budget, seed=cfg.seed),
            cfg.trial_model,
        )
        return self.search_entry(oracle, task)

    def random_search_entry(self, task: Task) -> dict:
        """Random search's answer for `task` (the oracle's budget), executed the same way."""
        cfg = self.cfg
        search = run_random_search(
            self.world_rig, (task,), cfg.oracle_budget, cfg.seed, cfg.trial_model
        )
        return self.search_entry(search, task)

    def _steps(self, jobs: list[Step], labels: list[str]) -> list[Any]:
        """The protocol's independent steps, in order: here, or through `parallel` (e.g. Ray tasks)."""
        if self.parallel is None:
            return [getattr(self, name)(*args, **kw) for name, args, kw in jobs]
        step = EvaluationStep(
            self.model, self.layout, self.cfg, str(self.out), self.model_name, self.variant_models
        )
        return self.parallel(step, jobs, labels)

    def _execute(self, d: Path, wire: Wire, th_s, th_e, task: Task, wall: float, calls: int):
        (d / "wire.json").write_text(json.dumps(wire.to_json(), indent=2))
        t0 = time.perf_counter()
        ex = execute_task(
            self.world_rig,
            wire,
            th_s,
            th_e,
            task,
            self.cfg.trials,
            self.cfg.seed,
            self.cfg.trial_model,
            rig=self._sim,
        )
        exec_wall = time.perf_counter() - t0
        world = self.cfg.world
        record = execution_record(
            [task_record(task.name, th_s, th_e, ex)],
            wire_info(wire, "executed", None),
            self.cfg.trials,
            self.cfg.seed,
            self.cfg.trial_model,
            task=asdict(task),
            world=None if world is None else world.to_json(),
        )
        write_execution(d / EXECUTION_FILE, record)
        out = {
            "wire": self._rel(d / "wire.json"),
            "execution": self._rel(d / EXECUTION_FILE),
            "theta_start": record["tasks"][0]["theta_start"],
            "theta_end": record["tasks"][0]["theta_end"],
            "infeasible": int(sum(t.infeasible for t in ex.trials)),
            "events": sorted({e for t in ex.trials for e in t.events}),
            "execute_wall_s": exec_wall,
        }
        return out | self._summary(
            [float(c) for c in ex.chamfers], wall=wall + exec_wall, calls=calls + self.cfg.trials
        )

    def _summary(self, trials: list[float], wall: float, calls: int) -> dict:
        c = np.asarray(trials, dtype=float)
        return {
            "mean": float(c.mean()),
            "var": float(c.var()),
            "sd": float(c.std()),
            "success": float(np.mean(c < self.cfg.success_chamfer)),
            "trial_chamfers": [float(v) for v in c],
            "wall_s": float(wall),
            "sim_calls": int(calls),
        }

    def _rel(self, p: Path) -> str:
        return str(Path(p).relative_to(self.out))

    # -- the whole protocol --------------------------------------------------------------------
    def run(self) -> dict:
        t_all = time.perf_counter()
        cfg, layout = self.cfg, self.layout
        self.out.mkdir(parents=True, exist_ok=True)
        multi = len(layout.tasks) > 1
        self.log(
            f"evaluate {layout.name}: {len(layout.tasks)} task(s), variants "
            f"{', '.join(cfg.variants)}, {cfg.random_tools} random tools, {cfg.trials} trials"
        )
        # random tools, identical for every task (drawn from the seed alone)
        rand = random_tools(self.rig, cfg.random_tools, cfg.seed)
        rand_json = []
        for label, w in rand:
            p = self.out / "random-tools" / f"{label}.json"
            p.parent.mkdir(parents=True, exist_ok=True)
            p.write_text(json.dumps(w.to_json(), indent=2))
            write_image(p.with_suffix(".png"), rasterize(w, self.rig) * 255)
            rand_json.append(
                {
                    "label": label,
                    "wire": self._rel(p),
                    "image": self._rel(p.with_suffix(".png")),
                    "family": w.family,
                    "length_m": w.length,
                }
            )
        # steps 1–2 per variant and scope: independent optimisations, one step each
        scopes = [
            (variant, scope, tasks)
            for variant in cfg.variants
            for scope, tasks in [(t.name, (t,)) for t in layout.tasks]
            + ([(ALL, layout.tasks)] if multi else [])
        ]
        recs = self._steps(
            [("optimize_tool", s, {}) for s in scopes], [f"tool {v}:{s}" for v, s, _ in scopes]
        )
        tools: dict[str, ToolRecord] = {rec.key: rec for rec in recs}
        # steps 3–4 per (task, method), then the simulator-in-the-loop baselines: one step each
        initials = {t.name: do_nothing_chamfer(self.world_rig, t) for t in layout.tasks}
        jobs: list[Step] = []
        labels: list[str] = []
        for task in layout.tasks:
            initial = initials[task.name]
            for key, rec in tools.items():
                if multi or rec.scope == task.name:
                    extra = {
                        "tool": key,
                        "fabrication_error": rec.fabrication_error,
                        "loop": rec.loop,
                    }
                    args = (
                        key,
                        rec.wire,
                        task,
                        rec.variant,
                        rec.optimize_wall_s + rec.fabricate_wall_s,
                        rec.sim_calls,
                        initial,
                        extra,
                    )
                    jobs.append(
                        ("run_entry", args, {"model": rec.model, "guess": rec.u.get(task.name)})
                    )
                    labels.append(f"{task.name} {key}")
            for label, w in rand:
                kw = {"initial_chamfer": initial, "extra": {"label": label}}
                jobs.append(("run_entry", (f"random:{label}", w, task, cfg.primary), kw))
                labels.append(f"{task.name} random:{label}")
            if cfg.oracle_budget > 0:
                for method in ("oracle", "random_search"):
                    jobs.append((f"{method}_entry", (task,), {}))
                    labels.append(f"{task.name} {method}")
        done = iter(self._steps(jobs, labels))
        tasks_out = []
        for task in layout.tasks:
            initial = initials[task.name]
            reach = check_task(self.rig, task)
            self.log(
                f"task {task.name}: do-nothing {initial:.0f} px"
                + ("" if reach.reachable else f" — OUT OF REACH: {reach.reason}")
            )
            entries = {k: next(done) for k, rec in tools.items() if multi or rec.scope == task.name}
            random_entries = [next(done) for _ in rand]
            pick = model_pick(random_entries)
            t_out: dict[str, Any] = {
                "name": task.name,
                "start": list(task.start),
                "target": list(task.target),
                "initial_chamfer": initial,
                "reachable": reach.reachable,
                "reach_reason": reach.reason,
                "scored": reach.reachable,
                "optimized": entries[f"{cfg.primary}:{ALL if multi else task.name}"],
                "variants": {
                    v: entries[f"{v}:{ALL if multi else task.name}"] for v in cfg.variants
                },
                "random": random_entries,
                "model_picked": None
                if pick is None
                else {"label": random_entries[pick]["label"], **random_entries[pick]},
                "do_nothing": do_nothing(initial, cfg.success_chamfer),
            }
            t_out["verdict"] = task_verdict(t_out)
            t_out["verdict_text"] = task_verdict_text(t_out)
            if multi:
                t_out["optimized_alone"] = entries[f"{cfg.primary}:{task.name}"]
                t_out["cross"] = {k: e for k, e in entries.items()}
            if cfg.oracle_budget > 0:
                t_out["oracle"] = next(done)
                t_out["random_search"] = next(done)
            tasks_out.append(t_out)
            self.log("  " + _line(t_out))
        doc: dict[str, Any] = {
            "schema": SCHEMA,
            "layout": layout_to_dict(layout),
            "model": self.model_name,
            "variant_models": {
                v: self.variant_models.get(v, (None, self.model_name))[1] for v in cfg.variants
            },
            "seed": cfg.seed,
            "trials": cfg.trials,
            "variants": list(cfg.variants),
            "primary_variant": cfg.primary,
            "success_chamfer": cfg.success_chamfer,
            "perturbation": cfg.trial_model.to_json(),
            "world": None if cfg.world is None else cfg.world.to_json(),
            "oracle_budget": cfg.oracle_budget,
            "config": {k: v for k, v in asdict(cfg).items() if k not in ("perturbation", "world")},
            "random_tools": rand_json,
            "tools": {k: r.to_json() for k, r in tools.items()},
            "tasks": tasks_out,
            "verdict": worst_verdict([t["verdict"] for t in tasks_out]),
        }
        if multi:
            doc["cross"] = cross_table(doc)
        doc["wall_s"] = time.perf_counter() - t_all
        write_text(self.out / "evaluate.json", json.dumps(doc, indent=2))
        return doc


@dataclass
class EvaluationStep:
    """One protocol step run anywhere (a Ray worker): the evaluation rebuilt from what defines it.

    The steps share nothing but the files under `out`, and each draws its randomness from the
    evaluation's seed, so where and in what order they run does not change a number.
    """

    model: ToolNet
    layout: Layout
    config: EvaluateConfig
    out: str
    model_name: str
    variant_models: Mapping[str, tuple[ToolNet, str]] | None = None

    def __call__(self, job: Step) -> Any:
        name, args, kw = job
        ev = Evaluation(
            self.model,
            self.layout,
            self.config,
            self.out,
            self.model_name,
            variant_models=self.variant_models,
        )
        return getattr(ev, name)(*args, **kw)


def task_verdict(t: dict) -> str:
    """The task's verdict by the run's one rule (`results.Confirmation.passed`): out of reach,
    else whether the optimised, made wire succeeded on ≥ `CONFIRM_SUCCESS_RATE` of the
    evaluation's fresh trials (4 of 5 at the paper's 5)."""
    if not t["reachable"]:
        return OUT_OF_REACH
    return SUCCESS if _trials(t["optimized"]).passed() else FAILED_CHECK


def task_verdict_text(t: dict) -> str:
    """`task_verdict` in the words of every verdict, e.g. `success: 5 of 5 fresh trials (…)`."""
    if not t["reachable"]:
        return f"{OUT_OF_REACH}: beyond any tool's reach ({t['reach_reason']})"
    return f"{t['verdict']}: {_trials(t['optimized']).describe('fresh trials')}"


def _trials(entry: dict) -> Confirmation:
    return Confirmation(tuple(float(c) for c in entry["trial_chamfers"]))


def _line(t: dict) -> str:
    parts = [f"{t['verdict_text']}, optimized {t['optimized']['mean']:.0f} px"]
    if t["random"]:
        parts.append("random " + "/".join(f"{e['mean']:.0f}" for e in t["random"]))
    for k in ("oracle", "random_search"):
        if k in t:
            parts.append(f"{k.replace('_', ' ')} {t[k]['mean']:.0f}")
    return ", ".join(parts)


def cross_table(doc: dict) -> dict:
    """Tool (optimised for one task, or for all) × task: executed d_chamfer, per variant."""
    task_names = [t["name"] for t in doc["tasks"]]
    out = {}
    for v in doc["variants"]:
        rows = [*task_names, ALL]
        cells = [
            [doc["tasks"][j]["cross"][f"{v}:{r}"] for j in range(len(task_names))] for r in rows
        ]
        out[v] = {
            "tools": rows,
            "tasks": task_names,
            "mean": [[c["mean"] for c in row] for row in cells],
            "sd": [[c["sd"] for c in row] for row in cells],
            "success": [[c["success"] for c in row] for row in cells],
        }
    return out


def evaluate_layout(
    model: ToolNet,
    layout: Layout,
    config: EvaluateConfig,
    out: str | Path,
    model_name: str,
    log: Log | None = None,
    parallel: OrderedMap | None = None,
    variant_models: Mapping[str, tuple[ToolNet, str]] | None = None,
) -> dict:
    """Run the protocol and write `out/evaluate.json`; returns its content.

    `parallel`: how the independent steps run (None: one after another in this process).
    `variant_models`: variant → (model, name) for variants that do not use `model` (e.g. the
    paper variant's own shipped model when no --model was given).
    """
    return Evaluation(model, layout, config, out, model_name, log, parallel, variant_models).run()


def reexecute_entry(out: str | Path, entry: dict) -> TaskExecution:
    """Execute an entry again from its saved artefacts alone (wire.json + execution.json)."""
    out = Path(out)
    rec = json.loads((out / entry["execution"]).read_text())
    doc = json.loads((out / "evaluate.json").read_text())
    rig = world_rig_from_json(doc.get("world"), RigConfig.from_dict(doc["layout"]["rig"]))
    if rec.get("schema_version") != EXECUTION_SCHEMA_VERSION:
        raise EvaluateError(
            f"{entry['execution']} was written before the execution record of schema "
            f"{EXECUTION_SCHEMA_VERSION} and its trial model; run the evaluation again"
        )
    t, move = rec["task"], rec["tasks"][0]
    task = Task(t["name"], tuple(t["start"]), tuple(t["target"]))
    return execute_task(
        rig,
        Wire.load(out / entry["wire"]),
        move["theta_start"],
        move["theta_end"],
        task,
        rec["trials"],
        rec["seed"],
        Perturbation.from_json(rec["perturbation"]),
        rig=simulator(rig, (doc.get("world") or {}).get("engine", "pymunk")),
    )


__all__ = [
    "ALL",
    "EvaluateConfig",
    "EvaluateError",
    "Evaluation",
    "cross_table",
    "evaluate_layout",
    "reexecute_entry",
]
