"""The studio as a viser app in a browser tab: one server showing one controller.

GUI callbacks only call controller methods (long ones start work on the controller's worker and
return at once). The controller tells the app *what* changed; one render thread of the app
coalesces those topics and redraws at most ~20 times a second, each redraw batched in
`server.atomic()`, so a fast optimisation never waits for the browser and the browser never sees
half a scene. Everything is drawn on the shared `server.scene` / `server.gui`, so every tab sees
the same state, and a tab that closes takes nothing with it: the state lives in the controller.

Notebook use::

    from toolstudio.studio import StudioController, serve
    app = serve(StudioController(), port=8080)
    from IPython.display import IFrame; IFrame(app.url, width=1200, height=700)
"""

from __future__ import annotations

import contextlib
import io
import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import viser

from toolstudio.studio.access import Access, guard, new_token, serve_help_page, serve_pages_safely
from toolstudio.studio.controller import StudioController
from toolstudio.studio.panels import ControlPanel
from toolstudio.studio.scene import TableScene
from toolstudio.studio.state import StudioError

log = logging.getLogger(__name__)

MIN_REDRAW_S = 0.05  # at most ~20 redraws a second
MIN_IMAGES_S = 0.25  # the progress images at most 4 times a second during a run
LIVE_CAMERA_S = 0.5  # a physical camera is redrawn this often (the simulator's only on change)


