"""The evaluation's document (`evaluate.json`): each task's entries and verdict, the cross table.

`evaluate.protocol` runs the steps; this module turns their entries into the document, so what a
verdict or a cross-table cell means is read in one place.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from toolstudio.evaluate.baselines import do_nothing, model_pick
from toolstudio.evaluate.config import EvaluateConfig
from toolstudio.layout import Layout, Task, layout_to_dict
from toolstudio.optimize.reach import Reach
from toolstudio.results import FAILED_CHECK, OUT_OF_REACH, SUCCESS, Confirmation
from toolstudio.run.verdict import worst_verdict

SCHEMA = "toolstudio-evaluate/1"
ALL = "all"  # scope name of the tool optimised for every task of a multi-task layout


def task_document(
    task: Task,
    initial: float,
    reach: Reach,
    entries: dict[str, dict],
    random_entries: list[dict],
    cfg: EvaluateConfig,
    multi: bool,
) -> dict[str, Any]:
    """One task's part of the document: every method's entry on it, and its verdict."""
    pick = model_pick(random_entries)
    scope = ALL if multi else task.name
    t_out: dict[str, Any] = {
        "name": task.name,
        "start": list(task.start),
        "target": list(task.target),
        "initial_chamfer": initial,
        "reachable": reach.reachable,
        "reach_reason": reach.reason,
        "scored": reach.reachable,
        "optimized": entries[f"{cfg.primary}:{scope}"],
        "variants": {v: entries[f"{v}:{scope}"] for v in cfg.variants},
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
    return t_out


def evaluation_document(
    layout: Layout,
    cfg: EvaluateConfig,
    model_name: str,
    variant_models: Mapping[str, tuple[Any, str]],
    random_tools: list[dict],
    tools: dict[str, dict],
    tasks: list[dict],
) -> dict[str, Any]:
    """The whole document but its wall time: settings, the tools made, the tasks, the verdict."""
    doc: dict[str, Any] = {
        "schema": SCHEMA,
        "layout": layout_to_dict(layout),
        "model": model_name,
        "variant_models": {v: variant_models.get(v, (None, model_name))[1] for v in cfg.variants},
        "seed": cfg.seed,
        "trials": cfg.trials,
        "variants": list(cfg.variants),
        "primary_variant": cfg.primary,
        "success_chamfer": cfg.success_chamfer,
        "perturbation": cfg.trial_model.to_json(),
        "world": None if cfg.world is None else cfg.world.to_json(),
        "oracle_budget": cfg.oracle_budget,
        "config": cfg.to_json(),
        "random_tools": random_tools,
        "tools": tools,
        "tasks": tasks,
        "verdict": worst_verdict([t["verdict"] for t in tasks]),
    }
    if len(layout.tasks) > 1:
        doc["cross"] = cross_table(doc)
    return doc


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


def task_line(t: dict) -> str:
    """The task's line in the log: its verdict, then each method's mean d_chamfer."""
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
