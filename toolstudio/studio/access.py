"""Who may drive the studio: only its own pages, opened through the address it prints.

Binding to 127.0.0.1 is not enough: any web page the user opens may open a websocket to any
address, e.g. a page from another local port saving layouts or pressing Execute. So every
websocket is checked before any message is handled: its Origin must be a page the studio served
(or one given with `--allow-origin`), and it must carry the per-launch token of the printed
address (as Jupyter does), whatever Origin it claims (docs/studio.md).

viser 1.1 has no public hook into its websocket handshake, so `guard` places the check first
among the websocket server's connection callbacks (they run before any message is read) and
drops messages of a connection that was not accepted. These are viser's private attributes,
which is why viser is pinned exactly. A page opened without the token would only show
"Connecting..." forever, so `serve_help_page` answers it with a short page saying what to open
instead; the guard logs the first refusal of each kind and then only counts (a refused viser
page retries about 12 times a second).
"""

from __future__ import annotations

import asyncio
import hmac
import html
import http
import logging
import secrets
from dataclasses import dataclass, field
from pathlib import PosixPath
from typing import Any
from urllib.parse import parse_qs, urlsplit

from websockets.datastructures import Headers
from websockets.http11 import Response

log = logging.getLogger(__name__)

LOCAL_NAMES = ("127.0.0.1", "localhost", "[::1]")
REFUSED = 1008  # websocket close code: policy violation


def new_token() -> str:
    return secrets.token_urlsafe(24)


def normal_origin(origin: str) -> str:
    """`scheme://host[:port]`, lower case, no path (what a browser sends as Origin)."""
    parts = urlsplit(origin.strip())
    if parts.scheme not in ("http", "https") or not parts.netloc:
        raise ValueError(f"origin {origin!r} is not scheme://host[:port], e.g. http://my-host:8080")
    return f"{parts.scheme}://{parts.netloc}".lower()


@dataclass(frozen=True)
class Access:
    """The rule for one served studio: its address, its token and any extra allowed origins."""

    host: str
    port: int
    token: str = field(default_factory=new_token)
    allow_origins: tuple[str, ...] = ()

    @property
    def page_host(self) -> str:
        return "127.0.0.1" if self.host in ("0.0.0.0", "", "::") else self.host

    def origins(self) -> set[str]:
        names = {self.page_host}
        if self.page_host in LOCAL_NAMES or self.host in ("0.0.0.0", "", "::"):
            names |= set(LOCAL_NAMES)
        own = {f"http://{n}:{self.port}" for n in names}
        return own | {normal_origin(o) for o in self.allow_origins}

    def url(self, token: str | None = None) -> str:
        """The address to open: the page, told to connect with the token (or `token`)."""
        base = f"{self.page_host}:{self.port}"
        return (
            f"http://{base}/?websocket=ws://{base}/?token={self.token if token is None else token}"
        )

    def page_refusal(self, path: str) -> str | None:
        """Why the page at `path` would never connect (no or another token), or None."""
        given = parse_qs(urlsplit(path).query).get("websocket", [""])[0]
        if not given:
            return "this studio needs its access token"
        token = parse_qs(urlsplit(given).query).get("token", [""])[0]
        if not hmac.compare_digest(token.encode(), self.token.encode()):
            return "this address carries another token (one of an earlier launch?)"
        return None

    def refusal(self, origin: str | None, path: str) -> str | None:
        """Why a websocket handshake is refused, or None to accept it."""
        if origin is not None:
            try:
                ok = normal_origin(origin) in self.origins()
            except ValueError:
                ok = False
            if not ok:
                return f"origin {origin} is not the studio's page (start it with --allow-origin)"
        given = parse_qs(urlsplit(path).query).get("token", [""])[0]
        if not hmac.compare_digest(given.encode(), self.token.encode()):
            return "no valid token: open the address the studio printed"
        return None


class ServedRoot(PosixPath):
    """viser's page folder, which a request's URL path is joined to: a name too long for the
    OS is no file (404). `Path.is_file` raises ENAMETOOLONG there, and a 5,000-character URL
    got a 500 with viser's traceback in the log."""

    def is_file(self) -> bool:
        try:
            return super().is_file()
        except OSError:
            return False


def serve_pages_safely() -> None:
    """Make every viser server serve its pages from a `ServedRoot` (idempotent).

    viser reads its page folder once, when its server thread starts, so the folder is swapped
    in `WebsockServer.start`; like `guard`, this relies on viser's pinned internals.
    """
    from viser import infra

    start = infra.WebsockServer.start
    if getattr(start, "served_root", False):
        return

    def start_with_served_root(self: Any) -> None:
        root = self._http_server_root
        if root is not None and not isinstance(root, ServedRoot):
            self._http_server_root = ServedRoot(root)
        start(self)

    start_with_served_root.served_root = True  # type: ignore[attr-defined]
    infra.WebsockServer.start = start_with_served_root  # type: ignore[method-assign]


