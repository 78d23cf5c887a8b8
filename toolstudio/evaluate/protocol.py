"""The paper's evaluation protocol ("Evaluation of Optimization Phase"), in the simulator.

Per task: optimise tool and trajectory, fabricate the wire, re-optimise the trajectory for the
fabricated wire, and execute it `trials` times; random tools, the oracle, random search and
do-nothing are scored by the same executions. Every method is executed on the same seeds (common
random numbers), so a difference between methods is not a difference in luck, and every artefact
an entry's numbers come from is saved beside it, so `evaluate.json` can be recomputed by
re-executing them (`reexecute_entry`). The protocol, multi-task cross tables and the decisions
(a tool that cannot be fabricated, a task out of reach): docs/evaluation.md.

Here is the order of the protocol (`Evaluation.run`); its settings are `evaluate.config`, each
step standing alone is `evaluate.steps`, the document it writes `evaluate.document`, and the
methods it compares (baselines, the oracle, random search) and the report are modules of their
own.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

from toolstudio.atomic import write_text
from toolstudio.config import RigConfig
from toolstudio.describe import EXECUTION_SCHEMA_VERSION
from toolstudio.evaluate.baselines import random_tools
from toolstudio.evaluate.config import EvaluateConfig, EvaluateError
from toolstudio.evaluate.document import (
    ALL,
    SCHEMA,
    cross_table,
    evaluation_document,
    task_document,
    task_line,
    task_verdict,
    task_verdict_text,
)
from toolstudio.evaluate.sim_objective import do_nothing_chamfer
from toolstudio.evaluate.steps import EvaluationStep, Log, OrderedMap, Step, Steps, ToolRecord
from toolstudio.execute import Perturbation, TaskExecution, execute_task
from toolstudio.layout import Layout, Task
from toolstudio.model import ToolNet
from toolstudio.optimize.reach import check_task
from toolstudio.results import write_image
from toolstudio.rig.backends import simulator
from toolstudio.wire import Wire, rasterize
from toolstudio.world import world_rig_from_json


class Evaluation(Steps):
    """One run of the protocol on one layout into one directory (see the module docstring);
    `parallel` runs its independent steps (None: one after another here)."""

    def _steps(self, jobs: list[Step], labels: list[str]) -> list[Any]:
        """The protocol's independent steps, in order: here, or through `parallel` (e.g. Ray tasks)."""
        if self.parallel is None:
            return [getattr(self, name)(*args, **kw) for name, args, kw in jobs]
        step = EvaluationStep(
            self.model, self.layout, self.cfg, str(self.out), self.model_name, self.variant_models
        )
        return self.parallel(step, jobs, labels)

    # -- the whole protocol --------------------------------------------------------------------
    def run(self) -> dict:
        """The whole protocol: random tools, steps 1–2 per tool, steps 3–4 and the baselines
        per task, then `evaluate.json`."""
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
        rand_json = [self._write_random_tool(label, w) for label, w in rand]
        tools = self._optimize_tools(multi)
        initials = {t.name: do_nothing_chamfer(self.world_rig, t) for t in layout.tasks}
        done = iter(self._steps(*self._entry_jobs(tools, rand, initials, multi)))
        tasks_out = []
        for task in layout.tasks:
            tasks_out.append(self._task_output(task, initials[task.name], tools, rand, done))
        doc = evaluation_document(
            layout,
            cfg,
            self.model_name,
            self.variant_models,
            rand_json,
            {k: r.to_json() for k, r in tools.items()},
            tasks_out,
        )
        doc["wall_s"] = time.perf_counter() - t_all
        write_text(self.out / "evaluate.json", json.dumps(doc, indent=2))
        return doc

    def _write_random_tool(self, label: str, w: Wire) -> dict[str, Any]:
        p = self.out / "random-tools" / f"{label}.json"
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(json.dumps(w.to_json(), indent=2))
        write_image(p.with_suffix(".png"), rasterize(w, self.rig) * 255)
        return {
            "label": label,
            "wire": self._rel(p),
            "image": self._rel(p.with_suffix(".png")),
            "family": w.family,
            "length_m": w.length,
        }

    def _optimize_tools(self, multi: bool) -> dict[str, ToolRecord]:
        """Steps 1–2 per variant and scope: independent optimisations, one step each."""
        tasks = self.layout.tasks
        scopes = [
            (variant, scope, scope_tasks)
            for variant in self.cfg.variants
            for scope, scope_tasks in [(t.name, (t,)) for t in tasks]
            + ([(ALL, tasks)] if multi else [])
        ]
        recs = self._steps(
            [("optimize_tool", s, {}) for s in scopes], [f"tool {v}:{s}" for v, s, _ in scopes]
        )
        return {rec.key: rec for rec in recs}

    def _entry_jobs(
        self,
        tools: dict[str, ToolRecord],
        rand: list[tuple[str, Wire]],
        initials: dict[str, float],
        multi: bool,
    ) -> tuple[list[Step], list[str]]:
        """Steps 3–4 per (task, method), then the simulator-in-the-loop baselines: one step
        each, in the order `_task_output` takes their entries."""
        jobs: list[Step] = []
        labels: list[str] = []
        for task in self.layout.tasks:
            initial = initials[task.name]
            for key, rec in tools.items():
                if multi or rec.scope == task.name:
                    extra = {
                        "tool": key,
                        "fabrication_error": rec.fabrication_error,
                        "loop": rec.loop,
                    }
                    cost_wall = rec.optimize_wall_s + rec.fabricate_wall_s
                    args = (
                        key,
                        rec.wire,
                        task,
                        rec.variant,
                        cost_wall,
                        rec.sim_calls,
                        initial,
                        extra,
                    )
                    made = {"model": rec.model, "guess": rec.u.get(task.name)}
                    jobs.append(("run_entry", args, made))
                    labels.append(f"{task.name} {key}")
            for label, w in rand:
                kw = {"initial_chamfer": initial, "extra": {"label": label}}
                jobs.append(("run_entry", (f"random:{label}", w, task, self.cfg.primary), kw))
                labels.append(f"{task.name} random:{label}")
            if self.cfg.oracle_budget > 0:
                for method in ("oracle", "random_search"):
                    jobs.append((f"{method}_entry", (task,), {}))
                    labels.append(f"{task.name} {method}")
        return jobs, labels

    def _task_output(
        self,
        task: Task,
        initial: float,
        tools: dict[str, ToolRecord],
        rand: list[tuple[str, Wire]],
        done: Iterator[Any],
    ) -> dict[str, Any]:
        """The task's part of the document, from its entries as `done` yields them."""
        multi = len(self.layout.tasks) > 1
        reach = check_task(self.rig, task)
        self.log(
            f"task {task.name}: do-nothing {initial:.0f} px"
            + ("" if reach.reachable else f" — OUT OF REACH: {reach.reason}")
        )
        entries = {k: next(done) for k, rec in tools.items() if multi or rec.scope == task.name}
        random_entries = [next(done) for _ in rand]
        t_out = task_document(task, initial, reach, entries, random_entries, self.cfg, multi)
        if self.cfg.oracle_budget > 0:
            t_out["oracle"] = next(done)
            t_out["random_search"] = next(done)
        self.log("  " + task_line(t_out))
        return t_out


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


__all__ = [  # the names callers import from here (config and document re-exported)
    "ALL",
    "SCHEMA",
    "EvaluateConfig",
    "EvaluateError",
    "Evaluation",
    "cross_table",
    "evaluate_layout",
    "reexecute_entry",
    "task_verdict",
    "task_verdict_text",
]
