"""Training throughput of Tool-Net on this machine: prints one JSON object.

    python benchmarks/train.py [--threads 2] [--steps 30] [--compile] [--data recordings/x.tsd]
                               [--loss-check STEPS]

What it measures (batch C_batch^train = 100 unless --batch):
- `step`: samples/s of forward + backward + Adam on ready tensors, per variant: eager fp32,
  channels_last, bf16 autocast, fused Adam, bf16 + fused Adam (what `toolstudio train` uses
  with precision "auto" on a CPU with native bf16), optionally torch.compile (+ its compile time);
- `batch_ms`: the cost of preparing one batch: Algorithm 1 dense vs `ToolNoise`, light noise,
  blur per batch vs precomputed targets, tensor assembly;
- `loop`: samples/s of the real training loop pieces (ToolNoise + as_batch + train_step) on a
  dataset's samples (--data) or synthetic ones;
- `loss_check` (--loss-check N, needs --data): validation MSE after N steps from the same
  initial weights and batches in fp32 and in bf16, to show bf16 does not harm the loss.
Numbers are best-of-repeats (the machine is shared; `load_avg` says how busy it was).

    python benchmarks/train.py --versus-plain [--repeats 3] [--steps 20]

`--versus-plain` times, alternating and as medians of --repeats: a plain eager PyTorch loop of
the same net on the same in-RAM samples (a `torch.utils.data.Dataset` drawing Algorithm 1 noise
per sample, a shuffling `DataLoader`, default Adam, `loss.item()` every step: what one writes
first), toolstudio's training loop (`Batches.jobs` → `SplitArrays.batch` → `Stepper`), and the
closed loop's `fine_tune` between rounds, each in samples/s; target: the loop ≥ 1.3× the plain
one, fine-tuning no slower per sample than the loop. `--device cuda` runs the three on the GPU
(refused in one line, exit 2, where torch sees none); the other measurements are the CPU's.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

import numpy as np
import torch

from toolstudio.checkpoint import resolve_device
from toolstudio.imaging import blur_batch
from toolstudio.model import ToolNet
from toolstudio.noise import ToolNoise, add_noise_to_tool
from toolstudio.training.data import SplitArrays, as_batch
from toolstudio.training.epochs import train_step
from toolstudio.training.loop import init_output_bias, make_optimizer, target_mean

CPU = torch.device("cpu")


def _synced(dev: torch.device) -> float:
    """perf_counter once the device's queued work is done (a GPU step returns before it ends)."""
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)
    return time.perf_counter()


def synthetic(n: int, rng: np.random.Generator) -> SplitArrays:
    from toolstudio.config import DEFAULT_RIG
    from toolstudio.rig.sim import render_object_image
    from toolstudio.wire import random_wire, rasterize

    tools = np.stack([rasterize(random_wire(rng, DEFAULT_RIG), DEFAULT_RIG) for _ in range(20)])
    xy = np.c_[rng.uniform(-0.15, 0.15, 64), rng.uniform(0.25, 0.45, 64)]
    objects = np.stack([render_object_image(DEFAULT_RIG, p) for p in xy])
    s_i, s_f = objects[rng.integers(0, 64, n)], objects[rng.integers(0, 64, n)]
    return SplitArrays(
        index=np.arange(n),
        s_initial=s_i,
        target=blur_batch(s_f).astype(np.float16),
        tool_key=rng.integers(0, len(tools), n),
        u=rng.uniform(-0.8, 0.8, (n, 4)).astype(np.float32),
        changed=np.ones(n, bool),
        tools=tools,
    )


def best_rate(fn, n_samples: int, steps: int, repeats: int = 3) -> dict:
    rates = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(steps):
            fn()
        rates.append(steps * n_samples / (time.perf_counter() - t0))
    return {"best": round(max(rates)), "median": round(statistics.median(rates))}


