"""How long a run's recording takes to load in Rerun's web viewer, to the last iteration (JSON).

The same `.rrd` opened fresh in Debian's chromium (headless, software WebGL), case by case:

- `view`: what `toolstudio view DIR` does without a display: Rerun's web viewer page (its
  `console.debug` silenced, `toolstudio.record.viewer_page`) and the file served over HTTP from
  one process; the viewer fetches the file in one request. Driven by Playwright, which, like
  DevTools, has every console message of the page serialised and sent to it;
- `view_console_debug`: the same with `?console_debug`, the viewer's debug messages kept as
  Rerun's own page has them (≈18,600 for a 50-iteration run, 3.4 MB of text);
- `view_no_devtools`, `view_console_debug_no_devtools`: the two pages in a chromium with no
  client listening to its console (`BareChromium`: one DevTools connection that only navigates
  and evaluates), the nearest to a person's browser without DevTools open;
- `serve_web`: `rerun --serve-web FILE` (the pinned wheel's CLI), opened at the address with
  `?url=rerun+http://…/proxy`, where the recording is streamed through its gRPC proxy.

What is timed, from opening the page:

- `to_last_byte_s`: the recording's bytes stop arriving (Chrome's DevTools network events; not
  in the `_no_devtools` cases, where no domain is enabled);
- `app_started_s`: the viewer's code has loaded and started (its page sets `window._handle`);
- `to_first_iteration_s`, `to_all_iterations_s`: the viewer's store holds the first / the last
  iteration of the file's `iteration` timeline and nothing is loading any more. Read from the
  viewer itself: `window._handle.viewer_state()` is the encoded `GetStateResponse` of Rerun's
  Viewer Control API (the recordings, their timelines' ranges, what is still loading), decoded
  with the protobuf descriptors the pinned rerun-notebook ships;
- `browser_cpu_s`: the CPU seconds (user + system, /proc) the browser's processes have used by
  then: the viewer's work, which other jobs on a shared machine stretch less than wall time;
  `browser_cpu_by_process_s` splits it by Chromium process: `renderer` (the viewer's wasm,
  its main thread), `gpu-process` (SwiftShader rasterising the frames), `browser`, `utility`,
  `playwright-driver` (this benchmark's polling);
- `frame_s`: then three round trips of `viewer_control(get_state)`, which answers after the
  viewer's next frame, drawn at the last iteration (the time panel follows the data): the
  median is what one frame of this recording costs on this browser.

`--floor` measures each case on the viewer's floor too (`write_floor`), right after the run.
`--window WxH` sets the browser's window (and page) size, 1280x800 unless given: on software
WebGL a frame's cost grows with its pixels, so the size is part of what is measured.

    python benchmarks/rerun_load.py RUN_DIR|FILE.rrd [--limit-s 300] [--only CASE ...]
        [--window 1280x800]
"""

from __future__ import annotations

import argparse
import base64
import json
import os
import platform
import re
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
import urllib.request
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any
from urllib.parse import quote

from toolstudio.record.viewing import find_recording, serve_file_viewer

CHROMIUM = "/usr/bin/chromium"
ARGS = ["--no-sandbox", "--enable-unsafe-swiftshader", "--disable-background-networking"]
TIMELINE = "iteration"
STATE_JS = "() => window._handle ? Array.from(window._handle.viewer_state()) : null"
WINDOW = (1280, 800)
# ViewerControlRequest { get_state (field 3): GetStateRequest {} }, answered after a frame
FRAME_JS = "async () => (await window._handle.viewer_control(new Uint8Array([26, 0]))).length"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def state_decoder() -> Callable[[bytes], dict[str, Any]]:
    """Decode `GetStateResponse` bytes to a dict. The protobuf descriptors are the ones
    rerun-notebook's widget embeds (base64 `fileDesc(...)` calls, dependencies listed after)."""
    import rerun_notebook
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
    from google.protobuf.json_format import MessageToDict

    js = (Path(rerun_notebook.__file__).parent / "static" / "widget.js").read_text()
    pool, names = descriptor_pool.DescriptorPool(), {}
    pattern = r'var (file_\w+) = /\* @__PURE__ \*/ fileDesc\("([\w+/=]+)"(?:, \[([\w, ]*)\])?'
    for var, b64, deps in re.findall(pattern, js):
        fd = descriptor_pb2.FileDescriptorProto.FromString(
            base64.b64decode(b64 + "=" * (-len(b64) % 4))
        )
        fd.dependency[:] = [names[d.strip()] for d in deps.split(",") if d.strip()]
        names[var] = fd.name
        pool.Add(fd)
    desc = pool.FindMessageTypeByName("rerun.viewer_control.v1alpha1.GetStateResponse")
    cls = message_factory.GetMessageClass(desc)
    return lambda raw: MessageToDict(cls.FromString(raw))


