"""The optimiser's hot path beside a plain eager PyTorch loop of the same net; JSON out.

    python benchmarks/hot_path.py [--repeats 3] [--batch 1000] [--iters 50] [--ts-batch 24]
                                  [--model PATH] [--threads 2] [--skip-toolstudio]
                                  [--skip-eager] [--device cpu|cuda]

Each repeat runs, back to back so they share the machine's load:
- `paper`: `optimize` of the paper variant, mode both, B candidates × ITERS iterations
  (Algorithm 2 included), and `paper_eager`: the same work as a plain loop: the `ToolNet`
  module in eval mode, autograd for dL/d(t, u) of the whole batch, the same Algorithm 2 and
  eq. (traj-opt) steps, PyTorch's default intra-op threads;
- `toolstudio`: the default variant's model part (`--verify 0`, one round: no simulator), its
  batch of wires × 4 starts, and `toolstudio_eager`: its arithmetic as a plain loop (per
  generation: encode the wires, 3 trajectory steps through the decoder, one scoring).

Reported: the median wall and CPU seconds of the repeats, the 1-minute load before and after
each, GFLOP (counted from the layer shapes: 2 per multiply-add, forward and input gradients),
GFLOP per CPU second, and GFLOP/s against the two cores' FMA peak (2 × 256-bit FMA per cycle per core at the
`cpu MHz` of /proc/cpuinfo) and against a measured SGEMM. Which step ran (`compiled.status()`)
and whether glibc kept freed memory are recorded, with which convolution kernels ran
(`kernels.status()`: "small_conv", or "pytorch (why)"). For `toolstudio` also its
`model_part` (`ModelPart`): the CPU seconds of its model calls alone, without the search's wire
geometry, and their GFLOP per CPU second, the figure comparable with the paper variant's. `--device cuda` runs both on the GPU
(refused in one line where torch sees none; the FMA peak is then the CPU's, not the GPU's). The
speed is never asserted in a test.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import platform
import resource
import statistics
import sys
import time
from collections.abc import Callable

import numpy as np
import torch

from toolstudio import paper
from toolstudio.checkpoint import resolve_device
from toolstudio.config import DEFAULT_RIG
from toolstudio.layout import Layout
from toolstudio.model import ToolNet, ToolNetConfig
from toolstudio.noise import add_noise_to_tool
from toolstudio.optimize import compiled, hotpath, kernels
from toolstudio.optimize.optimizer import OptimizeConfig, Problem, optimize, random_tool_images
from toolstudio.optimize.pixels import optimize_tool
from toolstudio.optimize.trajectory import limits, random_trajectories, trajectory_step

LAYOUT = {"name": "bench", "task": [{"name": "a", "start": [-0.08, 0.38], "target": [0.08, 0.38]}]}
STARTS = OptimizeConfig().starts
TRAJ_STEPS = OptimizeConfig().traj_steps


def macs(cfg: ToolNetConfig) -> dict[str, int]:
    """Multiply-adds per row of the encoder and of the decoder (head + deconvolutions)."""
    enc, size, c_in = 0, cfg.image_size, 1
    for c in cfg.channels:
        size = (size + 1) // 2
        enc += size * size * c * c_in * 9
        c_in = c
    enc += cfg.channels[-1] * cfg.bottleneck**2 * cfg.latent
    width, dec = 2 * cfg.latent + 2 * cfg.n_joints, 0
    for units in (width, *cfg.hidden, cfg.channels[-1] * cfg.bottleneck**2):
        dec += width * units
        width = units
    side, chans = cfg.bottleneck, [*reversed(cfg.channels), 1]
    for a, b in itertools.pairwise(chans):
        dec += side * side * a * b * 9  # a transposed convolution: input pixels × in × out × 9
        side *= 2
    return {"encoder": enc, "decoder": dec}


def paper_gflop(cfg: ToolNetConfig, b: int, iters: int) -> float:
    m = macs(cfg)
    per_update = 2 * (m["encoder"] + m["decoder"])  # forward + input gradients
    return 2 * b * (iters * per_update + m["encoder"] + m["decoder"]) / 1e9


def toolstudio_gflop(cfg: ToolNetConfig, wires: int, iters: int) -> float:
    m, rows = macs(cfg), wires * STARTS
    per_gen = wires * m["encoder"] + rows * m["decoder"]
    refine = TRAJ_STEPS * rows * 2 * m["decoder"]
    return 2 * ((iters + 1) * per_gen + iters * refine) / 1e9


def fma_peak_gflops(cores: int) -> float | None:
    """2 FMA units × 8 float lanes × 2 FLOP per cycle per core (AVX2), at cpuinfo's clock."""
    try:
        with open("/proc/cpuinfo") as f:
            mhz = next(float(line.split(":")[1]) for line in f if line.startswith("cpu MHz"))
    except (OSError, StopIteration, ValueError):
        return None
    return cores * 32 * mhz / 1e3