def step_variants(arr: SplitArrays, bs: int, steps: int, use_compile: bool) -> dict:
    idx = np.arange(bs)
    s, t, u, y = as_batch(arr, idx, None, CPU)
    out = {}

    def make(precision="fp32", channels_last=False, fused=False, compiled=False):
        torch.manual_seed(0)
        model = ToolNet()
        opt = (
            make_optimizer(model, 1e-3, CPU)
            if fused
            else torch.optim.Adam(model.parameters(), lr=1e-3)
        )
        ss, tt = s, t
        if channels_last:
            model = model.to(memory_format=torch.channels_last)
            ss = s.contiguous(memory_format=torch.channels_last)
            tt = t.contiguous(memory_format=torch.channels_last)
        net = torch.compile(model) if compiled else model
        t0 = time.perf_counter()
        train_step(net, opt, (ss, tt, u, y), precision)  # warm-up (and compilation)
        warm = time.perf_counter() - t0
        for _ in range(2):
            train_step(net, opt, (ss, tt, u, y), precision)
        return (lambda: train_step(net, opt, (ss, tt, u, y), precision)), warm

    variants = {
        "eager_fp32": {},
        "channels_last_fp32": {"channels_last": True},
        "bf16_autocast": {"precision": "bf16"},
        "fused_adam_fp32": {"fused": True},
        "bf16_fused_adam": {"precision": "bf16", "fused": True},
        "bf16_fused_channels_last": {"precision": "bf16", "fused": True, "channels_last": True},
    }
    if use_compile:
        variants["compile_fp32"] = {"compiled": True}
        variants["compile_bf16_fused"] = {"compiled": True, "precision": "bf16", "fused": True}
    for name, kw in variants.items():
        try:
            fn, warm = make(**kw)
            out[name] = {**best_rate(fn, bs, steps), "first_step_s": round(warm, 2)}
        except Exception as exc:  # a variant this build cannot run is reported, not fatal
            out[name] = {"error": f"{type(exc).__name__}: {str(exc).splitlines()[0][:200]}"}
    return out


def batch_costs(arr: SplitArrays, bs: int, rng: np.random.Generator) -> dict:
    idx = rng.integers(0, len(arr), bs)
    tools = arr.tools[arr.tool_key[idx]]
    paper_noise = ToolNoise(arr.tools, "paper", 30, 30)
    light = ToolNoise(arr.tools, "light", 5, 5)
    s_final = (arr.target[idx] > 0.99).astype(np.uint8)

    def ms(fn, n=50) -> float:
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        return round((time.perf_counter() - t0) / n * 1e3, 3)

    return {
        "algorithm1_dense": ms(lambda: add_noise_to_tool(tools, rng)),
        "algorithm1_ToolNoise": ms(lambda: paper_noise(arr.tool_key[idx], rng)),
        "light_ToolNoise": ms(lambda: light(arr.tool_key[idx], rng)),
        "blur_per_batch": ms(lambda: blur_batch(s_final), 10),
        "assemble_precomputed": ms(lambda: as_batch(arr, idx, tools, CPU)),
    }


def loop_rate(arr: SplitArrays, bs: int, steps: int, precision: str) -> dict:
    rng = np.random.default_rng(0)
    torch.manual_seed(0)
    model = ToolNet()
    opt = make_optimizer(model, 1e-3, CPU)
    noise = ToolNoise(arr.tools, "paper", 30, 30)

    def one():
        idx = rng.integers(0, len(arr), bs)
        batch = as_batch(arr, idx, noise(arr.tool_key[idx], rng), CPU)
        train_step(model, opt, batch, precision)

    for _ in range(3):
        one()
    return best_rate(one, bs, steps)


