"""report.md and figures of an evaluation (`evaluate.json`), like the paper's Fig. "optimize-eval".

The table gives, per task and method, the executed d_chamfer mean ± sd, the success rate
(d_chamfer below the stated threshold: a few lost objects dominate a mean, a rate does not),
the wall time and the simulator calls the method spent (its own checks plus the evaluation's
trials), so cost sits beside quality. A task that no tool can reach is labelled so and its rows
are not scored.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from toolstudio.atomic import write_text
from toolstudio.config import RigConfig
from toolstudio.rig.sim import render_object_image

FIGURE = "optimize-eval.png"
MULTITASK_FIGURE = "multitask.png"


def methods(task: dict, variants: list[str]) -> list[tuple[str, dict]]:
    """(label, entry) in report order: optimised per variant, random, the model's pick, baselines."""
    rows: list[tuple[str, dict]] = []
    for v in variants:
        rows.append((f"Tool-Net optimized ({v})", task["variants"][v]))
    if "optimized_alone" in task:
        rows.append(
            (f"Tool-Net, tool for this task alone ({variants[0]})", task["optimized_alone"])
        )
    for e in task["random"]:
        rows.append((f"random tool ({e['label']})", e))
    if task.get("model_picked"):
        rows.append(
            (
                f"model's pick of the random tools: ({task['model_picked']['label']})",
                task["model_picked"],
            )
        )
    if "oracle" in task:
        rows.append(("oracle: CMA-ES, simulator in the loop", task["oracle"]))
        rows.append(("random search, same simulator calls", task["random_search"]))
    rows.append(("do nothing", task["do_nothing"]))
    return rows


def _cell(e: dict) -> str:
    return f"{e['mean']:.0f} ± {e['sd']:.0f}"


def table(doc: dict) -> str:
    thr = doc["success_chamfer"]
    lines = [
        f"| task | method | d_chamfer mean ± sd [px] | success (< {thr:.0f} px) | wall [s] "
        "| simulator calls |",
        "|---|---|---|---|---|---|",
    ]
    for t in doc["tasks"]:
        for label, e in methods(t, doc["variants"]):
            success = f"{e['success']:.0%}" if t["scored"] else "not scored (out of reach)"
            note = " (no tool: fabrication failed)" if e.get("no_tool") else ""
            lines.append(
                f"| {t['name']} | {label}{note} | {_cell(e)} | {success} | {e['wall_s']:.1f} "
                f"| {e['sim_calls']} |"
            )
    return "\n".join(lines)


def cross_markdown(doc: dict) -> str:
    out = []
    for v, c in doc.get("cross", {}).items():
        out.append(
            f"Variant {v}: rows are the tool (optimized for one task, or for all), columns "
            "the task it is executed on; d_chamfer mean ± sd [px], success rate.\n"
        )
        out.append("| tool \\ task | " + " | ".join(c["tasks"]) + " |")
        out.append("|---" * (len(c["tasks"]) + 1) + "|")
        for i, tool in enumerate(c["tools"]):
            cells = [
                f"{c['mean'][i][j]:.0f} ± {c['sd'][i][j]:.0f} ({c['success'][i][j]:.0%})"
                for j in range(len(c["tasks"]))
            ]
            name = "all tasks" if tool == "all" else f"task {tool} alone"
            out.append(f"| {name} | " + " | ".join(cells) + " |")
        out.append("")
    return "\n".join(out)


def task_picture(rig: RigConfig, start, target) -> np.ndarray:
    """RGB: the object at its start (white) and its target (red)."""
    s = render_object_image(rig, start).astype(bool)
    g = render_object_image(rig, target).astype(bool)
    img = np.zeros((*s.shape, 3), np.float32)
    img[s] = (1.0, 1.0, 1.0)
    img[g] = (0.9, 0.1, 0.1)
    img[s & g] = (1.0, 0.6, 0.6)
    return img


def _png(out: Path, rel: str | None) -> np.ndarray | None:
    if not rel:
        return None
    img = cv2.imread(str(out / rel), cv2.IMREAD_GRAYSCALE)
    return None if img is None else img


