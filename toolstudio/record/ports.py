"""Ports for the servers a run's viewer needs: a busy preferred port moves on to the next."""

from __future__ import annotations

import socket

from toolstudio.record.drawing import RecordingError


def free_port(host: str, preferred: int, tries: int = 20) -> int:
    """`preferred` or one of the next `tries` ports free on `host` (0: any free port)."""
    for port in range(preferred, preferred + tries) if preferred else [0]:
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            try:
                s.bind((host, port))
            except OSError:
                continue
            return int(s.getsockname()[1])
    raise RecordingError(
        f"ports {preferred}..{preferred + tries - 1} on {host} are all busy; give another port "
        "(toolstudio view --port, serve_web(grpc_port=..., web_port=...)), or 0 for any free one"
    )


def shown_host(host: str) -> str:
    """A host a browser can open for a server bound to `host` (any-address binds name this one)."""
    return "127.0.0.1" if host in ("0.0.0.0", "::", "") else host