class StudioApp:
    """A viser server drawing a `StudioController`; `stop()` (or `with`) shuts it down."""

    def __init__(
        self,
        controller: StudioController,
        host: str = "127.0.0.1",
        port: int = 8080,
        *,
        rerun_url: str | None = None,
        animate: bool = True,
        allow_origins: tuple[str, ...] = (),
        token: str | None = None,
    ) -> None:
        """port 0 picks a free port; a busy port moves to the next free one (`port_moved`).

        Only the studio's own pages opened through `url` (it carries a per-launch token, or
        `token`) may connect; `allow_origins` adds pages served elsewhere (`--allow-origin`).
        """
        self.c = controller
        self.requested_port = port
        self.animate = animate
        serve_pages_safely()
        # viser prints its own box with the address without the token, the one address that
        # never connects: only the studio's line (with the token) is printed.
        with contextlib.redirect_stdout(io.StringIO()):
            self.server = viser.ViserServer(host=host, port=port, label="toolstudio", verbose=False)
        self.host = host
        self.port = int(self.server.get_port())
        self.access = Access(host, self.port, token or new_token(), tuple(allow_origins))
        self.guarded = guard(self.server, self.access)
        serve_help_page(self.server, self.access)
        self.last_download: tuple[str, bytes] | None = None
        self.scene = TableScene(self.server, controller, self._on_pose)
        self.panel = ControlPanel(
            self.server.gui, controller, self._guard, self._on_export, self._refresh, rerun_url
        )
        with self.server.atomic():
            self.scene.setup()
            self.panel.setup()
            # a server started after a run (a notebook cell) shows that run, not the empty hints
            self.scene.update_progress()
            self.panel.sync_best_tool()
        self._dirty: set[str] = set()
        self._cond = threading.Condition()
        self._stopping = False
        self._requested = 0  # changes reported so far
        self._drawn = 0  # changes drawn so far
        self._images_at = 0.0  # when the progress images were last drawn
        self._images_due: float | None = None  # when held-back images are to be drawn
        # A real camera sees the world change without the controller knowing (a hand placing the
        # object), so it is shown live; the simulated one changes only through the controller.
        self.live_camera = controller.rig.live_camera
        self._camera_due = time.monotonic() + LIVE_CAMERA_S
        self._unsubscribe = controller.subscribe(self._on_change)
        self._thread = threading.Thread(target=self._render_loop, name="studio-render", daemon=True)
        self._thread.start()

    # -- addresses -------------------------------------------------------------------------------
    @property
    def url(self) -> str:
        """The address to open (with the token): no other page can drive this studio."""
        return self.access.url()

    @property
    def port_moved(self) -> bool:
        return self.requested_port not in (0, self.port)

    # -- callbacks from the browser ------------------------------------------------------------------
    def _guard(self, event: Any, action: Callable[[], Any]) -> bool:
        """Run a controller action; a refusal becomes a notification in the tab that asked."""
        client = getattr(event, "client", None)
        try:
            action()
            return True
        except StudioError as exc:
            self._tell(client, "Not possible", str(exc))
        except Exception as exc:  # an unexpected failure must not kill the panel
            log.exception("studio action failed")
            self._tell(client, "Error", f"{type(exc).__name__}: {exc}")
        return False

    def _refresh(self) -> None:
        for topic in ("settings", "layout"):
            self._on_change(topic)

    def _tell(self, client: Any, title: str, body: str) -> None:
        self.c._say(body, "warning")
        if client is not None:
            client.add_notification(title, body, auto_close_seconds=8.0, color="red")

    def _on_pose(self, task: str, key: str, xy: tuple[float, float]) -> None:
        """A START/TARGET handle was dropped: the controller decides, the handle follows it."""
        setter = self.c.set_start if key == "start" else self.c.set_target

        def action() -> None:
            try:
                setter(xy, task)
            finally:  # refused or clamped: put the handle where the controller has the pose
                t = next((t for t in self.c.layout.tasks if t.name == task), None)
                if t is not None:
                    self.scene.place_handle(task, key, getattr(t, key))

        self._guard(None, action)

    def drop(self, task: str, key: str, xy: tuple[float, float]) -> None:
        """What dropping a handle in a browser does (for scripts and tests without one)."""
        self._on_pose(task, key, xy)

    def _on_export(self, event: Any) -> None:
        name, data = self.c.export_name(), self.c.export()
        self.last_download = (name, data)
        client = getattr(event, "client", None)
        if client is not None:
            client.send_file_download(name, data, save_immediately=True)
        else:
            self.server.send_file_download(name, data, save_immediately=True)

    # -- redrawing -------------------------------------------------------------------------------
    def _on_change(self, topic: str) -> None:
        with self._cond:
            self._dirty.add(topic)
            self._requested += 1
            self._cond.notify_all()

    def _render_loop(self) -> None:
        while True:
            with self._cond:
                while not self._dirty and not self._stopping:
                    # Images held back by the rate limit are drawn when their time comes.
                    now = time.monotonic()
                    dues = [d for d in (self._images_due, self._live_due()) if d is not None]
                    wait = min(dues) - now if dues else None
                    if self._images_due is not None and self._images_due <= now:
                        self._dirty.add("images")
                        break
                    if self.live_camera and self._camera_due <= now:
                        self._camera_due = now + LIVE_CAMERA_S
                        self._dirty.add("camera")
                        break
                    self._cond.wait(wait)
                if self._stopping:
                    return
                topics, self._dirty = self._dirty, set()
                seen = self._requested
            try:
                self._redraw(topics)
            except Exception:  # keep drawing later changes even if one redraw failed
                log.exception("studio redraw failed")
            with self._cond:
                self._drawn = seen
                self._cond.notify_all()
            time.sleep(MIN_REDRAW_S)

    def _redraw(self, topics: set[str]) -> None:
        with self.server.atomic():
            if "layout" in topics:
                self.scene.update_tasks()
                self.scene.hide_plan()  # the plan was for the poses before the edit
            if topics & {"scene", "layout"}:
                self.scene.update_arm()
                self.scene.update_camera()
            elif "camera" in topics and self.c.status not in ("executing",):
                self.scene.update_camera()
            if topics & {"progress", "images", "run"}:
                self._progress_images(final=self.c.status != "optimizing")
            self.panel.sync(topics)
        self.server.flush()
        if "execution" in topics and self.animate:
            ex = self.c.last_execution
            if ex is not None:
                for replay in ex.replays:
                    self.scene.play(replay.frames)
            with self.server.atomic():
                self.scene.update_arm()
                self.scene.update_camera()
            self.server.flush()

    def _progress_images(self, final: bool) -> None:
        """Candidates, prediction, plan and best tool: PNG-encoding them is most of a redraw
        (≈20 ms), so during a run they follow at most every `MIN_IMAGES_S`; the last is drawn."""
        now = time.monotonic()
        if final or now - self._images_at >= MIN_IMAGES_S:
            self._images_at, self._images_due = now, None
            self.scene.update_progress()
            self.panel.sync_best_tool()
        elif self._images_due is None:
            self._images_due = self._images_at + MIN_IMAGES_S

    def _live_due(self) -> float | None:
        return self._camera_due if self.live_camera else None

    def wait_drawn(self, timeout: float = 10.0) -> bool:
        """Wait until every change reported so far is drawn (tests, screenshots)."""
        deadline = time.monotonic() + timeout
        with self._cond:
            target = self._requested
            while self._drawn < target:
                left = deadline - time.monotonic()
                if left <= 0 or not self._thread.is_alive():
                    return False
                self._cond.wait(left)
        return True

    # -- lifetime --------------------------------------------------------------------------------
    def stop(self) -> None:
        self._unsubscribe()
        with self._cond:
            self._stopping = True
            self._cond.notify()
        self._thread.join(timeout=5)
        self.server.stop()

    def __enter__(self) -> StudioApp:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def serve(
    controller: StudioController | None = None,
    host: str = "127.0.0.1",
    port: int = 8080,
    **kwargs: Any,
) -> StudioApp:
    """Serve a controller (a new default one if None) and return the running app."""
    return StudioApp(controller or StudioController(), host, port, **kwargs)