def figure(doc: dict, out: Path, path: Path) -> Path:
    rig = RigConfig.from_dict(doc["layout"]["rig"])
    tasks = doc["tasks"]
    primary = doc["primary_variant"]
    multi = len(tasks) > 1
    fig, axes = plt.subplots(
        len(tasks),
        4,
        figsize=(13, 2.9 * len(tasks)),
        squeeze=False,
        gridspec_kw={"width_ratios": [1, 1, 1, 3.2]},
    )
    for i, t in enumerate(tasks):
        key = f"{primary}:{'all' if multi else t['name']}"
        tool = doc["tools"][key]
        axes[i, 0].imshow(task_picture(rig, t["start"], t["target"]))
        reach = "" if t["reachable"] else "\nout of reach"
        axes[i, 0].set_title(f"task {t['name']}: start → target{reach}", fontsize=9)
        for ax, rel, title in (
            (axes[i, 1], tool["tool_image"], f"optimized ({primary})"),
            (axes[i, 2], tool["fabricated_image"], "fabricated wire"),
        ):
            img = _png(out, rel)
            if img is None:
                ax.text(0.5, 0.5, "not fabricated", ha="center", va="center", fontsize=8)
            else:
                ax.imshow(img, cmap="gray", vmin=0, vmax=255)
            ax.set_title(title, fontsize=9)
        for ax in axes[i, :3]:
            ax.set_xticks([])
            ax.set_yticks([])
        rows = [(lbl, e) for lbl, e in methods(t, doc["variants"]) if lbl != "do nothing"]
        names = [_short(lbl) for lbl, _ in rows]
        means = [e["mean"] for _, e in rows]
        sds = [e["sd"] for _, e in rows]
        colors = [_color(lbl) for lbl, _ in rows]
        ax = axes[i, 3]
        ax.bar(range(len(rows)), means, yerr=sds, color=colors, capsize=3)
        ax.axhline(t["initial_chamfer"], color="k", ls="--", lw=1, label="do nothing")
        ax.axhline(doc["success_chamfer"], color="g", ls=":", lw=1, label="success threshold")
        ax.set_xticks(range(len(rows)))
        ax.set_xticklabels(names, rotation=30, ha="right", fontsize=8)
        ax.set_ylabel("executed d_chamfer [px]", fontsize=8)
        if i == 0:
            ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def multitask_figure(doc: dict, path: Path) -> Path | None:
    cross = doc.get("cross", {}).get(doc["primary_variant"])
    if not cross:
        return None
    tools, tasks = cross["tools"], cross["tasks"]
    fig, ax = plt.subplots(figsize=(2 + 1.8 * len(tasks), 3.2))
    w = 0.8 / len(tools)
    for i, tool in enumerate(tools):
        x = np.arange(len(tasks)) + (i - (len(tools) - 1) / 2) * w
        ax.bar(
            x,
            cross["mean"][i],
            w,
            yerr=cross["sd"][i],
            capsize=3,
            label="tool for all tasks" if tool == "all" else f"tool for task {tool}",
        )
    ax.axhline(doc["success_chamfer"], color="g", ls=":", lw=1)
    ax.set_xticks(range(len(tasks)))
    ax.set_xticklabels([f"task {t}" for t in tasks])
    ax.set_ylabel("executed d_chamfer [px]")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _short(label: str) -> str:
    if label.startswith("Tool-Net optimized"):
        return label.replace("Tool-Net optimized ", "optimized ")
    if label.startswith("Tool-Net, tool for this task alone"):
        return "optimized, alone"
    if label.startswith("random tool"):
        return label.replace("random tool ", "tool ")
    if label.startswith("model's pick"):
        return "model's pick " + label.rsplit(" ", 1)[-1]
    if label.startswith("oracle"):
        return "oracle (CMA-ES)"
    return label.split(",")[0]


def _color(label: str) -> str:
    if label.startswith("Tool-Net"):
        return "tab:blue"
    if label.startswith("oracle") or label.startswith("random search"):
        return "tab:purple"
    if label.startswith("model's pick"):
        return "tab:orange"
    return "tab:gray"


def markdown(doc: dict, figure_rel: str, multitask_rel: str | None, heading: str = "#") -> str:
    lay = doc["layout"]
    lines = [
        f"{heading} Evaluation of `{lay['name']}`",
        "",
        lay.get("description", ""),
        "",
        f"Model: `{doc['model']}`. Seed {doc['seed']}, {doc['trials']} perturbed executions per "
        f"method and task (the same perturbations for every method). Success: executed d_chamfer "
        f"< {doc['success_chamfer']:.0f} px (≈ 2 cm for this object). Optimizer variants: "
        f"{', '.join(doc['variants'])}; random tools' trajectories by the {doc['primary_variant']} "
        f"variant. Oracle and random search: {doc['oracle_budget']} simulator calls each "
        "(search), then the same executions.",
        "",
    ]
    for t in doc["tasks"]:
        if not t["reachable"]:
            lines += [
                f"**Task {t['name']} is beyond any tool's reach** (`reach.check_task`): "
                f"{t['reach_reason']}. Its rows are shown for completeness, not scored.",
                "",
            ]
    lines += [table(doc), "", f"![optimize-eval]({figure_rel})", ""]
    if doc.get("cross"):
        lines += [
            f"{heading}# Tool optimized for each task alone vs for all tasks",
            "",
            cross_markdown(doc),
        ]
        if multitask_rel:
            lines += [f"![multitask]({multitask_rel})", ""]
    return "\n".join(lines)


def write_report(doc: dict[str, Any], out: str | Path) -> Path:
    """report.md + optimize-eval.png (+ multitask.png) in `out` (the evaluation directory)."""
    out = Path(out)
    figure(doc, out, out / FIGURE)
    multi = multitask_figure(doc, out / MULTITASK_FIGURE)
    text = markdown(doc, FIGURE, MULTITASK_FIGURE if multi else None)
    path = out / "report.md"
    return write_text(path, text)
