"""`toolstudio reproduce`: the paper's experiments, rerun on the simulated rig, into one report.

| paper | here |
|---|---|
| Fig. "predict" (inference on collected data) | 5 changed moves of a small dataset collected on the fly, predicted by the model |
| Fig. "optimize": Samples 1–5, tool only / trajectory only / both | those 5 moves as tasks (their own images), paper variant |
| Fig. "optimize-transition" (Samples 1 and 4) | the best final candidate's tool over the iterations (optimiser callback) |
| Tasks 1–3 vs Tool (a)–(d) (Fig. "optimize-eval") | `push-far` (far object: a straight tool), `pull-hook` (pull towards the base: a hook), `push-lateral`, plus `push-away` and `reach-far` (radial: the hard and the impossible case) |
| reversed tasks (a), (b) and both | `reversed-pushes` with the cross table |

Sizes: the full run uses the paper's constants (C_batch = 10 for the paper variant, the toolstudio
defaults, 5 trials, 4 random tools, 400-call oracle); `--quick` shrinks everything (batch 4, 3
iterations, 2 trials, 2 random tools, 40-call oracle, 2 data tools) for smoke runs — its numbers
show that the pipeline runs, not how well anything works.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import torch

from toolstudio.atomic import write_text
from toolstudio.config import RigConfig
from toolstudio.evaluate.protocol import EvaluateConfig, evaluate_layout
from toolstudio.evaluate.report import cross_markdown, methods, write_report
from toolstudio.layout import Layout, Task
from toolstudio.model import ToolNet
from toolstudio.optimize.state import IterationState
from toolstudio.optimize.variants import MODES, PAPER, VARIANTS
from toolstudio.run import RunSettings, run_layout

LAYOUTS = Path(__file__).resolve().parents[2] / "layouts"
KNOWN_FAILURES = "known-failures"  # layouts no method here does yet (their files say why)
SINGLE_TASKS = (
    ("Task 1", "push-far"),
    ("Task 2", "pull-hook"),
    ("Task 3", "push-lateral"),
    ("push away", "push-away"),
    ("out of reach", "reach-far"),
)
REVERSED = "reversed-pushes"
TRANSITION_SAMPLES = (0, 3)  # the paper shows Samples 1 and 4

Log = Callable[[str], None]


def layout_file(directory: Path, name: str) -> Path:
    """A shipped layout by name: in `directory`, or among its known failures."""
    path = directory / f"{name}.toml"
    return path if path.exists() else directory / KNOWN_FAILURES / f"{name}.toml"


@dataclass(frozen=True)
class ReproduceConfig:
    quick: bool = False
    seed: int = 0
    data_tools: int = 8
    samples: int = 5
    sample_batch: int | None = None  # paper variant for Figs. optimize / transition (10)
    sample_iters: int = 50
    evaluate: EvaluateConfig = field(default_factory=lambda: EvaluateConfig(variants=VARIANTS))
    layouts_dir: Path = LAYOUTS

    @classmethod
    def make(cls, quick: bool, seed: int = 0, device: str = "cpu") -> ReproduceConfig:
        if quick:
            # rounds 1: a smoke test (the closed loop has its own tests)
            run = RunSettings(batch=4, iters=3, verify=2, rounds=1, seed=seed, device=device)
            ev = EvaluateConfig(
                random_tools=2, trials=2, variants=VARIANTS, run=run, oracle_budget=40
            )
            return cls(True, seed, 2, 5, 4, 3, ev)
        ev = EvaluateConfig(variants=VARIANTS, run=RunSettings(seed=seed, device=device))
        return cls(False, seed, 8, 5, None, 50, ev)


@dataclass
class Sample:
    name: str
    task: Task
    s_initial: np.ndarray
    s_final: np.ndarray
    tool: np.ndarray
    wire: Any
    u: np.ndarray


def collect_samples(out: Path, cfg: ReproduceConfig, rig: RigConfig, log: Log) -> list[Sample]:
    """A small dataset collected now, and its first `samples` changed moves as Samples 1–5."""
    from toolstudio.data.dataset import Dataset
    from toolstudio.data.session import collect_dataset

    path = out / "data" / "sim.tsd"
    path.parent.mkdir(parents=True, exist_ok=True)
    summary = collect_dataset(
        path, cfg.data_tools, cfg.seed, rig, workers=1, force=True, progress=False
    )
    log(f"collected {summary.this_run['kept_moves']} moves of {cfg.data_tools} tools into {path}")
    samples: list[Sample] = []
    with Dataset.open(path) as ds:
        tools, wires = ds.tool_images(), ds.tool_wires()
        tool_ids = ds.move_tool_ids()
        changed = [m for m, meta in enumerate(ds.move_meta()) if meta["changed"]]
        # round robin over the tools, so the samples show different tools as the paper's do
        by_tool: dict[int, list[int]] = {}
        for m in changed:
            by_tool.setdefault(int(tool_ids[m]), []).append(m)
        order = [
            ms[k]
            for k in range(max(map(len, by_tool.values()), default=0))
            for ms in by_tool.values()
            if k < len(ms)
        ]
        for m in order:
            if len(samples) >= cfg.samples:
                break
            mv = ds.move(m)
            xy0, xy1 = mv.object_xy[0], mv.object_xy[-1]
            if not (np.all(np.isfinite(xy0)) and np.all(np.isfinite(xy1))):
                continue
            k = len(samples) + 1
            samples.append(
                Sample(
                    f"Sample {k}",
                    Task(
                        f"sample{k}",
                        (float(xy0[0]), float(xy0[1])),
                        (float(xy1[0]), float(xy1[1])),
                    ),
                    mv.frames[0],
                    mv.frames[-1],
                    tools[tool_ids[m]],
                    wires[tool_ids[m]],
                    np.concatenate([mv.thetas[0], mv.thetas[-1]]),
                )
            )
    return samples


def sample_layout(rig: RigConfig, s: Sample) -> Layout:
    """A sample's move as a one-task layout for the run service, which renders its task images
    from the move's start and end: the move's own first and last frames."""
    return Layout(s.task.name, (s.task,), rig)


def predict_figure(model: ToolNet, samples: list[Sample], path: Path) -> Path:
    """Fig. "predict": s_initial, t, the predicted and the actual s_final per sample."""
    s = torch.as_tensor(np.stack([x.s_initial for x in samples]), dtype=torch.float32)[:, None]
    t = torch.as_tensor(np.stack([x.tool for x in samples]), dtype=torch.float32)[:, None]
    u = torch.as_tensor(np.stack([x.u for x in samples]), dtype=torch.float32)
    with torch.no_grad():
        model.eval()
        pred = model(s, t, u)[:, 0].numpy()
    cols = ("s_initial", "tool t", "predicted", "actual s_final")
    fig, axes = plt.subplots(len(samples), 4, figsize=(7, 1.8 * len(samples)), squeeze=False)
    for i, x in enumerate(samples):
        deg = np.degrees(x.u).round(0).astype(int).tolist()
        for j, img in enumerate((x.s_initial, x.tool, pred[i], x.s_final)):
            ax = axes[i, j]
            ax.imshow(img, cmap="gray", vmin=0, vmax=1)
            ax.set_xticks([])
            ax.set_yticks([])
            if i == 0:
                ax.set_title(cols[j], fontsize=9)
        axes[i, 0].set_ylabel(f"{x.name}\nu={deg}°", fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


class ToolTrace:
    """Optimiser callback keeping every iteration's tools (copies: the arrays are reused)."""

    def __init__(self) -> None:
        self.tools: list[np.ndarray] = []

    def __call__(self, state: IterationState) -> None:
        self.tools.append(state.tools.copy())