def loss_check(arr: SplitArrays, val: SplitArrays, bs: int, steps: int) -> dict:
    from toolstudio.training.evaluation import predict

    out = {}
    for precision in ("fp32", "bf16"):
        rng = np.random.default_rng(0)
        torch.manual_seed(0)
        model = ToolNet()
        init_output_bias(model, target_mean(arr))  # as `toolstudio train` starts
        opt = make_optimizer(model, 1e-3, CPU)
        noise = ToolNoise(arr.tools, "paper", 30, 30)
        model.train()
        t0 = time.perf_counter()
        for _ in range(steps):
            idx = rng.integers(0, len(arr), bs)
            train_step(
                model, opt, as_batch(arr, idx, noise(arr.tool_key[idx], rng), CPU), precision
            )
        wall = time.perf_counter() - t0
        preds, sse = predict(model, val, np.arange(len(val)), CPU)
        out[precision] = {"val_mse": sse / preds.size, "wall_s": round(wall, 1)}
    return out


class PlainSamples(torch.utils.data.Dataset):
    """The same in-RAM samples served one at a time, Algorithm 1 noise per sample."""

    def __init__(self, arr: SplitArrays, seed: int = 0) -> None:
        self.arr, self.rng = arr, np.random.default_rng(seed)

    def __len__(self) -> int:
        return len(self.arr)

    def __getitem__(self, i: int) -> tuple[torch.Tensor, ...]:
        a = self.arr
        t = add_noise_to_tool(a.tools[a.tool_key[i]], self.rng)
        return (
            torch.from_numpy(a.s_initial[i]).float()[None],
            torch.from_numpy(t).float()[None],
            torch.from_numpy(a.u[i]),
            torch.from_numpy(a.target[i].astype(np.float32))[None],
        )


def plain_loop(arr: SplitArrays, bs: int, steps: int, dev: torch.device = CPU) -> float:
    """samples/s of the plain eager loop: DataLoader, default Adam, .item() every step."""
    torch.manual_seed(0)
    model = ToolNet().to(dev)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    loader = torch.utils.data.DataLoader(PlainSamples(arr), batch_size=bs, shuffle=True)
    batches = iter(loader)
    model.train()

    def one() -> None:
        s, t, u, y = (x.to(dev) for x in next(batches))
        loss = torch.nn.functional.mse_loss(model(s, t, u), y)
        opt.zero_grad()
        loss.backward()
        opt.step()
        loss.item()

    one()  # warm-up
    t0 = _synced(dev)
    for _ in range(steps):
        one()
    return steps * bs / (_synced(dev) - t0)


def toolstudio_loop(arr: SplitArrays, bs: int, steps: int, dev: torch.device = CPU) -> float:
    """samples/s of `toolstudio train`'s steps: Batches.jobs (ToolNoise) → batch → Stepper."""
    from toolstudio.training.config import TrainConfig
    from toolstudio.training.epochs import Batches, Learner, Stepper

    cfg = TrainConfig(batch_size=bs)
    torch.manual_seed(0)
    model = ToolNet().to(dev)
    stepper = Stepper(model, make_optimizer(model, cfg.lr, dev), "fp32")
    learner = Learner(
        model, model, stepper.optimizer, np.random.default_rng(0), ToolNoise(arr.tools)
    )
    batches = Batches.plan(len(arr), cfg, None)
    model.train()

    def jobs():
        while True:
            yield from batches.jobs(learner.rng.permutation(len(arr)), arr, learner)

    feed = jobs()
    for _ in range(2):  # warm-up (and compilation, where it compiles)
        stepper.step(arr.batch(*next(feed), dev))
    t0 = _synced(dev)
    losses = [stepper.step(arr.batch(*next(feed), dev)) for _ in range(steps)]
    float(torch.stack(losses).sum())  # the loop reads its losses once per epoch
    return steps * bs / (_synced(dev) - t0)