def iteration_range(state: dict[str, Any]) -> tuple[int | None, int | None]:
    """(first, last) iteration the viewer holds; None while it holds none."""
    for rec in state.get("recordings", []):
        for tl in rec.get("timelines", []):
            if tl["timeline"]["name"] == TIMELINE and "timeRange" in tl:
                r = tl["timeRange"]
                return int(r.get("start", 0)), int(r.get("end", 0))
    return None, None


def last_iteration(rrd: Path) -> int:
    """The last `iteration` the file holds: what the viewer must reach."""
    from rerun.chunk import RrdReader

    last = -1
    for chunk in RrdReader(str(rrd)).store().stream():
        if TIMELINE in chunk.timeline_names:
            col = chunk.to_record_batch().column(TIMELINE)
            last = max(last, max(v for v in col.to_pylist() if v is not None))
    return last


@contextmanager
def byte_counter(page: Any, data_port: int) -> Iterator[list[tuple[float, int]]]:
    """(time, bytes) of each piece of the responses from `data_port` (the recording, not the
    viewer's own code)."""
    got: list[tuple[float, int]] = []
    data: set[str] = set()
    cdp = page.context.new_cdp_session(page)
    cdp.send("Network.enable")

    def sent(e: dict) -> None:
        if f":{data_port}/" in e["request"]["url"]:
            data.add(e["requestId"])

    def received(e: dict) -> None:
        if e["requestId"] in data:
            got.append((time.monotonic(), e["dataLength"]))

    cdp.on("Network.requestWillBeSent", sent)
    cdp.on("Network.dataReceived", received)
    yield got


def browser_cpu_s() -> dict[str, float]:
    """CPU seconds (user + system) the browsers this process started have used so far, by
    Chromium process type (`--type=` on its command line: `renderer` runs the viewer's wasm,
    `gpu-process` rasterises its WebGL with SwiftShader, `browser` is the rest) and in total:
    the viewer's work itself, which a loaded machine stretches in wall time but not in CPU time."""
    tick = os.sysconf("SC_CLK_TCK")
    parents: dict[int, int] = {}
    cpu: dict[int, float] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        pid = int(stat.parent.name)
        parents[pid] = int(fields[1])
        cpu[pid] = (int(fields[11]) + int(fields[12])) / tick
    mine, by_type = os.getpid(), {"total": 0.0}
    for pid, seconds in cpu.items():
        p = pid
        while p > 1 and p != mine:
            p = parents.get(p, 1)
        if p == mine and pid != mine:
            kind = process_type(pid)
            by_type[kind] = by_type.get(kind, 0.0) + seconds
            by_type["total"] += seconds
    return {k: round(v, 2) for k, v in by_type.items()}


def process_type(pid: int) -> str:
    """Chromium's `--type=` of a process (`browser` without one), or `playwright-driver` (the
    node process that carries this benchmark's polling), else `other`. Chromium rewrites its
    children's command lines (one string, spaces), hence the search."""
    try:
        cmdline = Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return "other"
    match = re.search(rb"--type=([\w-]+)", cmdline)
    if match:
        return match[1].decode()
    program = cmdline.split(b"\0")[0].split(b" ")[0]  # its user-data dir names playwright too
    if b"chrom" in program:
        return "browser"
    return "playwright-driver" if b"playwright" in cmdline else "other"


def follow(page: Any, t0: float, last: int, limit_s: float) -> dict[str, Any]:
    """Poll the viewer's state until it holds iteration `last` with nothing left loading."""
    decode = state_decoder()
    marks: dict[str, Any] = dict.fromkeys(
        ["app_started_s", "to_first_iteration_s", "to_all_iterations_s", "browser_cpu_s"]
    )
    while time.monotonic() - t0 < limit_s:
        raw = page.evaluate(STATE_JS)
        now = round(time.monotonic() - t0, 2)
        if raw is not None:
            marks["app_started_s"] = marks["app_started_s"] or now
            state = decode(bytes(raw))
            _, end = iteration_range(state)
            if end is not None:
                marks["to_first_iteration_s"] = marks["to_first_iteration_s"] or now
            if end == last and not state.get("loading"):
                marks["to_all_iterations_s"] = now
                by_type = browser_cpu_s()
                marks["browser_cpu_s"] = by_type.pop("total")
                marks["browser_cpu_by_process_s"] = by_type
                return marks
        page.wait_for_timeout(250)
    return marks