def optimize_samples(
    model: ToolNet, samples: list[Sample], cfg: ReproduceConfig, rig: RigConfig, out: Path
) -> tuple[list[dict], Path | None]:
    """Fig. "optimize" (tool only / trajectory only / both) and Fig. "optimize-transition";
    each sample's three losses, and the transition figure's path (None: no such sample)."""
    rows, transitions = _optimize_rows(model, samples, cfg, rig)
    _optimize_figure(samples, rows, out / "optimize.png")
    trans_path = None
    if transitions:
        trans_path = out / "optimize-transition.png"
        _transition_figure(transitions, trans_path)
    losses = [{"sample": r["sample"], **{m: r[m]["loss"] for m in MODES}} for r in rows]
    return losses, trans_path


Transition = tuple[str, list[np.ndarray], int]  # sample, its best tool per iteration, best at


def _optimize_rows(
    model: ToolNet, samples: list[Sample], cfg: ReproduceConfig, rig: RigConfig
) -> tuple[list[dict[str, Any]], list[Transition]]:
    """Each sample optimised three ways (paper variant) through the run service, writing no
    files; the tool-only transitions kept."""
    rows, transitions = [], []
    for i, s in enumerate(samples):
        layout = sample_layout(rig, s)
        row: dict[str, Any] = {"sample": s.name}
        for mode in MODES:
            settings = RunSettings(
                mode=mode,
                variant=PAPER.name,
                batch=cfg.sample_batch,
                iters=cfg.sample_iters,
                seed=cfg.seed,
                device=cfg.evaluate.device,
            )
            trace = ToolTrace()
            sol = run_layout(
                layout,
                settings,
                model=model,
                tool=s.wire if mode == "trajectory" else None,
                trajectory=s.u if mode == "tool" else None,
                on_iteration=trace,
                refuse_out_of_reach=False,  # a recorded move: its tool did it
            ).answer
            row[mode] = {"tool": sol.tool, "pred": sol.predictions[0], "loss": float(sol.loss)}
            if mode == "tool" and i in TRANSITION_SAMPLES:
                steps = [tools[sol.index] for tools in trace.tools[: sol.iteration + 1]]
                transitions.append((s.name, steps, sol.iteration))
        rows.append(row)
    return rows, transitions