def sgemm_gflops(n: int = 1536) -> float:
    a, b = torch.rand(n, n), torch.rand(n, n)
    a @ b
    t0 = time.perf_counter()
    for _ in range(4):
        a @ b
    return 4 * 2 * n**3 / (time.perf_counter() - t0) / 1e9


def _cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def timed(fn: Callable[[], object]) -> dict[str, float]:
    load0, c0, t0 = os.getloadavg()[0], _cpu_s(), time.perf_counter()
    fn()
    if torch.cuda.is_initialized():
        torch.cuda.synchronize()
    wall, cpu = time.perf_counter() - t0, _cpu_s() - c0
    return {"wall_s": wall, "cpu_s": cpu, "load": round((load0 + os.getloadavg()[0]) / 2, 2)}


def paper_eager(
    model: ToolNet,
    problem: Problem,
    pool: np.ndarray,
    b: int,
    iters: int,
    seed: int = 0,
    device: str = "cpu",
) -> float:
    """The paper variant as a plain autograd loop on the module: the baseline (its first tools
    drawn from `pool` with Algorithm 1's noise, as `optimize(init_tools=pool)` draws them)."""
    rng = np.random.default_rng(seed)
    base = pool[rng.integers(len(pool), size=b)]
    f32 = {"dtype": torch.float32, "device": device}
    t = torch.as_tensor(add_noise_to_tool(base, rng, paper.C_add_noise, paper.C_del_noise), **f32)
    u = torch.as_tensor(random_trajectories(rng, DEFAULT_RIG, (b,)), **f32)
    s = torch.as_tensor(problem.images.s_current, **f32)[:1, None].expand(b, -1, -1, -1)
    target = torch.as_tensor(problem.images.target_blur, **f32)[:1]
    lo, hi = limits(DEFAULT_RIG, device)
    model.eval().requires_grad_(False)
    best = float("inf")
    for it in range(iters + 1):
        tv, uv = t.unsqueeze(1).requires_grad_(True), u.requires_grad_(True)
        loss = ((model(s, tv, uv)[:, 0] - target) ** 2).mean(dim=(-2, -1))
        best = min(best, float(loss.detach().min()))
        if it == iters:
            break
        g_t, g_u = torch.autograd.grad(loss.sum(), [tv, uv])
        with torch.no_grad():
            u = trajectory_step(u.detach(), g_u, lo, hi)
            t = optimize_tool(t, g_t[:, 0], workers=1)
    return best


