"""The steps of the evaluation protocol (`evaluate.protocol`), each runnable on its own.

Steps 1–2 (`optimize_tool`: optimise a tool and its trajectory, fabricate the wire) and steps
3–4 (`run_entry`: re-optimise the trajectory for the made wire, execute it `trials` times), and
the entries of the searches with the simulator in the loop. `EvaluationStep` runs one of them
anywhere (a Ray worker): they share nothing but the files under `out`, and every one draws its
randomness from the evaluation's seed.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from toolstudio.config import RigConfig
from toolstudio.describe import EXECUTION_FILE
from toolstudio.evaluate.config import EvaluateConfig
from toolstudio.evaluate.oracle import OracleConfig, run_oracle
from toolstudio.evaluate.random_search import run_random_search
from toolstudio.evaluate.sim_objective import SearchResult
from toolstudio.execute import execute_task
from toolstudio.execution_record import execution_record, task_record, wire_info, write_execution
from toolstudio.layout import Layout, Task, slug
from toolstudio.model import ToolNet
from toolstudio.optimize.variants import variant_of
from toolstudio.results import write_image
from toolstudio.rig.backends import simulator
from toolstudio.run import RunOutcome, RunSettings, fabricate_solution, run_layout
from toolstudio.wire import Wire, rasterize
from toolstudio.world import World

Log = Callable[[str], None]
# One step of the protocol: an `Evaluation` method's name, its arguments and keyword arguments.
Step = tuple[str, tuple, dict[str, Any]]
# map(fn, items, labels) → [fn(item) ...] in the items' order, wherever each runs.
OrderedMap = Callable[[Callable[[Step], Any], Sequence[Step], Sequence[str]], list[Any]]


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


class Steps:
    """The protocol's steps on one layout into one directory, each standing alone: what one
    needs is the evaluation's settings and the files under `out`."""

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
        self.parallel = parallel  # how `Evaluation` runs its steps (a lone step runs none)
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
        d = self.out / "tools" / slug(key)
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
        d = self.out / "tasks" / slug(task.name) / slug(key)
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
        init = None if guess is None or not variant_of(variant).wires else np.asarray(guess)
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
        d = self.out / "tasks" / slug(task.name) / search.method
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
        ev = Steps(
            self.model,
            self.layout,
            self.config,
            self.out,
            self.model_name,
            variant_models=self.variant_models,
        )
        return getattr(ev, name)(*args, **kw)
