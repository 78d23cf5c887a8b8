"""Regenerate docs/images/rerun.png: a recorded optimisation in the Rerun web viewer (chromium).

    python scripts/rerun_screenshot.py [--model PATH] [--layout push-lateral] [--out docs/images/rerun.png]

Records one optimisation with `RunRecorder` (the shipped model unless --model; an untrained
ToolNet, said on stdout, when no model is available), serves the `.rrd` as `toolstudio view`
does (Rerun's web viewer and the file over HTTP), and screenshots it with Debian's chromium and
Playwright on software WebGL once the viewer holds the last iteration and has drawn it (the
blueprint's time panel follows the data), so the picture shows the finished run in the
committed layout.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ARGS = [
    "--no-sandbox", "--disable-background-networking", "--disable-component-update",
    "--disable-sync", "--no-first-run", "--disable-quic", "--enable-unsafe-swiftshader",
]  # fmt: skip


def record(args: argparse.Namespace, path: Path) -> None:
    import torch

    from toolstudio.layout import Layout
    from toolstudio.model import ToolNet
    from toolstudio.optimize.optimizer import OptimizeConfig, Problem, optimize
    from toolstudio.record import RunRecorder

    layout = Layout.load(ROOT / "layouts" / f"{args.layout}.toml")
    try:
        from toolstudio.checkpoint import load_model

        model, _ = load_model(args.model, rig=layout.rig)
        name = args.model.name if args.model else "shipped default"
    except (OSError, ValueError, ImportError) as exc:
        if args.model is not None:
            raise SystemExit(f"cannot load {args.model}: {exc}") from exc
        print(f"no shipped model ({exc}); recording an UNTRAINED ToolNet")
        torch.manual_seed(0)
        model, name = ToolNet(), "untrained"
    problem = Problem.from_layout(layout)
    cfg = OptimizeConfig(variant=args.variant, batch=args.batch, iters=args.iterations)
    meta = {"variant": args.variant, "batch": cfg.batch_size, "iters": args.iterations}
    with RunRecorder(layout, path, task_images=problem.images, meta={**meta, "model": name}) as rec:
        optimize(model, problem, cfg, callback=rec)
        rec.finished(complete=True)  # the variant's own count of iterations is not `iters`


def screenshot(rrd: Path, out: Path, limit_s: float) -> None:
    """Open `rrd` as `toolstudio view` serves it; once the viewer holds the last iteration and
    has drawn a frame of it (`benchmarks/rerun_load.py`'s reading of the viewer's state), shoot."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from playwright.sync_api import sync_playwright
    from rerun_load import FRAME_JS, follow, last_iteration

    from toolstudio.record.viewing import serve_file_viewer

    last = last_iteration(rrd)
    viewer = serve_file_viewer(rrd, port=0)
    try:
        with sync_playwright() as pw:
            browser = pw.chromium.launch(
                executable_path="/usr/bin/chromium", headless=True, args=ARGS
            )
            page = browser.new_page(viewport={"width": 1600, "height": 1000})
            t0 = time.monotonic()
            page.goto(viewer.url + "&renderer=webgl", wait_until="commit")
            marks = follow(page, t0, last, limit_s)
            if marks["to_all_iterations_s"] is None:
                raise SystemExit(f"the viewer did not reach iteration {last} in {limit_s:.0f} s")
            page.evaluate(FRAME_JS)  # answered after a frame drawn at the last iteration
            out.parent.mkdir(parents=True, exist_ok=True)
            # a busy machine's software WebGL can take minutes for one frame
            page.screenshot(path=str(out), timeout=1000 * limit_s)
            browser.close()
    finally:
        viewer.stop()
    print(f"iteration {last} drawn {marks['to_all_iterations_s']} s after opening the page")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", type=Path, help="checkpoint (default: the shipped model)")
    p.add_argument("--layout", default="push-lateral", help="a layout name in layouts/")
    p.add_argument("--variant", default="toolstudio", choices=["toolstudio", "paper"])
    p.add_argument("--batch", type=int, default=None)
    p.add_argument("--iterations", type=int, default=40)
    p.add_argument("--limit", type=float, default=300.0, help="seconds for the viewer to draw")
    p.add_argument("--out", type=Path, default=ROOT / "docs/images/rerun.png")
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        rrd = Path(tmp) / "run.rrd"
        record(args, rrd)
        screenshot(rrd, args.out, args.limit)
    print(args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
