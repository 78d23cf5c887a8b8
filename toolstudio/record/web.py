"""The Rerun web viewer served by this process: one per process, every later run streams to it.

Its data (the gRPC proxy) binds to 127.0.0.1 unless told otherwise; a busy port moves on.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from urllib.parse import quote

import rerun as rr
import rerun_bindings

from toolstudio.record import blueprint as bp
from toolstudio.record.ports import free_port, shown_host
from toolstudio.record.viewer_page import ViewerServer, serve_viewer_page


@dataclass(frozen=True)
class WebViewer:
    """A Rerun web viewer served by this process; every later `RunRecorder(web=...)` streams to it.

    `url` is what a user opens (the studio shows it); `grpc_url` also opens in a native viewer
    (`rerun <grpc_url>`).
    """

    url: str
    grpc_url: str
    _hub: rr.RecordingStream
    _page: ViewerServer


_web_lock = threading.Lock()
_web: WebViewer | None = None


def serve_web(host: str = "127.0.0.1", grpc_port: int = 9876, web_port: int = 9090) -> WebViewer:
    """Serve the Rerun web viewer (no browser is opened, nothing is spawned); once per process.

    A long-lived gRPC proxy (owned by an empty "hub" recording) receives every run, so the
    viewer stays connected across runs and lists each one. Busy ports move to the next free one;
    a second call returns the viewer already served. The proxy, which holds the data, and the
    viewer's page (`viewer_page`: Rerun's, its debug chatter silenced) bind to `host` (pass
    "0.0.0.0" to reach them from another machine); Rerun's own copy of the page, on a private
    port, binds all interfaces (it has no bind option).
    """
    global _web
    with _web_lock:
        if _web is not None:
            return _web
        gport = free_port(host, grpc_port)
        hub = rr.RecordingStream(bp.APPLICATION_ID, recording_id="toolstudio-web-hub")
        sink = rr.GrpcServerSink(bind_ip=host, port=gport)
        with bp.blueprint_storage() as storage:
            rerun_bindings.set_sinks([sink], default_blueprint=storage, recording=hub.to_native())
        hub.send_recording_name("toolstudio (live runs follow)")
        shown = shown_host(host)
        grpc_url = f"rerun+http://{shown}:{gport}/proxy"
        page = serve_viewer_page(host, web_port, connect_to=grpc_url)
        url = f"http://{shown}:{page.port}/?url={quote(grpc_url, safe='')}"
        _web = WebViewer(url, grpc_url, hub, page)
        return _web
