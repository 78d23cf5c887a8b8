"""A recording served with Rerun's web viewer from this process, the file over plain HTTP.

The web viewer fetches `?url=http://…/NAME.rrd` in one request and decodes it locally; the same
file streamed through a gRPC proxy (`rerun --serve-web FILE`) arrives message by message.
Only that one file is served (any other path is 404), with the CORS header the viewer's page,
on another port, needs to read it.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import quote

from toolstudio.record.drawing import RecordingError
from toolstudio.record.paths import RUN_RECORDING


class RecordingNotFound(RecordingError):
    """The path names no recording; the message says what to give."""


def find_recording(path: Path) -> Path:
    """The .rrd of a result directory (its recording.rrd), of a studio run directory
    (recordings/runs/STEM → recordings/STEM.rrd), or the file itself."""
    if path.is_file():
        if path.suffix != ".rrd":
            raise RecordingNotFound(f"{path} is not a Rerun recording (.rrd); give one or a run")
        return path
    if not path.is_dir():
        raise RecordingNotFound(f"no run at {path}; give a result directory or an .rrd file")
    candidates = [path / RUN_RECORDING]
    if path.parent.name == "runs":  # the studio keeps runs/STEM beside STEM.rrd
        candidates.append(path.parent.parent / f"{path.name}.rrd")
    for rrd in candidates:
        if rrd.is_file():
            return rrd
    raise RecordingNotFound(
        f"{path} holds no recording ({RUN_RECORDING}): it was made with --no-record, or is not "
        "a run; give a result directory or an .rrd file"
    )


@dataclass
class FileViewer:
    """Rerun's web viewer (its static page) and one recording, served until `stop`."""

    url: str
    file_url: str
    _http: ThreadingHTTPServer
    _stopped: threading.Event = field(default_factory=threading.Event)

    def wait(self, timeout: float | None = None) -> bool:
        return self._stopped.wait(timeout)

    def stop(self) -> None:
        self._http.shutdown()
        self._http.server_close()
        self._stopped.set()


def _handler(rrd: Path) -> type[BaseHTTPRequestHandler]:
    name = "/" + quote(rrd.name)

    class OneFile(BaseHTTPRequestHandler):
        def do_GET(self) -> None:  # http.server's name
            if self.path.split("?", 1)[0] != name:
                self.send_error(404, "only the recording is served here")
                return
            data = rrd.read_bytes()
            self.send_response(200)
            self.send_header("Content-Type", "application/octet-stream")
            self.send_header("Content-Length", str(len(data)))
            self.send_header("Access-Control-Allow-Origin", "*")
            self.end_headers()
            self.wfile.write(data)

        def log_message(self, format: str, *args: object) -> None:  # quiet: one line printed
            pass

    return OneFile


def serve_file_viewer(rrd: Path, host: str = "127.0.0.1", port: int = 9090) -> FileViewer:
    """Serve `rrd` and the web viewer (busy ports move on to free ones); returns at once."""
    import rerun as rr

    from toolstudio.record.web import free_port, shown_host

    http = ThreadingHTTPServer((host, 0), _handler(rrd))
    threading.Thread(target=http.serve_forever, name="rrd-file", daemon=True).start()
    shown = shown_host(host)
    file_url = f"http://{shown}:{http.server_address[1]}/{quote(rrd.name)}"
    wport = free_port(host, port)
    rr.serve_web_viewer(web_port=wport, open_browser=False)
    url = f"http://{shown}:{wport}/?url={quote(file_url, safe='')}"
    return FileViewer(url, file_url, http)
