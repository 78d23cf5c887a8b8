"""A real viser server in the test process: GUI handles driven from Python change the scene.

Setting a handle's value (or a button's) runs its callbacks exactly as a click in a browser does;
the assertions read the scene and the widgets the browser would be sent.
"""

from __future__ import annotations

import io
import time
import zipfile

import numpy as np
import pytest
import viser.transforms as vtf

from toolstudio.model import ToolNet
from toolstudio.studio.app import StudioApp
from toolstudio.studio.controller import StudioController
from toolstudio.studio.scene import VIEW_TITLES


@pytest.fixture(scope="module")
def model(untrained_toolnet) -> ToolNet:
    return untrained_toolnet(0)


@pytest.fixture
def app(tmp_path, model):
    c = StudioController(
        model=model, layouts_dir=tmp_path / "layouts", recordings_dir=tmp_path / "rec"
    )
    a = StudioApp(c, port=0, animate=True)
    yield a
    a.stop()
    c.close()


def _node(app: StudioApp, name: str):
    return app.server.scene.get_handle_by_name(name)


def _angle(wxyz) -> float:
    return float(vtf.SO3(np.asarray(wxyz)).as_rpy_radians().yaw)


def test_the_scene_has_the_arm_tool_tasks_and_region(app) -> None:
    assert app.port > 0 and f":{app.port}/?token=" in app.url
    for name in ("/arm/j1", "/arm/j1/j2", "/arm/j1/j2/tool/wire", "/object", "/reach",
                 "/tasks/a/start", "/tasks/a/target", "/views/camera", "/views/task"):  # fmt: skip
        assert _node(app, name) is not None, name
    start = app.c.selected_task.start
    assert tuple(_node(app, "/tasks/a/start").position[:2]) == pytest.approx(start)
    assert tuple(_node(app, "/object").position[:2]) == pytest.approx(start, abs=1e-6)
    # The "reachable" label lies outside the workspace, where no handle can cover it.
    (x0, x1), (y0, y1) = app.c.workspace_limits()
    lx, ly, _ = _node(app, "/reach-label").position
    assert not (x0 <= lx <= x1 and y0 <= ly <= y1)
    assert _node(app, "/tasks/a/start/label").text == "START a"


def test_settings_widgets_drive_the_controller_and_follow_it(app) -> None:
    p = app.panel
    p.batch.value = "5"
    p.mode.value = "trajectory"
    assert app.c.settings.batch == 5 and app.c.settings.mode == "trajectory"
    app.c.set_settings(iterations=7, fixed_tool="file")  # e.g. another tab or a script
    assert app.wait_drawn()
    assert p.iterations.value == "7" and not p.fixed_tool.disabled and not p.tool_file.disabled
    p.variant.value = "nonsense"  # a value no dropdown offers: refused, the widget is reset
    assert app.c.settings.variant == "toolstudio"
    assert app.wait_drawn() and "unknown" in app.c.messages[-1][1]
    assert p.variant.value == "toolstudio"
    p.batch.value = "0"  # refused: every tab is set back to the studio's value
    assert app.wait_drawn() and app.c.settings.batch == 5 and p.batch.value == "5"
    p.batch.value = "abc"  # letters: said in the panel, and the field shows the value in force
    assert app.wait_drawn() and app.c.settings.batch == 5 and p.batch.value == "5"
    assert app.c.messages[-1] == (
        "warning",
        "batch: 'abc' is not a whole number; type a whole number in 1..4096",
    )
    p.seed.value = ""  # a field cleared to be retyped: nothing changes, nothing is said
    assert app.c.settings.seed == 0 and p.seed.value == "" and "seed" not in app.c.messages[-1][1]


def test_add_and_remove_task_buttons_change_the_scene(app) -> None:
    app.panel.add_task_btn.value = True
    assert [t.name for t in app.c.layout.tasks] == ["a", "b"]
    assert app.wait_drawn()
    assert _node(app, "/tasks/b/target") is not None
    assert app.panel.task_choice.value == "b" and not app.panel.remove_task_btn.disabled
    app.panel.remove_task_btn.value = True
    assert app.wait_drawn()
    assert _node(app, "/tasks/b/start") is None
    assert app.panel.remove_task_btn.disabled


def test_dropping_handles_moves_the_object_or_snaps_back(app) -> None:
    app.drop("a", "start", (0.13, 0.36))
    assert app.wait_drawn()
    assert app.c.selected_task.start == (0.13, 0.36)
    assert app.panel.start_xy.value == pytest.approx((0.13, 0.36))  # the typed field follows
    assert tuple(_node(app, "/object").position[:2]) == pytest.approx((0.13, 0.36), abs=1e-6)
    app.drop("a", "start", (0.0, 0.12))  # on the arm: refused, the handle goes back
    assert app.wait_drawn()
    assert app.c.selected_task.start == (0.13, 0.36)
    assert tuple(_node(app, "/tasks/a/start").position[:2]) == pytest.approx((0.13, 0.36))
    app.drop("a", "target", (0.0, 0.03))  # out of reach: kept, flagged in the scene and panel
    assert app.wait_drawn()
    assert "out of reach" in app.scene._tasks["a"].target_label.text
    assert "out of reach" in app.panel.reach_md.content