def toolstudio_eager(
    model: ToolNet, problem: Problem, pool: np.ndarray, wires: int, iters: int, device: str = "cpu"
) -> None:
    """The toolstudio variant's model arithmetic as a plain loop (no search, no simulator; the
    wires' images drawn from `pool`, made before the timing)."""
    rng = np.random.default_rng(0)
    rows = wires * STARTS
    f32 = {"dtype": torch.float32, "device": device}
    s = torch.as_tensor(problem.images.s_current, **f32)[:1, None]
    target = torch.as_tensor(problem.images.target_blur, **f32)[:1]
    lo, hi = limits(DEFAULT_RIG, device)
    model.eval().requires_grad_(False)
    with torch.no_grad():
        z_s = model.encode_s(s).expand(rows, -1)
    for it in range(iters + 1):
        t = torch.as_tensor(pool[rng.integers(len(pool), size=wires)], **f32)
        u = torch.as_tensor(random_trajectories(rng, DEFAULT_RIG, (rows,)), **f32)
        with torch.no_grad():
            z_t = model.encode_t(t.unsqueeze(1)).repeat_interleave(STARTS, dim=0)
        for _ in range(TRAJ_STEPS if it > 0 else 0):
            u.requires_grad_(True)
            pred = model.decode(torch.cat([z_s, z_t, u], dim=1))
            loss = ((pred[:, 0] - target) ** 2).mean(dim=(-2, -1)).sum()
            (g,) = torch.autograd.grad(loss, u)
            u = trajectory_step(u.detach(), g, lo, hi)
        with torch.no_grad():
            model.decode(torch.cat([z_s, z_t, u], dim=1))


class ModelPart:
    """The main thread's CPU seconds inside the toolstudio variant's model calls: `_Search.score`
    (encode, the trajectory steps, the scoring pass) less its start penalties (the search's
    wire geometry, in Python). Wrapped here only, for the benchmark: the variant runs its
    model on the calling thread below 512 rows (`OptimizeConfig.cpu_threads`)."""

    def __init__(self) -> None:
        from toolstudio.optimize import toolstudio_variant as tv

        self.seconds, self._tv = 0.0, tv
        self._score, self._penalties = tv._Search.score, tv._Search._penalties

    def __enter__(self) -> ModelPart:
        part, score, penalties = self, self._score, self._penalties

        def timed_score(search, *a, **k):  # type: ignore[no-untyped-def]
            t0 = time.thread_time()
            try:
                return score(search, *a, **k)
            finally:
                part.seconds += time.thread_time() - t0

        def timed_penalties(search, *a, **k):  # type: ignore[no-untyped-def]
            t0 = time.thread_time()
            try:
                return penalties(search, *a, **k)
            finally:
                part.seconds -= time.thread_time() - t0

        self._tv._Search.score = timed_score  # type: ignore[method-assign]
        self._tv._Search._penalties = timed_penalties  # type: ignore[method-assign]
        return self

    def __exit__(self, *exc: object) -> None:
        self._tv._Search.score = self._score  # type: ignore[method-assign]
        self._tv._Search._penalties = self._penalties  # type: ignore[method-assign]


def toolstudio_with_model_part(
    model: ToolNet, problem: Problem, cfg: OptimizeConfig, parts: list[float]
) -> None:
    with ModelPart() as part:
        optimize(model, problem, cfg)
    parts.append(part.seconds)