def follow_and_time_a_frame(page: Any, t0: float, last: int, limit_s: float) -> dict[str, Any]:
    """`follow`, then `frame_s`: the median of three `viewer_control(get_state)` round trips."""
    out = follow(page, t0, last, limit_s)
    frames = []
    if out["to_all_iterations_s"] is not None:
        for _ in range(3):
            t1 = time.monotonic()
            page.evaluate(FRAME_JS)
            frames.append(time.monotonic() - t1)
    out["frame_s"] = round(statistics.median(frames), 2) if frames else None
    return out


def window_size(text: str) -> tuple[int, int]:
    """`WxH` (e.g. 800x500) as (width, height); argparse reports anything else as a usage error."""
    match = re.fullmatch(r"(\d+)[xX](\d+)", text.strip())
    if not match or min(int(match[1]), int(match[2])) < 100:
        raise argparse.ArgumentTypeError(f"{text!r}: give WIDTHxHEIGHT in pixels, e.g. 800x500")
    return int(match[1]), int(match[2])


def load(url: str, data_port: int, last: int, limit_s: float, window: tuple[int, int]) -> dict:
    """Open `url` fresh; time the bytes, the viewer's ingest to iteration `last`, a frame."""
    from playwright.sync_api import sync_playwright

    width, height = window
    with sync_playwright() as pw:
        browser = pw.chromium.launch(
            executable_path=CHROMIUM, headless=True, args=[*ARGS, f"--window-size={width},{height}"]
        )
        page = browser.new_page(viewport={"width": width, "height": height})
        with byte_counter(page, data_port) as got:
            t0 = time.monotonic()
            page.goto(url, wait_until="commit")
            out = follow_and_time_a_frame(page, t0, last, limit_s)
        browser.close()
    out["bytes_received"] = sum(n for _, n in got)
    out["to_last_byte_s"] = round(got[-1][0] - t0, 2) if got else None
    return out


class BareChromium:
    """Debian's chromium with no client listening to its console: one DevTools connection that
    only navigates and evaluates (no Runtime, Console or Network domain enabled), so the page's
    console messages are not serialised and sent out as they are to Playwright (or DevTools).
    The nearest a measurement gets to a person's browser without DevTools open. Quacks like the
    Playwright page `follow` polls (`evaluate`, `wait_for_timeout`)."""

    def __init__(self, window: tuple[int, int]) -> None:
        from websockets.sync.client import connect

        self._dir = tempfile.TemporaryDirectory(ignore_cleanup_errors=True)
        self._proc = subprocess.Popen(
            [CHROMIUM, "--headless", *ARGS, "--window-size={},{}".format(*window),
             "--remote-debugging-port=0", f"--user-data-dir={self._dir.name}", "about:blank"],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,  # its children too are stopped by `close`
        )  # fmt: skip
        port_file, deadline = Path(self._dir.name) / "DevToolsActivePort", time.monotonic() + 60
        while not port_file.is_file() or not port_file.read_text().strip():
            if time.monotonic() > deadline:
                raise RuntimeError("chromium did not open its DevTools port in 60 s")
            time.sleep(0.1)
        port = int(port_file.read_text().split()[0])
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=30) as r:
            pages = [t for t in json.load(r) if t["type"] == "page"]
        self._ws = connect(pages[0]["webSocketDebuggerUrl"], max_size=None)
        self._id = 0

    def _call(self, method: str, params: dict[str, Any]) -> dict[str, Any]:
        self._id += 1
        self._ws.send(json.dumps({"id": self._id, "method": method, "params": params}))
        while True:  # no domain is enabled: only answers arrive
            msg = json.loads(self._ws.recv(timeout=600))
            if msg.get("id") == self._id:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return dict(msg["result"])

    def goto(self, url: str) -> None:
        self._call("Page.navigate", {"url": url})

    def evaluate(self, js: str) -> Any:
        """`js` a function, as Playwright takes it; its (awaited) value."""
        params = {"expression": f"({js})()", "returnByValue": True, "awaitPromise": True}
        return self._call("Runtime.evaluate", params)["result"].get("value")

    def wait_for_timeout(self, ms: float) -> None:
        time.sleep(ms / 1000)

    def close(self) -> None:
        self._ws.close()
        os.killpg(self._proc.pid, signal.SIGTERM)
        self._proc.wait(timeout=30)
        self._dir.cleanup()


