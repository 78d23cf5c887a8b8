"""How long a run's recording takes to reach Rerun's web viewer in a browser (JSON on stdout).

Two ways of serving the same `.rrd` to Debian's chromium (headless, software WebGL), each
opened fresh:

- `view`: what `toolstudio view DIR` does without a display: Rerun's web viewer and the file
  served over HTTP from one process; the viewer fetches the file in one request;
- `serve-web`: `rerun --serve-web FILE` (the pinned wheel's CLI), opened at the address with
  `?url=rerun+http://…/proxy`, where the recording is streamed through its gRPC proxy.

Measured through Chrome's DevTools network events: the seconds from opening the page until the
recording's bytes stop arriving (no more for `--quiet-s`), the bytes received, and the seconds
to the last byte. The canvas itself is not read: this is when the viewer has the data.

    python benchmarks/rerun_load.py RUN_DIR|FILE.rrd [--quiet-s 5] [--limit-s 240]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from urllib.parse import quote

from toolstudio.record.viewing import find_recording, serve_file_viewer

CHROMIUM = "/usr/bin/chromium"
ARGS = ["--no-sandbox", "--enable-unsafe-swiftshader", "--disable-background-networking"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def arrival(url: str, data_port: int, quiet_s: float, limit_s: float) -> dict:
    """Open `url`; follow the bytes of the responses from `data_port` (the recording, not the
    viewer's own code) until none arrive for `quiet_s`."""
    from playwright.sync_api import sync_playwright

    got: list[tuple[float, int]] = []
    data: set[str] = set()  # request ids of the recording's responses

    def sent(e: dict) -> None:
        if f":{data_port}/" in e["request"]["url"]:
            data.add(e["requestId"])

    def received(e: dict) -> None:
        if e["requestId"] in data:
            got.append((time.monotonic(), e["dataLength"]))

    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=ARGS)
        page = browser.new_page(viewport={"width": 1280, "height": 800})
        cdp = page.context.new_cdp_session(page)
        cdp.send("Network.enable")
        cdp.on("Network.requestWillBeSent", sent)
        cdp.on("Network.dataReceived", received)
        t0 = time.monotonic()
        page.goto(url, wait_until="commit")
        while time.monotonic() - t0 < limit_s:
            page.wait_for_timeout(500)
            if got and time.monotonic() - got[-1][0] > quiet_s:  # it came, then stopped
                break
        browser.close()
    last = got[-1][0] if got else t0
    return {
        "bytes_received": sum(n for _, n in got),
        "to_first_byte_s": round(got[0][0] - t0, 2) if got else None,
        "to_last_byte_s": round(last - t0, 2),
        "timed_out": time.monotonic() - t0 >= limit_s,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--quiet-s", type=float, default=5.0)
    ap.add_argument("--limit-s", type=float, default=240.0)
    args = ap.parse_args()
    rrd = find_recording(args.run)
    out: dict = {
        "benchmark": "rerun_load",
        "machine": f"{platform.machine()}, {os.cpu_count()} cpus, load {os.getloadavg()[0]:.2f}",
        "recording": str(rrd),
        "recording_bytes": rrd.stat().st_size,
    }
    viewer = serve_file_viewer(rrd, port=0)
    try:
        port = int(viewer.file_url.split(":")[2].split("/")[0])
        out["view"] = arrival(viewer.url, port, args.quiet_s, args.limit_s)
    finally:
        viewer.stop()
    grpc, web = free_port(), free_port()
    rerun = Path(sys.executable).with_name("rerun")
    proc = subprocess.Popen(  # a session of its own: the wrapper script starts the viewer binary
        [str(rerun), "--serve-web", str(rrd), "--port", str(grpc), "--web-viewer-port", str(web)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    try:
        time.sleep(3.0)  # the CLI binds its two ports
        proxy = quote(f"rerun+http://127.0.0.1:{grpc}/proxy", safe="")
        out["serve_web"] = arrival(
            f"http://127.0.0.1:{web}/?url={proxy}", grpc, args.quiet_s, args.limit_s
        )
    finally:
        os.killpg(proc.pid, signal.SIGTERM)  # the binary too, not only its wrapper
        proc.wait(timeout=10)
    out["load_after"] = round(os.getloadavg()[0], 2)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
