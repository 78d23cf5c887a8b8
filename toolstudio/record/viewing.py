"""A recording served with Rerun's web viewer from this process, the file over plain HTTP.

The web viewer fetches `?url=http://…/NAME.rrd` in one request and decodes it locally; the same
file streamed through a gRPC proxy (`rerun --serve-web FILE`) arrives message by message.
The page and the file share one port (`viewer_page`: Rerun's page with its debug chatter
silenced); of the run's directory only that one file is served.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import quote

from toolstudio.record.drawing import RecordingError
from toolstudio.record.paths import RUN_RECORDING
from toolstudio.record.ports import shown_host
from toolstudio.record.viewer_page import ViewerServer, serve_viewer_page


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
    """Rerun's web viewer (its page, quieted: `viewer_page`) and one recording, on one port,
    served until `stop`."""

    url: str
    file_url: str
    _server: ViewerServer
    _stopped: threading.Event = field(default_factory=threading.Event)

    def wait(self, timeout: float | None = None) -> bool:
        return self._stopped.wait(timeout)

    def stop(self) -> None:
        self._server.stop()
        self._stopped.set()


def serve_file_viewer(rrd: Path, host: str = "127.0.0.1", port: int = 9090) -> FileViewer:
    """Serve `rrd` and the web viewer (a busy port moves on to a free one); returns at once."""
    name = "/" + quote(rrd.name)
    server = serve_viewer_page(host, port, files={name: rrd})
    base = f"http://{shown_host(host)}:{server.port}"
    file_url = base + name
    return FileViewer(f"{base}/?url={quote(file_url, safe='')}", file_url, server)