@dataclass
class Guarded:
    """What the guard decided so far: open connections it accepted, reasons it refused."""

    accepted: set[int] = field(default_factory=set)
    refused: list[str] = field(default_factory=list)

    def refuse(self, reason: str) -> None:
        """Count a refusal; log the first, then only at 10, 100, ... (a page retries fast)."""
        self.refused.append(reason)
        n = len(self.refused)
        if n == 1:
            log.warning("studio: refused a websocket: %s (further refusals are counted)", reason)
        elif n in LOG_REFUSALS_AT or n % LOG_REFUSALS_AT[-1] == 0:
            log.warning("studio: refused %d websockets so far (the latest: %s)", n, reason)


LOG_REFUSALS_AT = (10, 100, 1000)  # then every 1000th
HELP_PAGE = """<!doctype html><html><head><meta charset="utf-8"><title>toolstudio: open the \
address with its token</title></head><body style="font-family:sans-serif;max-width:44em;\
margin:3em auto;line-height:1.5;background:#1a1b1e;color:#e9ecef">
<h2>{reason}</h2>
<p>Open the address printed in the terminal where the studio runs (<code>toolstudio
studio: open …</code>, or <code>toolstudio script: watch at …</code>); it reads</p>
<p><code style="background:#2c2e33;padding:.3em">{example}</code></p>
<p>It carries a token made for this launch (as Jupyter does), so that no other web page and
no other program on this machine can drive the studio. A restarted studio has a new token:
copy the address again.</p></body></html>
"""


def help_page(access: Access, reason: str) -> bytes:
    """What a page opened without this launch's token shows (the token itself left out)."""
    example = access.url("…")
    return HELP_PAGE.format(reason=html.escape(reason), example=html.escape(example)).encode()


def serve_help_page(server: Any, access: Access) -> bool:
    """Answer GET / without this launch's token with `help_page`; False if viser changed.

    viser's HTTP handler is the `process_request` of its websockets server, which only the
    coroutine serving it holds (`serve_future`); it is wrapped there, in the server's loop.
    """
    ws = server._websock_server
    loop = ws._background_event_loop

    async def wrap() -> bool:
        for task in asyncio.all_tasks():
            frame = getattr(task.get_coro(), "cr_frame", None)
            served = None if frame is None else frame.f_locals.get("serve_future")
            if served is not None and getattr(served, "process_request", None) is not None:
                served.process_request = _page_check(served.process_request, access)
                return True
        return False

    done = asyncio.run_coroutine_threadsafe(wrap(), loop).result(timeout=10)
    if not done:
        log.warning("studio: cannot serve the token help page (viser's HTTP server changed)")
    return done


def _page_check(inner: Any, access: Access) -> Any:
    def process_request(connection: Any, request: Any) -> Any:
        path = request.path.partition("?")[0]
        page = request.headers.get("Upgrade") != "websocket" and path in ("/", "/index.html")
        reason = access.page_refusal(request.path) if page else None
        if reason is None:
            return inner(connection, request)
        body = help_page(access, reason)
        headers = Headers(
            {"Content-Type": "text/html; charset=utf-8", "Content-Length": str(len(body))}
        )
        return Response(http.HTTPStatus.FORBIDDEN, "Forbidden", headers, body)

    return process_request


def guard(server: Any, access: Access) -> Guarded:
    """Refuse every websocket of `server` (a viser.ViserServer) that `access` does not accept."""
    ws = server._websock_server
    record = Guarded()
    accepted = record.accepted

    async def check(conn: Any) -> None:
        raw = ws._live_connections.get(conn.client_id)
        request = getattr(raw, "request", None)
        reason: str | None
        if request is None:
            reason = "no handshake"
        else:
            reason = access.refusal(request.headers.get("Origin"), request.path)
        if reason is None:
            accepted.add(conn.client_id)
            return

        async def ignore(*_args: Any) -> None:
            return None

        conn._handle_incoming_message = ignore  # its own handlers (camera) hear nothing either
        record.refuse(reason)
        if raw is not None:
            await raw.close(REFUSED, reason[:120])

    async def forget(conn: Any) -> None:
        accepted.discard(conn.client_id)

    handle = ws._handle_incoming_message

    async def only_accepted(client_id: Any, message: Any) -> None:
        if client_id in accepted:
            await handle(client_id, message)

    ws._handle_incoming_message = only_accepted
    ws._client_connect_cb.insert(0, check)
    ws.on_client_disconnect(forget)
    ws.disconnect_all_clients()  # any connection made before the guard reconnects through it
    return record
