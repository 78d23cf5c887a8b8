"""What the studio costs an optimisation, and how responsive the panel stays (JSON on stdout).

For each batch size B the same optimisation (variant "paper", mode "both", untrained seeded
ToolNet: the cost of a forward/backward does not depend on the weights) runs three ways:
- `bare_s`: `optimize()` with no callback;
- `controller_s`: through `StudioController` with no recording (progress copied every iteration);
- `studio_s`: through the controller with a live `StudioApp` (viser server, render thread) and
  the Rerun recording, i.e. what a user pressing Optimize gets.
Times are the optimiser's own wall time (`stats.wall_s`), so fabrication after the run is not in
them. During the studio run a GUI widget is changed every 50 ms from another thread (as a click
is) and `panel_latency_ms` is how long the change took to reach the controller (median, max).

    nice python benchmarks/studio.py [--batch 10 100] [--iters 30]

`--anytime` measures instead what a person pressing Optimize waits for, with the studio's own
settings and shipped model (loaded at start-up, as `toolstudio studio` does) and a live
`StudioApp`: seconds to the first candidate images (`first_candidates_s`: the controller holds
them; the app draws them on its next redraw) and to the first checked answer, made and
confirmed (`first_checked_s`: the closed loop's `AnswerSoFar`, or the run's verdict when round 1
ends it), with the run's whole time and verdict; medians of `--repeats`, with the load average.
Per run, for each round: when its check's last move was heard (`round_checked_s`: the round's
answer picked) and how long that check took after its last iteration (`check_s`).

    nice python benchmarks/studio.py --anytime [--layouts studio layouts/push-lateral.toml]
        [--settle S]

`--settle S` waits S seconds between start-up and the first press, as a person opening the tab
and placing START and TARGET does (the studio warms up meanwhile); 0 presses at once.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

import torch

from toolstudio.layout import Layout
from toolstudio.model import ToolNet
from toolstudio.optimize.optimizer import OptimizeConfig, Problem, optimize
from toolstudio.optimize.state import PhaseName
from toolstudio.studio.app import StudioApp
from toolstudio.studio.controller import StudioController

LAYOUT = {"name": "bench", "task": [{"name": "a", "start": [0.10, 0.40], "target": [-0.02, 0.40]}]}


def _model() -> ToolNet:
    torch.manual_seed(0)
    return ToolNet().eval()


def _controller(tmp: Path, model: ToolNet, record: bool, b: int, iters: int) -> StudioController:
    c = StudioController(
        model=model,
        layout=Layout.from_dict(LAYOUT),
        layouts_dir=tmp / "layouts",
        recordings_dir=tmp / "recordings",
        record=record,
    )
    c.set_settings(variant="paper", mode="both", batch=b, iterations=iters)
    return c


def _poke(app: StudioApp, stop: threading.Event, latencies: list[float]) -> None:
    """Change the seed widget every 50 ms the way a click does, timing its arrival."""
    seed = 0
    while not stop.is_set():
        seed = 1 - seed
        t0 = time.perf_counter()
        app.panel.seed.value = str(seed)  # a text field the studio parses
        while app.c.settings.seed != seed and time.perf_counter() - t0 < 5:
            time.sleep(0.0005)
        latencies.append((time.perf_counter() - t0) * 1000)
        time.sleep(0.05)


def bench(b: int, iters: int) -> dict:
    model = _model()
    problem = Problem.from_layout(Layout.from_dict(LAYOUT))
    cfg = OptimizeConfig(mode="both", variant="paper", batch=b, iters=iters)
    optimize(model, problem, cfg)  # warm-up
    bare = optimize(model, problem, cfg).stats["wall_s"]
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        c = _controller(tmp, model, False, b, iters)
        try:
            controller_s = c.optimize().result.extra["stats"]["wall_s"]
        finally:
            c.close()
        c = _controller(tmp, model, True, b, iters)
        with contextlib.redirect_stdout(sys.stderr):  # viser's banner: stdout is for the JSON
            app = StudioApp(c, port=0)
        stop, latencies = threading.Event(), []
        poker = threading.Thread(target=_poke, args=(app, stop, latencies), daemon=True)
        try:
            job = c.start_optimize()
            poker.start()
            run = job.result()
            stop.set()
            poker.join()
            studio_s = run.result.extra["stats"]["wall_s"]
        finally:
            with contextlib.redirect_stdout(sys.stderr):
                app.stop()
            c.close()
    return {
        "batch": b,
        "iters": iters,
        "bare_s": round(bare, 3),
        "controller_s": round(controller_s, 3),
        "studio_s": round(studio_s, 3),
        "studio_overhead": round(studio_s / bare - 1, 3),
        "panel_latency_ms": {
            "median": round(statistics.median(latencies), 2) if latencies else None,
            "max": round(max(latencies), 2) if latencies else None,
            "samples": len(latencies),
        },
    }


def _press(c: StudioController) -> dict:
    """One Optimize: when the first candidates and the first checked answer arrived, and for
    each round when its iterations ended and its check's last move was heard (the round's
    answer picked: `round_checked_s`; its check took `check_s`)."""
    seen: dict[str, float] = {}
    iterated: dict[int, float] = {}  # round → its last iteration's end
    checked: dict[int, float] = {}  # round → its check's last move heard
    last: list[object] = [None, None]  # the iteration and phase last seen (each notice, once)
    t0 = time.perf_counter()

    def watch(topic: str) -> None:
        p, now = c.progress, time.perf_counter() - t0
        if topic != "progress":
            return
        if p.candidates is not None:
            seen.setdefault("candidates", now)
        if p.answer is not None:
            seen.setdefault("checked", now)
        if p.phase is None and (p.round, p.iteration) != last[0]:
            iterated[p.round], last[0] = now, (p.round, p.iteration)
        if p.phase is not None and p.phase is not last[1]:
            last[1] = p.phase
            if p.phase.name == PhaseName.CHECKING:
                checked[p.phase.round] = now

    with c.observing(watch):
        run = c.optimize()
    total = time.perf_counter() - t0
    rounds = sorted(checked)
    return {
        "first_candidates_s": seen.get("candidates"),
        "first_checked_s": seen.get("checked", total),  # round 1 ended the run: its verdict
        "total_s": total,
        "verdict": str(run.verdict),
        "rounds": len(run.result.extra.get("stats", {}).get("loop", {}).get("rounds", [1])),
        "round_checked_s": [checked[r] for r in rounds],
        "check_s": [checked[r] - iterated.get(r, checked[r]) for r in rounds],
    }


def anytime(layout: str, repeats: int, settle: float = 0.0) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        tmp_path = Path(tmp)
        c = StudioController(
            layout=None if layout == "studio" else layout,
            layouts_dir=tmp_path / "layouts",
            recordings_dir=tmp_path / "recordings",
        )
        with contextlib.redirect_stdout(sys.stderr):
            app = StudioApp(c, port=0)
        try:
            c.load_model()
            time.sleep(settle)  # the person opening the tab and placing the task
            presses = [_press(c) for _ in range(repeats)]
        finally:
            with contextlib.redirect_stdout(sys.stderr):
                app.stop()
            c.close()
    keys = ("first_candidates_s", "first_checked_s", "total_s")
    return {
        "layout": layout,
        "settle_s": settle,
        **{k: round(statistics.median(p[k] for p in presses), 2) for k in keys},
        "runs": [{k: _rounded(v) for k, v in p.items()} for p in presses],
    }


def _rounded(v: object) -> object:
    if isinstance(v, list):
        return [_rounded(x) for x in v]
    return round(v, 2) if isinstance(v, float) else v


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batch", type=int, nargs="+", default=[10, 100])
    p.add_argument("--iters", type=int, default=30)
    p.add_argument("--anytime", action="store_true", help="time to first candidates / answer")
    p.add_argument("--layouts", nargs="+", default=["studio", "layouts/push-lateral.toml"])
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument(
        "--settle", type=float, default=0.0, help="seconds between start-up and the first press"
    )
    args = p.parse_args()
    torch.set_num_threads(2)
    if args.anytime:
        load_before = os.getloadavg()
        results = [anytime(layout, args.repeats, args.settle) for layout in args.layouts]
        out_any = {
            "machine": f"{platform.machine()} {os.cpu_count()} CPUs",
            "load_before": [round(x, 2) for x in load_before],
            "load_after": [round(x, 2) for x in os.getloadavg()],
            "results": results,
        }
        print(json.dumps(out_any, indent=2))
        return
    out = {
        "machine": f"{platform.machine()} {torch.get_num_threads()} torch threads",
        "results": [bench(b, args.iters) for b in args.batch],
    }
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