def test_optimize_on_an_out_of_reach_target_answers_in_the_headline(app) -> None:
    """Refused at once (tests/test_reach_refusal.py): the headline says why and where instead."""
    p, c = app.panel, app.c
    app.drop("a", "target", (0.0, 0.03))
    p.optimize_btn.value = True
    c.wait(60)
    assert app.wait_drawn(30)
    run = c.last_run
    assert run is not None and run.verdict == "out_of_reach" and run.loss is None
    assert "OUT OF REACH" in p.headline.content and "#f08c00" in p.headline.content
    assert "nearest reachable target" in p.headline.content
    assert "nothing optimized" in p.progress_md.content
    assert p.execute_btn.disabled and p.export_btn.disabled


def test_optimize_execute_export_through_the_buttons(app) -> None:
    p, c = app.panel, app.c
    c.set_settings(variant="paper", batch=4, iterations=4, trials=1)
    p.optimize_btn.value = True
    c.wait(60)
    assert app.wait_drawn(30)
    run = c.last_run
    # the paper variant's traced wire is confirmed too: four iterations make no working tool
    assert run is not None and run.verdict == "failed_check"
    assert "FAILED CHECK" in p.headline.content and "#e03131" in p.headline.content
    assert run.sentence.split(": ", 1)[1] in p.headline.content  # the result's own words
    # One loss figure and one counter: the panel's and the log's are the same.
    assert f"L of the answer {run.loss:.5f}" in p.progress_md.content
    assert "iteration 4 / 4" in p.progress_md.content
    assert any(f"L = {run.loss:.5f} · iteration 4 / 4" in t for _l, t in c.messages)
    assert p.execute_btn.color == "orange" and "FAILED-CHECK" in c.export_name()
    assert len(p.loss_plot.data[0]) == 5 and np.isfinite(p.loss_plot.data[1]).all()
    assert p.progress_bar.value == pytest.approx(100.0)
    assert _node(app, "/views/candidates").visible and _node(app, "/views/prediction").visible
    assert not p.execute_btn.disabled and not p.export_btn.disabled
    theta_end = c.last_run.result.tasks[0].theta_end

    p.execute_btn.value = True
    c.wait(60)
    assert app.wait_drawn(30)
    # the Execute table states its fresh trials' rate as the verdict states its confirmation's
    assert "0 of 1 fresh trials (0 %, 0–73 %)" in p.execution_md.content
    assert run.directory.name in p.execution_md.content  # labelled with its run
    assert _angle(app.scene.j1.wxyz) == pytest.approx(theta_end[0], abs=1e-6)
    assert _angle(app.scene.j2.wxyz) == pytest.approx(theta_end[1], abs=1e-6)
    assert c.current_wire is c.last_run.wire  # the fabricated wire is on the arm now
    late = StudioApp(c, port=0)  # a server started after the run (a notebook cell) shows it
    try:
        assert late.scene.view_labels["candidates"].text == VIEW_TITLES["candidates"]
        assert late.server.scene.get_handle_by_name("/views/candidates").visible
    finally:
        late.stop()

    p.export_btn.value = True
    name, data = app.last_download
    assert (
        name.endswith(".zip") and "bend_table.csv" in zipfile.ZipFile(io.BytesIO(data)).namelist()
    )
    verdict_headline = p.headline.content
    target = c.selected_task.target
    p.target_xy.value = (0.0, 0.45)  # the typed TARGET moves the task: old results are stale
    assert app.wait_drawn(30)
    assert c.selected_task.target == (0.0, 0.45) and c.last_execution is None
    assert p.execution_md.content == ""
    assert tuple(_node(app, "/tasks/a/target").position[:2]) == pytest.approx((0.0, 0.45))
    # ... and so is the verdict: the headline is greyed and says why, until the edit is undone
    assert "answer for an earlier layout — press Optimize" in p.headline.content
    assert "OUT OF DATE" in p.headline.content
    p.target_xy.value = target
    assert app.wait_drawn(30) and p.headline.content == verdict_headline


def test_a_busy_port_moves_to_the_next_free_one(app) -> None:
    other = StudioApp(app.c, port=app.port)
    try:
        assert other.port != app.port and other.port_moved
    finally:
        other.stop()


def test_a_very_long_url_path_is_not_found_not_a_server_error(app) -> None:
    import http.client

    page = app.url.split(str(app.port), 1)[1]  # the studio's own page, with its token
    for path in ("/" + "a" * 5000, "/a" * 2500, page):
        conn = http.client.HTTPConnection("127.0.0.1", app.port, timeout=10)
        try:
            conn.request("GET", path)
            status = conn.getresponse().status
        finally:
            conn.close()
        assert status == (200 if path == page else 404), (path[:20], status)