def _optimize_figure(samples: list[Sample], rows: list[dict[str, Any]], path: Path) -> None:
    fig, axes = plt.subplots(len(rows), 7, figsize=(12, 1.9 * len(rows)), squeeze=False)
    titles = (
        "sample t",
        "sample s_final",
        "tool only: t",
        "predicted",
        "trajectory only: predicted",
        "both: t",
        "predicted",
    )
    for i, (s, row) in enumerate(zip(samples, rows, strict=True)):
        cells = (
            s.tool,
            s.s_final,
            row["tool"]["tool"],
            row["tool"]["pred"],
            row["trajectory"]["pred"],
            row["both"]["tool"],
            row["both"]["pred"],
        )
        for j, img in enumerate(cells):
            ax = axes[i, j]
            ax.imshow(img, cmap="gray", vmin=0, vmax=1)
            ax.set_xticks([])
            ax.set_yticks([])
            if i == 0:
                ax.set_title(titles[j], fontsize=8)
        axes[i, 0].set_ylabel(s.name, fontsize=8)
        for j, mode in ((3, "tool"), (4, "trajectory"), (6, "both")):
            axes[i, j].set_xlabel(f"L={row[mode]['loss']:.4f}", fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _transition_figure(transitions: list[Transition], path: Path, n: int = 8) -> None:
    """`n` evenly spaced iterations of each transition's best tool."""
    fig, axes = plt.subplots(
        len(transitions), n, figsize=(1.6 * n, 1.9 * len(transitions)), squeeze=False
    )
    for i, (name, steps, best_it) in enumerate(transitions):
        picks = np.unique(np.linspace(0, len(steps) - 1, n).round().astype(int))
        for j in range(n):
            ax = axes[i, j]
            ax.set_xticks([])
            ax.set_yticks([])
            if j < len(picks):
                ax.imshow(steps[picks[j]], cmap="gray", vmin=0, vmax=1)
                ax.set_title(f"iter {picks[j]}", fontsize=8)
            else:
                ax.axis("off")
        axes[i, 0].set_ylabel(f"{name}\n(best at {best_it})", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _summary_rows(label: str, doc: dict) -> list[str]:
    out = []
    for t in doc["tasks"]:
        for name, e in methods(t, doc["variants"]):
            success = f"{e['success']:.0%}" if t["scored"] else "n/s"
            out.append(
                f"| {label} ({doc['layout']['name']}, {t['name']}) | {name} | "
                f"{e['mean']:.0f} ± {e['sd']:.0f} | {success} | {e['wall_s']:.1f} | "
                f"{e['sim_calls']} |"
            )
    return out


def findings(docs: list[tuple[str, dict]]) -> list[str]:
    """Plain statements computed from the numbers (no adjective is written by hand)."""
    out = []
    for label, doc in docs:
        for t in doc["tasks"]:
            where = f"{label} ({doc['layout']['name']}, task {t['name']})"
            if not t["scored"]:
                out.append(f"{where}: beyond any tool's reach — {t['reach_reason']}; not scored.")
                continue
            best_random = min((e["mean"] for e in t["random"]), default=float("nan"))
            parts = []
            for v in doc["variants"]:
                e = t["variants"][v]
                verdict = "beats" if e["mean"] < best_random else "does not beat"
                parts.append(
                    f"Tool-Net ({v}) {e['mean']:.0f} px, success {e['success']:.0%}, "
                    f"{verdict} the best random tool ({best_random:.0f} px)"
                )
            if "oracle" in t:
                parts.append(
                    f"oracle {t['oracle']['mean']:.0f} px ({t['oracle']['success']:.0%})"
                    f" in {t['oracle']['wall_s']:.0f} s / {t['oracle']['sim_calls']} "
                    f"calls; random search {t['random_search']['mean']:.0f} px"
                )
            parts.append(f"do nothing {t['initial_chamfer']:.0f} px")
            out.append(f"{where}: " + "; ".join(parts) + ".")
    return out


def reproduce(
    model: ToolNet, out: str | Path, cfg: ReproduceConfig, model_name: str, log: Log | None = None
) -> Path:
    """Run every experiment into `out` and write `out/report.md`; returns its path."""
    log = log or (lambda _m: None)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    layouts = {name: Layout.load(layout_file(cfg.layouts_dir, name)) for _, name in SINGLE_TASKS}
    layouts[REVERSED] = Layout.load(layout_file(cfg.layouts_dir, REVERSED))
    rig = layouts[REVERSED].rig
    samples = collect_samples(out, cfg, rig, log)
    if not samples:
        raise ValueError(
            f"the {cfg.data_tools}-tool dataset has no changed move with a known object position; "
            "collect more tools"
        )
    predict_figure(model, samples, out / "predict.png")
    log(f"Fig. predict: {len(samples)} samples")
    losses, trans = optimize_samples(model, samples, cfg, rig, out)
    log("Fig. optimize / optimize-transition done")
    docs: list[tuple[str, dict]] = []
    for label, name in (*SINGLE_TASKS, ("reversed tasks", REVERSED)):
        d = out / "evaluate" / name
        ev = replace(cfg.evaluate)
        doc = evaluate_layout(model, layouts[name], ev, d, model_name, log)
        write_report(doc, d)
        docs.append((label, doc))
    wall = time.perf_counter() - t0
    lines = _sample_lines(cfg, model_name, wall, losses, trans) + _task_lines(cfg.evaluate, docs)
    evaluations = {
        doc["layout"]["name"]: f"evaluate/{doc['layout']['name']}/evaluate.json" for _, doc in docs
    }
    summary = {
        "schema": "toolstudio-reproduce/1",
        "wall_s": wall,
        "quick": cfg.quick,
        "samples": losses,
        "evaluations": evaluations,
    }
    write_text(out / "reproduce.json", json.dumps(summary, indent=2))
    path = out / "report.md"
    return write_text(path, "\n".join(lines))


def _sample_lines(
    cfg: ReproduceConfig,
    model_name: str,
    wall: float,
    losses: list[dict],
    trans: Path | None,
) -> list[str]:
    """The report's head and the figures of the samples (predict, optimize, its transition)."""
    size = (
        "QUICK smoke-test sizes: these numbers show that the pipeline runs, not how well it works"
        if cfg.quick
        else "full sizes"
    )
    lines = [
        "# toolstudio reproduction of the Tool-Net paper's experiments (simulated rig)",
        "",
        f"Model `{model_name}`; seed {cfg.seed}; {size}. Total wall time {wall:.0f} s.",
        "",
        '## Prediction examples (Fig. "predict")',
        "",
        f"Changed moves of a {cfg.data_tools}-tool dataset collected for this report "
        "(`data/sim.tsd`), predicted by the model.",
        "",
        "![predict](predict.png)",
        "",
        '## Samples 1–5: tool only / trajectory only / both (Fig. "optimize"), paper variant',
        "",
        "| sample | L tool only | L trajectory only | L both |",
        "|---|---|---|---|",
        *[
            f"| {r['sample']} | {r['tool']:.4f} | {r['trajectory']:.4f} | {r['both']:.4f} |"
            for r in losses
        ],
        "",
        "![optimize](optimize.png)",
        "",
    ]
    if trans:
        lines += [
            "## Transition of the best tool over the iterations (Fig. "
            '"optimize-transition"), Samples 1 and 4, tool only',
            "",
            f"![optimize-transition]({trans.name})",
            "",
        ]
    return lines


def _task_lines(e: EvaluateConfig, docs: list[tuple[str, dict]]) -> list[str]:
    """The evaluations' part of the report: the summary table, each layout's figures, findings."""
    lines = [
        '## Tasks vs random tools (a)–(d) and the baselines (Fig. "optimize-eval")',
        "",
        f"{e.trials} perturbed executions per method and task (the same perturbations for "
        f"every method), success = d_chamfer < {e.success_chamfer:.0f} px; oracle and random "
        f"search {e.oracle_budget} simulator calls each. Wall time and simulator calls include "
        "each method's own optimization and its evaluation trials.",
        "",
        "| task | method | d_chamfer mean ± sd [px] | success | wall [s] | simulator calls |",
        "|---|---|---|---|---|---|",
    ]
    for label, doc in docs:
        lines += _summary_rows(label, doc)
    lines += [""]
    for label, doc in docs:
        name = doc["layout"]["name"]
        lines += [f"### {label}: `{name}`", "", f"![{name}](evaluate/{name}/optimize-eval.png)", ""]
        if doc.get("cross"):
            lines += [
                "Tool optimized for task (a) alone, (b) alone, and both:",
                "",
                cross_markdown(doc),
                f"![multitask](evaluate/{name}/multitask.png)",
                "",
            ]
    lines += ["## Findings (computed from the numbers above)", ""]
    lines += [f"- {f}" for f in findings(docs)]
    lines += [""]
    return lines