def _summary(runs: list[dict[str, float]], gflop: float) -> dict[str, object]:
    wall = statistics.median(r["wall_s"] for r in runs)
    return {
        "median_wall_s": round(wall, 3),
        "median_cpu_s": round(statistics.median(r["cpu_s"] for r in runs), 3),
        "runs": [{k: round(v, 3) for k, v in r.items()} for r in runs],
        "gflop": round(gflop, 1),
        "gflops": round(gflop / wall, 1),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--batch", type=int, default=1000)
    ap.add_argument("--iters", type=int, default=50)
    ap.add_argument("--ts-batch", type=int, default=24)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--model")
    ap.add_argument("--skip-toolstudio", action="store_true")
    ap.add_argument(
        "--skip-eager", action="store_true", help="no plain eager loop (its 40-130 s at load 5-7)"
    )
    ap.add_argument("--device", choices=("cpu", "cuda"), default="cpu")
    args = ap.parse_args(argv)
    try:
        resolve_device(args.device)
    except ValueError as e:
        print(f"hot_path: {e}", file=sys.stderr)
        return 2
    dev = args.device
    torch.set_num_threads(args.threads)
    if args.model:
        from toolstudio.checkpoint import load_model

        model = load_model(args.model, rig=DEFAULT_RIG)[0]
    else:
        torch.manual_seed(0)
        model = ToolNet().eval()  # the weights do not change the cost
    model = model.to(dev)
    problem = Problem.from_layout(Layout.from_dict(LAYOUT))
    pool = random_tool_images(np.random.default_rng(0), DEFAULT_RIG, 64)
    b, iters, w = args.batch, args.iters, args.ts_batch
    cfg_p = OptimizeConfig(
        mode="both", variant="paper", batch=b, iters=iters, threads=args.threads, device=dev
    )
    cfg_t = OptimizeConfig(mode="both", batch=w, iters=iters, verify=0, rounds=1, device=dev)
    parts: list[float] = []  # the toolstudio runs' model part, CPU s of the main thread
    cases: dict[str, Callable[[], object]] = {
        "paper": lambda: optimize(model, problem, cfg_p, init_tools=pool),
        "paper_eager": lambda: paper_eager(model, problem, pool, b, iters, device=dev),
    }
    if not args.skip_toolstudio:
        cases["toolstudio"] = lambda: toolstudio_with_model_part(model, problem, cfg_t, parts)
        cases["toolstudio_eager"] = lambda: toolstudio_eager(model, problem, pool, w, iters, dev)
    if args.skip_eager:
        cases = {k: fn for k, fn in cases.items() if not k.endswith("_eager")}
    warm = OptimizeConfig(mode="both", variant="paper", batch=8, iters=1, device=dev)
    optimize(model, problem, warm)
    times: dict[str, list[dict[str, float]]] = {k: [] for k in cases}
    for _ in range(args.repeats):
        for name, fn in cases.items():
            times[name].append(timed(fn))
            print(name, json.dumps(times[name][-1]), file=sys.stderr)
    gflop = {
        "paper": paper_gflop(model.cfg, b, iters),
        "toolstudio": toolstudio_gflop(model.cfg, w, iters),
    }
    results = {k: _summary(v, gflop[k.split("_")[0]]) for k, v in times.items()}
    peak = fma_peak_gflops(args.threads)
    for r in results.values():
        r["of_fma_peak"] = round(float(r["gflops"]) / peak, 3) if peak else None  # type: ignore[arg-type]
    if parts:
        model_cpu = statistics.median(parts)
        results["toolstudio"]["model_part"] = {
            "median_cpu_s": round(model_cpu, 3),
            "runs_cpu_s": [round(v, 3) for v in parts],
            "gflop_per_cpu_s": round(gflop["toolstudio"] / model_cpu, 1),
        }
    for name in results:
        runs = results[name]["runs"]
        cpu = statistics.median(r["cpu_s"] for r in runs)  # type: ignore[union-attr]
        results[name]["gflop_per_cpu_s"] = round(gflop[name.split("_")[0]] / cpu, 1)
    for name in ("paper", "toolstudio"):
        if name in results and f"{name}_eager" in results:
            base = results[f"{name}_eager"]["median_wall_s"]
            results[name]["speedup_vs_eager"] = round(base / results[name]["median_wall_s"], 2)  # type: ignore[operator]
    out = {
        "benchmark": "hot_path",
        "device": torch.cuda.get_device_name() if dev == "cuda" else "cpu",
        "batch": b,
        "iters": iters,
        "toolstudio_wires": w,
        "machine": {
            "threads": args.threads,
            "cpus": os.cpu_count(),
            "platform": platform.platform(),
            "processor": platform.processor(),
            "torch": torch.__version__,
            "load_average_end": os.getloadavg(),
            "fma_peak_gflops": peak,
            "sgemm_gflops": round(sgemm_gflops(), 1),
        },
        "step": compiled.status(),
        "kernels": kernels.status() if dev == "cpu" else "cuda (PyTorch's)",
        "allocator_kept": hotpath.allocator_kept(),
        "results": results,
        "goal": {"paper_wall_s": 4.0},
    }
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
