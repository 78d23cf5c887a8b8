"""The Rerun web viewer served by this process: one per process, every later run streams to it.

Its data (the gRPC proxy) binds to 127.0.0.1 unless told otherwise; a busy port moves on.
"""

from __future__ import annotations

import socket
import threading
from dataclasses import dataclass
from urllib.parse import quote

import rerun as rr
import rerun_bindings

from toolstudio.record import blueprint as bp
from toolstudio.record.drawing import RecordingError


@dataclass(frozen=True)
class WebViewer:
    """A Rerun web viewer served by this process; every later `RunRecorder(web=...)` streams to it.

    `url` is what a user opens (the studio shows it); `grpc_url` also opens in a native viewer
    (`rerun <grpc_url>`).
    """

    url: str
    grpc_url: str
    _hub: rr.RecordingStream


_web_lock = threading.Lock()
_web: WebViewer | None = None


def free_port(host: str, preferred: int, tries: int = 20) -> int:
    for port in range(preferred, preferred + tries) if preferred else [0]:
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            try:
                s.bind((host, port))
            except OSError:
                continue
            return int(s.getsockname()[1])
    raise RecordingError(
        f"ports {preferred}..{preferred + tries - 1} on {host} are all busy; pass other ports "
        "to serve_web(grpc_port=..., web_port=...), or 0 for any free port"
    )


def shown_host(host: str) -> str:
    """A host a browser can open for a server bound to `host` (any-address binds name this one)."""
    return "127.0.0.1" if host in ("0.0.0.0", "::", "") else host


def serve_web(host: str = "127.0.0.1", grpc_port: int = 9876, web_port: int = 9090) -> WebViewer:
    """Serve the Rerun web viewer (no browser is opened, nothing is spawned); once per process.

    A long-lived gRPC proxy (owned by an empty "hub" recording) receives every run, so the
    viewer stays connected across runs and lists each one. Busy ports move to the next free one;
    a second call returns the viewer already served. The proxy, which holds the data, binds to
    `host` (pass "0.0.0.0" to reach it from another machine); Rerun serves the viewer's static
    page on all interfaces (it has no bind option).
    """
    global _web
    with _web_lock:
        if _web is not None:
            return _web
        gport = free_port(host, grpc_port)
        wport = free_port(host, web_port)
        hub = rr.RecordingStream(bp.APPLICATION_ID, recording_id="toolstudio-web-hub")
        sink = rr.GrpcServerSink(bind_ip=host, port=gport)
        with bp.blueprint_storage() as storage:
            rerun_bindings.set_sinks([sink], default_blueprint=storage, recording=hub.to_native())
        hub.send_recording_name("toolstudio (live runs follow)")
        shown = shown_host(host)
        grpc_url = f"rerun+http://{shown}:{gport}/proxy"
        rr.serve_web_viewer(web_port=wport, open_browser=False, connect_to=grpc_url)
        _web = WebViewer(f"http://{shown}:{wport}/?url={quote(grpc_url, safe='')}", grpc_url, hub)
        return _web