def fine_tune_rate(arr: SplitArrays, steps: int, dev: torch.device = CPU) -> float:
    """samples/s of the closed loop's fine-tuning between rounds, on the same samples."""
    from toolstudio.optimize.closed_loop import LoopConfig, fine_tune

    class Executed:  # what `fine_tune` reads of an Experience
        def arrays(self) -> SplitArrays:
            return arr

    cfg = LoopConfig(steps=steps, epochs=1e9)
    torch.manual_seed(0)
    model = ToolNet().to(dev)
    fine_tune(model, Executed(), LoopConfig(steps=2), np.random.default_rng(0), dev)  # warm-up
    t0 = _synced(dev)
    fine_tune(model, Executed(), cfg, np.random.default_rng(1), dev)
    return steps * cfg.batch / (_synced(dev) - t0)


def versus_plain(
    arr: SplitArrays, bs: int, steps: int, repeats: int, dev: torch.device = CPU
) -> dict:
    """The three loops alternating, so that each sees the same load; medians."""
    rates: dict[str, list[float]] = {"plain_eager": [], "toolstudio_loop": [], "fine_tune": []}
    for _ in range(repeats):
        rates["plain_eager"].append(plain_loop(arr, bs, steps, dev))
        rates["toolstudio_loop"].append(toolstudio_loop(arr, bs, steps, dev))
        rates["fine_tune"].append(fine_tune_rate(arr, steps, dev))
    out: dict = {k: round(statistics.median(v)) for k, v in rates.items()}
    out["all"] = {k: [round(x) for x in v] for k, v in rates.items()}
    out["loop_vs_plain"] = round(out["toolstudio_loop"] / out["plain_eager"], 3)
    out["fine_tune_vs_loop_per_sample"] = round(out["fine_tune"] / out["toolstudio_loop"], 3)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--batch", type=int, default=100)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--compile", action="store_true", help="also time torch.compile")
    ap.add_argument("--data", help="a dataset (.tsd) for the loop and the loss check")
    ap.add_argument("--loss-check", type=int, default=0, metavar="STEPS")
    ap.add_argument("--no-speed", action="store_true", help="only the loss check")
    ap.add_argument("--versus-plain", action="store_true", help="the loops against a plain one")
    ap.add_argument("--repeats", type=int, default=3, help="with --versus-plain")
    ap.add_argument("--device", default="cpu", help="with --versus-plain: cpu or cuda[:N]")
    args = ap.parse_args()
    try:
        dev = resolve_device(args.device)
    except ValueError as e:
        print(f"train: {e}", file=sys.stderr)
        raise SystemExit(2) from None
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(0)
    load_before = os.getloadavg()[0]
    val = None
    if args.data:
        from toolstudio.data.dataset import Dataset
        from toolstudio.training.data import load_split, split_by_tool

        ds = Dataset.open(args.data)
        ids = ds.sample_tool_ids()
        tr, va = split_by_tool(ids, 0.15, 0)
        tr_idx = np.flatnonzero(np.isin(ids, tr))
        arr = load_split(ds, tr_idx[:: max(1, len(tr_idx) // 20000)], 0.2)
        val = load_split(ds, np.flatnonzero(np.isin(ids, va))[::4], 0.2)
    else:
        arr = synthetic(4000, rng)
    result = {
        "machine": f"{os.cpu_count()} CPUs, torch {torch.__version__}",
        "device": torch.cuda.get_device_name(dev) if dev.type == "cuda" else "cpu",
        "threads": torch.get_num_threads(),
        "batch": args.batch,
        "load_avg_before": round(load_before, 2),
    }
    if args.versus_plain:
        result["versus_plain"] = versus_plain(arr, args.batch, args.steps, args.repeats, dev)
    elif not args.no_speed:
        result["step_samples_per_s"] = step_variants(arr, args.batch, args.steps, args.compile)
        result["batch_ms"] = batch_costs(arr, args.batch, rng)
        result["loop_samples_per_s"] = {
            p: loop_rate(arr, args.batch, args.steps, p) for p in ("fp32", "bf16")
        }
    if args.loss_check and val is not None:
        result["loss_check"] = {
            "steps": args.loss_check,
            **loss_check(arr, val, args.batch, args.loss_check),
        }
    result["load_avg_after"] = round(os.getloadavg()[0], 2)
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
