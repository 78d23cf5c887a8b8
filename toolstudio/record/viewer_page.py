"""Rerun's web viewer page, served from this process with the viewer's debug chatter silenced.

Why: the pinned viewer (rerun-sdk 0.41's wasm) logs at debug level to the browser's console, and
the shader compiler it carries (naga, which turns WGSL into the browser's GLSL) logs every
overload it considers. Loading one 50-iteration run printed 18,645 `console.debug` messages
(3.4 MB of text; a file of 51 scalars, 2,252), each a call from the viewer's main thread into the
console, and with DevTools or an automation client attached each is also serialised and sent out
of the page. In headless Chromium on a 2-core machine that was two thirds of the load: the run
reached its last iteration in 6.0-6.6 s silenced against 17.8-21.2 s as Rerun serves the page
(`benchmarks/rerun_load.py`, docs/recording.md). Warnings, errors and info lines still reach the
console.

The page is Rerun's own, from `rr.serve_web_viewer` on a private port, with one script put first
in its `<head>`; every other path is passed through unchanged and kept after its first request
(the viewer's wasm is 43 MB and does not change while this process runs). Extra files (the
recording `toolstudio view` serves) are served from the same port, so one port is all a browser
on another machine needs forwarded.
"""

from __future__ import annotations

import threading
import urllib.error
import urllib.request
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

from toolstudio.record.ports import free_port

# First in <head>, before the viewer's own scripts: its wasm-bindgen glue looks `console.debug`
# up on each call, so the viewer's debug messages go nowhere. `?console_debug` keeps them.
QUIET_CONSOLE = (
    b"<script>if (!new URLSearchParams(location.search).has('console_debug'))"
    b" console.debug = () => {};</script>"
)
UPSTREAM_TIMEOUT_S = 120.0  # the 43 MB wasm from a local server on a loaded machine


@dataclass
class _Response:
    status: int
    content_type: str
    body: bytes


@dataclass
class RerunPage:
    """Rerun's viewer files from its own server on `base`, the index page quieted, cached."""

    base: str
    _cache: dict[str, _Response] = field(default_factory=dict)
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def get(self, path: str) -> _Response:
        key = path.split("?", 1)[0].split("#", 1)[0]
        key = "/index.html" if key in ("", "/") else key
        with self._lock:  # one fetch per file, however many requests wait for it
            hit = self._cache.get(key)
            if hit is None:
                hit = self._fetch(key)
                if hit.status == 200:
                    self._cache[key] = hit
            return hit

    def _fetch(self, key: str) -> _Response:
        try:
            with urllib.request.urlopen(self.base + key, timeout=UPSTREAM_TIMEOUT_S) as r:
                body, ctype = r.read(), r.headers.get("Content-Type", "application/octet-stream")
        except urllib.error.HTTPError as exc:
            return _Response(exc.code, "text/plain", b"not found\n")
        except OSError as exc:  # no answer from Rerun's server (not cached: the next may get one)
            why = (
                f"Rerun's web viewer server at {self.base} did not answer ({exc}); "
                "reload, or restart the command\n"
            )
            return _Response(502, "text/plain; charset=utf-8", why.encode())
        if key == "/index.html":
            try:
                body = quieted(body)
            except ValueError as exc:  # said in the browser rather than served loud
                return _Response(500, "text/plain; charset=utf-8", f"{exc}\n".encode())
        return _Response(200, ctype, body)


def quieted(html: bytes) -> bytes:
    """Rerun's index page with `QUIET_CONSOLE` first in its head; a page without a `<head>`
    (not the pinned viewer's) is refused rather than served loud without a word."""
    at = html.find(b"<head>")
    if at < 0:
        raise ValueError("Rerun's web viewer page has no <head>: is rerun-sdk the pinned version?")
    at += len(b"<head>")
    return html[:at] + QUIET_CONSOLE + html[at:]


def _handler(page: RerunPage, files: dict[str, Path]) -> type[BaseHTTPRequestHandler]:
    class ViewerPage(BaseHTTPRequestHandler):
        def do_GET(self) -> None:  # http.server's name
            path = self.path.split("?", 1)[0]
            if path in files:
                # another page (a notebook, Rerun's own viewer) may fetch it: CORS allows that
                self._send(_Response(200, "application/octet-stream", files[path].read_bytes()))
            else:
                self._send(page.get(self.path))

        def _send(self, r: _Response) -> None:
            self.send_response(r.status)
            self.send_header("Content-Type", r.content_type)
            self.send_header("Content-Length", str(len(r.body)))
            self.send_header("Access-Control-Allow-Origin", "*")
            self.end_headers()
            self.wfile.write(r.body)

        def log_message(self, format: str, *args: object) -> None:  # quiet: one line printed
            pass

    return ViewerPage


@dataclass
class ViewerServer:
    """The quieted viewer page (and `files`) on `port`, until `stop`."""

    port: int
    _http: ThreadingHTTPServer

    def stop(self) -> None:
        self._http.shutdown()
        self._http.server_close()


def serve_viewer_page(
    host: str, port: int, connect_to: str | None = None, files: dict[str, Path] | None = None
) -> ViewerServer:
    """Start Rerun's web viewer on a private port and serve its quieted page on `host:port`
    (a busy port moves on to a free one); `connect_to` is the gRPC address the page opens when
    its URL names none. Returns at once."""
    import rerun as rr

    private = free_port("127.0.0.1", 0)
    rr.serve_web_viewer(web_port=private, open_browser=False, connect_to=connect_to)
    page = RerunPage(f"http://127.0.0.1:{private}")
    http = ThreadingHTTPServer((host, free_port(host, port)), _handler(page, files or {}))
    threading.Thread(target=http.serve_forever, name="viewer-page", daemon=True).start()
    return ViewerServer(int(http.server_address[1]), http)
