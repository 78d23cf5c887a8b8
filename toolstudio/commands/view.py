"""Open a run's Rerun recording in the viewer that works here.

    toolstudio view runs/lateral            # optimize's result directory (its recording.rrd)
    toolstudio view recordings/runs/STEM    # a studio run (its recordings/STEM.rrd)
    toolstudio view recordings/STEM.rrd     # a recording

With a display ($DISPLAY or $WAYLAND_DISPLAY) Rerun's native viewer opens the file. Without one
(ssh, a container), or with --web, this process serves Rerun's web viewer and the file itself and
prints the one address to open: the viewer downloads the recording over HTTP in one request
instead of streaming it message by message through a gRPC proxy, which is what
`rerun --serve-web FILE` does. Ctrl-C stops serving.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
from pathlib import Path


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run", help="a result directory, a studio run directory or an .rrd file")
    p.add_argument(
        "--web", action="store_true", help="the web viewer even where there is a display"
    )
    p.add_argument("--port", type=int, default=9090, help="the web viewer's port (0: any free)")
    p.add_argument("--host", default="127.0.0.1", help="the address the web viewer binds to")


def run(args: argparse.Namespace) -> int:
    from toolstudio.cli import UserError
    from toolstudio.record.viewing import RecordingNotFound, find_recording, serve_file_viewer

    if not 0 <= args.port <= 65535:
        raise UserError(f"--port {args.port} is not a port; give 1..65535 (or 0 for any free one)")
    try:
        rrd = find_recording(Path(args.run))
    except RecordingNotFound as exc:
        raise UserError(str(exc)) from exc
    if not args.web and has_display():
        rerun = shutil.which("rerun")
        if rerun is None:
            raise UserError("the rerun viewer is not on PATH; activate the venv, or pass --web")
        print(f"opening {rrd} in Rerun's viewer")
        return subprocess.call([rerun, str(rrd)])
    viewer = serve_file_viewer(rrd, host=args.host, port=args.port)
    print(f"open {viewer.url}\n(serving {rrd}; Ctrl-C stops)", flush=True)
    try:
        viewer.wait()
    except KeyboardInterrupt:
        pass
    finally:
        viewer.stop()
    return 0


def has_display() -> bool:
    """A native window can open: an X or Wayland display is named."""
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