def load_bare(url: str, last: int, limit_s: float, window: tuple[int, int]) -> dict:
    """`load` in a `BareChromium` (no byte counts: the Network domain stays off)."""
    browser = BareChromium(window)
    try:
        t0 = time.monotonic()
        browser.goto(url)
        return follow_and_time_a_frame(browser, t0, last, limit_s)
    finally:
        browser.close()


def via_view(
    rrd: Path, last: int, limit_s: float, window: tuple[int, int], loud: bool, bare: bool
) -> dict:
    """`toolstudio view`'s page; `loud`: with `?console_debug`, the viewer's debug messages
    kept, as Rerun's own page has them; `bare`: in a `BareChromium`."""
    viewer = serve_file_viewer(rrd, port=0)
    url = viewer.url + ("&console_debug" if loud else "")
    try:
        if bare:
            return load_bare(url, last, limit_s, window)
        port = int(viewer.file_url.split(":")[2].split("/")[0])
        return load(url, port, last, limit_s, window)
    finally:
        viewer.stop()


def via_serve_web(rrd: Path, last: int, limit_s: float, window: tuple[int, int]) -> dict:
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
        return load(f"http://127.0.0.1:{web}/?url={proxy}", grpc, last, limit_s, window)
    finally:
        os.killpg(proc.pid, signal.SIGTERM)  # the binary too, not only its wrapper
        proc.wait(timeout=10)


def write_floor(path: Path, last: int) -> Path:
    """The viewer's floor beside a run: one scalar per iteration 0..`last` on the same timeline,
    no layout, compacted as runs are (two chunks): what loading costs with nearly nothing drawn."""
    import rerun as rr

    from toolstudio.record.compact import compact_recording

    rec = rr.RecordingStream("toolstudio-floor")
    rec.save(path)
    for i in range(last + 1):
        rec.set_time(TIMELINE, sequence=i)
        rec.log("/optim/loss", rr.Scalars([1.0 / (i + 1)]))
    rec.flush()
    rec.disconnect()
    compact_recording(path)
    return path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--limit-s", type=float, default=300.0)
    ap.add_argument(
        "--only",
        nargs="+",
        choices=["view", "view_console_debug", "view_no_devtools",
                 "view_console_debug_no_devtools", "serve_web"],
        help="these cases only (default: all)",
    )  # fmt: skip
    ap.add_argument(
        "--floor",
        action="store_true",
        help="each case also on the viewer's floor: one scalar per iteration, no layout",
    )
    ap.add_argument("--window", type=window_size, default=WINDOW, metavar="WxH")
    args = ap.parse_args()
    rrd = find_recording(args.run)
    last = last_iteration(rrd)
    out: dict = {
        "benchmark": "rerun_load",
        "machine": f"{platform.machine()}, {os.cpu_count()} cpus, load {os.getloadavg()[0]:.2f}",
        "recording": str(rrd),
        "recording_bytes": rrd.stat().st_size,
        "last_iteration": last,
        "window": "{}x{}".format(*args.window),
    }

    def cases(f: Path, last: int) -> dict[str, Callable[[], dict]]:
        lim, win = args.limit_s, args.window
        return {
            "view": lambda: via_view(f, last, lim, win, loud=False, bare=False),
            "view_console_debug": lambda: via_view(f, last, lim, win, loud=True, bare=False),
            "view_no_devtools": lambda: via_view(f, last, lim, win, loud=False, bare=True),
            "view_console_debug_no_devtools": lambda: via_view(
                f, last, lim, win, loud=True, bare=True
            ),
            "serve_web": lambda: via_serve_web(f, last, lim, win),
        }

    names = args.only or list(cases(rrd, last))
    with tempfile.TemporaryDirectory() as tmp:
        floor = write_floor(Path(tmp) / "floor.rrd", last) if args.floor else None
        for name in names:  # the run, then its floor: back to back, in the same load
            out[name] = cases(rrd, last)[name]()
            if floor is not None:
                out.setdefault("floor", {})[name] = cases(floor, last)[name]()
    out["load_after"] = round(os.getloadavg()[0], 2)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
