"""Open the studio: a viser app in a browser tab on the simulated (or real) rig with Tool-Net.

`toolstudio` with no command is `toolstudio studio`. Open the printed address in a browser; drag
START / TARGET on the table, press Optimize, then Execute and Export bend template. Several tabs
may be open at once: they all show the same studio. Ctrl-C stops it.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path
from typing import TextIO

from toolstudio.cli import WORLD_HELP, UserError


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--host", default="127.0.0.1", help="address to serve on (default 127.0.0.1)")
    p.add_argument(
        "--port",
        type=int,
        default=8080,
        help="port (default 8080; a busy one moves to the next free)",
    )
    p.add_argument(
        "--backend",
        choices=("sim", "real", "twin"),
        default="sim",
        help="which rig: sim (default), real (Dynamixel + RealSense), twin (emulator + simulator "
        "through the real SDKs)",
    )
    p.add_argument(
        "--rig-config",
        type=Path,
        help="--backend real: the real rig's TOML (configs/real-rig.example.toml)",
    )
    p.add_argument("--model", type=Path, help="Tool-Net checkpoint (default: the shipped model)")
    p.add_argument("--layout", help="layout to open (a path, or a name in --layouts)")
    p.add_argument(
        "--layouts", type=Path, default=Path("layouts"), help="layout folder (default layouts/)"
    )
    p.add_argument(
        "--recordings",
        type=Path,
        default=Path("recordings"),
        help="where runs (runs/) and Rerun recordings (.rrd) go (default recordings/)",
    )
    p.add_argument(
        "--allow-origin",
        action="append",
        default=[],
        metavar="ORIGIN",
        help="also accept pages served from ORIGIN (scheme://host:port), e.g. the address a "
        "remote browser uses with --host 0.0.0.0; repeatable (default: only the studio's own)",
    )
    p.add_argument(
        "--world",
        metavar="NAME|FILE",
        help=WORLD_HELP + "; the scene, Execute and each run's check and confirmation happen "
        "there (the simulator only; a MuJoCo world is refused: the scene cannot show it)",
    )
    p.add_argument("--no-record", action="store_true", help="do not write Rerun recordings")
    p.add_argument(
        "--rerun-web",
        action="store_true",
        help="also serve the Rerun web viewer (live runs) and show its link in the panel",
    )


def run(args: argparse.Namespace) -> int:
    from toolstudio.studio.state import StudioError

    if args.model is not None and not args.model.is_file():
        raise UserError(
            f"--model {args.model} does not exist (a checkpoint written by `toolstudio train`)"
        )
    if not 0 <= args.port <= 65535:
        raise UserError(f"--port {args.port} is not a port number (0..65535; 0 = any free port)")
    from toolstudio.studio.access import normal_origin

    for origin in args.allow_origin:
        try:
            normal_origin(origin)
        except ValueError as exc:
            raise UserError(f"--allow-origin: {exc}") from exc
    terminal_log()
    try:
        controller, app = _start(args)
    except StudioError as exc:
        raise UserError(str(exc)) from exc
    try:
        if app.port_moved:
            print(f"port {args.port} is busy: the studio serves on port {app.port} instead")
        print(f"toolstudio studio: open {app.url}  (Ctrl-C stops it)", flush=True)
        print("  (the address carries this launch's token: other pages cannot drive the studio)")
        while True:
            time.sleep(1.0)
    finally:
        app.stop()
        controller.close()


class _TerminalLine(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        level = "" if record.levelno <= logging.INFO else f"{record.levelname.lower()}: "
        return f"toolstudio studio: {level}{record.getMessage()}"


def terminal_log(stream: TextIO | None = None) -> logging.Handler:
    """Every line of the studio's log in its terminal as well, successes included: without a
    handler only the warnings reached it (Python's last resort prints WARNING and above), so
    the terminal told of some runs and not others."""
    handler = logging.StreamHandler(stream or sys.stderr)
    handler.setFormatter(_TerminalLine())
    logger = logging.getLogger("toolstudio.studio")
    logger.addHandler(handler)
    logger.setLevel(logging.INFO)
    logger.propagate = False
    return handler


def _start(args: argparse.Namespace):
    from toolstudio.studio.app import StudioApp
    from toolstudio.studio.controller import StudioController

    web = None
    if args.rerun_web:
        from toolstudio.record import serve_web

        web = serve_web()
        print(f"Rerun web viewer: {web.url}")
    controller = StudioController(
        backend=args.backend,
        model=args.model,
        layout=args.layout,
        layouts_dir=args.layouts,
        recordings_dir=args.recordings,
        record=not args.no_record,
        rerun_web=web,
        rig_options={"real_config": args.rig_config} if args.backend == "real" else None,
        world=args.world,
    )
    try:
        controller.load_model()  # a wrong checkpoint is refused now, not at the first Optimize
        app = StudioApp(
            controller,
            args.host,
            args.port,
            rerun_url=web.url if web else None,
            allow_origins=tuple(args.allow_origin),
        )
    except BaseException:
        controller.close()
        raise
    return controller, app
