"""Regenerate docs/images/studio.png: the studio mid-optimisation, in Debian's chromium.

    python scripts/studio_screenshot.py [--model PATH] [--layout NAME] [--out docs/images/studio.png]

Starts the studio on the simulated rig, starts an optimisation, holds it at about half way (an
observer runs on the optimiser's thread, so blocking it pauses the run), takes the screenshot (the
software-WebGL notice is hidden), then lets the run go and cancels it.
"""

from __future__ import annotations

import argparse
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ARGS = [
    "--no-sandbox", "--disable-background-networking", "--disable-component-update",
    "--disable-sync", "--no-first-run", "--disable-quic", "--enable-unsafe-swiftshader",
]  # fmt: skip


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", type=Path, help="checkpoint (default: the shipped model)")
    p.add_argument("--layout", default="push-lateral")
    p.add_argument("--batch", type=int, help="default: the panel's")
    p.add_argument("--iterations", type=int, help="default: the panel's")
    p.add_argument("--out", type=Path, default=ROOT / "docs/images/studio.png")
    p.add_argument("--recordings", type=Path, default=Path("/tmp/toolstudio-screenshot"))
    args = p.parse_args()

    from playwright.sync_api import sync_playwright

    from toolstudio.studio.app import StudioApp
    from toolstudio.studio.controller import StudioController

    c = StudioController(
        model=args.model,
        layout=args.layout,
        layouts_dir=ROOT / "layouts",
        recordings_dir=args.recordings,
    )
    if args.batch is not None:
        c.set_settings(batch=args.batch)
    if args.iterations is not None:
        c.set_settings(iterations=args.iterations)
    iterations = c.settings.iterations
    app = StudioApp(c, port=0)
    half, release = threading.Event(), threading.Event()

    def hold(topic: str) -> None:
        if topic == "progress" and c.progress.iteration >= iterations // 2 and not half.is_set():
            half.set()
            release.wait(300)

    c.subscribe(hold)
    try:
        with sync_playwright() as pw:
            browser = pw.chromium.launch(
                executable_path="/usr/bin/chromium", headless=True, args=ARGS
            )
            page = browser.new_context(viewport={"width": 1500, "height": 900}).new_page()
            page.goto(app.url)
            page.wait_for_function(
                "() => window.__viserMutable?.nodeRefFromName?.['/arm/j1'] !== undefined",
                timeout=120_000,
            )
            page.add_style_tag(content=".mantine-Notifications-root { display: none !important; }")
            c.start_optimize()
            if not half.wait(600):
                raise SystemExit("the optimisation did not reach half way in 10 minutes")
            app.wait_drawn()
            time.sleep(4.0)  # software WebGL draws a few frames a second
            args.out.parent.mkdir(parents=True, exist_ok=True)
            page.screenshot(path=str(args.out))
            browser.close()
            release.set()
            c.cancel()
            c.wait()
    finally:
        release.set()
        app.stop()
        c.close()
    print(args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