def test_a_physical_camera_is_shown_live(tmp_path, model, monkeypatch) -> None:
    """On the twin (the real backend's code paths) an object a hand moves shows up unasked."""
    monkeypatch.setenv("TOOLSTUDIO_TWIN_DIR", str(tmp_path / "twin"))
    c = StudioController(
        backend="twin",
        model=model,
        layouts_dir=tmp_path / "layouts",
        recordings_dir=tmp_path / "rec",
        record=False,
    )
    a = StudioApp(c, port=0, animate=False)
    try:
        assert a.live_camera
        before = np.array(a.scene.camera_image.image)
        twin = c.rig.twin  # type: ignore[attr-defined]
        twin.sim.place_object((0.12, 0.42))  # as a hand would: the studio is not told
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            if not np.array_equal(np.array(a.scene.camera_image.image), before):
                break
            time.sleep(0.1)
        assert not np.array_equal(np.array(a.scene.camera_image.image), before)
    finally:
        a.stop()
        c.close()


def _forged(app: StudioApp, path: str, origin: str | None):
    """A websocket client as a script (or another program) would open one, not a browser."""
    import viser
    from websockets.sync.client import connect

    headers = {"Origin": origin} if origin else None
    return connect(
        f"ws://127.0.0.1:{app.port}{path}",
        subprotocols=[f"viser-v{viser.__version__}"],
        additional_headers=headers,
        open_timeout=10,
    )


def test_a_forged_client_without_the_token_is_refused(app) -> None:
    from websockets.exceptions import ConnectionClosed

    own = f"http://127.0.0.1:{app.port}"
    for path, origin in (("/", own), ("/?token=guess", own), ("/?token=guess", None)):
        with _forged(app, path, origin) as ws, pytest.raises(ConnectionClosed) as info:
            while True:  # whatever was sent before the close, the close comes
                ws.recv(timeout=10)
        assert info.value.rcvd is not None and info.value.rcvd.code == 1008
    assert len(app.guarded.refused) == 3 and all("token" in r for r in app.guarded.refused)
    # The token from the printed address, but claimed by another page: refused too.
    token = app.access.token
    with (
        _forged(app, f"/?token={token}", "http://127.0.0.1:1") as ws,
        pytest.raises(ConnectionClosed),
    ):
        while True:
            ws.recv(timeout=10)
    assert "origin http://127.0.0.1:1" in app.guarded.refused[-1]
    # With the token (and no Origin, as a program), the studio talks.
    with _forged(app, f"/?token={token}", None) as ws:
        assert ws.recv(timeout=10)
    assert len(app.guarded.refused) == 4


def _get(url: str) -> tuple[int, str]:
    import urllib.error
    import urllib.request

    try:
        with urllib.request.urlopen(url, timeout=10) as r:
            return r.status, r.read().decode(errors="replace")
    except urllib.error.HTTPError as e:
        return e.code, e.read().decode()


def test_the_page_without_its_token_says_which_address_to_open(app) -> None:
    """The plain address (what a user types, or an old tab after a restart) is no trap."""
    token = app.access.token
    base = f"http://127.0.0.1:{app.port}"
    for url, why in ((f"{base}/", "needs its access token"),
                     (app.url.replace(token, "an-old-one"), "another token")):  # fmt: skip
        status, text = _get(url)
        assert status == 403 and why in text and token not in text
        assert f"{base}/?websocket=ws://127.0.0.1:{app.port}/?token=…" in text
    status, text = _get(app.url)
    assert status == 200 and "<script" in text  # viser's page, which then connects


def test_refusals_are_logged_once_then_counted(app, caplog) -> None:
    from websockets.exceptions import ConnectionClosed

    with caplog.at_level("WARNING", logger="toolstudio.studio.access"):
        for _ in range(12):  # a refused viser page retries about 12 times a second
            with _forged(app, "/", None) as ws, pytest.raises(ConnectionClosed):
                while True:
                    ws.recv(timeout=10)
    lines = [r.getMessage() for r in caplog.records]
    assert len(app.guarded.refused) == 12 and len(lines) == 2, lines
    assert "refused a websocket: no valid token" in lines[0]
    assert lines[1].startswith("studio: refused 10 websockets so far")


def test_allowed_origins_are_checked_as_written() -> None:
    from toolstudio.studio.access import Access

    a = Access("127.0.0.1", 8080, "t", ("https://Lab-PC:9000/",))
    ok = "/?token=t"
    assert a.refusal("http://localhost:8080", ok) is None
    assert a.refusal("https://lab-pc:9000", ok) is None
    assert "origin" in a.refusal("http://localhost:8081", ok)
    assert "origin" in a.refusal("null", ok)  # a sandboxed frame or a file:// page
    assert "token" in a.refusal(None, "/?token=T")
    assert a.url() == "http://127.0.0.1:8080/?websocket=ws://127.0.0.1:8080/?token=t"
