"""End-to-end tests in a real browser: Debian's chromium driven by Playwright.

The studio's page loads, the arm is in the scene, Optimize names its phase in the page and leads
to a finished run, Export downloads the bend-template zip, a screenshot is left in
test-artifacts/ (git-ignored) for a person to look at, and after the tab is closed a new one
shows the same run. Rerun's web viewer page as
`toolstudio view` serves it: it loads a recording, its debug chatter silenced. Never a
downloaded browser: `.ci/run` installs Debian's `chromium` with apt.
"""

from __future__ import annotations

import contextlib
import io
import threading
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from toolstudio.optimize.state import PhaseName

CHROMIUM = Path("/usr/bin/chromium")
ARTIFACTS = Path(__file__).resolve().parents[1] / "test-artifacts"
# Flags for a headless chromium in a container.
ARGS = [
    "--no-sandbox", "--disable-background-networking", "--disable-component-update",
    "--disable-sync", "--no-first-run", "--disable-quic", "--enable-unsafe-swiftshader",
]  # fmt: skip
HIDE_NOTIFICATIONS = ".mantine-Notifications-root { display: none !important; }"

pytestmark = pytest.mark.skipif(
    not CHROMIUM.exists(), reason="Debian chromium is not installed (apt-get install chromium)"
)


@pytest.fixture
def studio(untrained_toolnet, tmp_path):
    from toolstudio.studio.app import StudioApp
    from toolstudio.studio.controller import StudioController

    model = untrained_toolnet(0)
    c = StudioController(
        model=model.eval(), layouts_dir=tmp_path / "layouts", recordings_dir=tmp_path / "rec"
    )
    c.set_settings(variant="paper", batch=4, iterations=3)
    app = StudioApp(c, port=0)
    yield app
    app.stop()
    c.close()


def _playwright():
    return pytest.importorskip(
        "playwright.sync_api", reason="playwright (the dev extra) is missing"
    )


def _launch(p):
    return p.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=ARGS)


def _connected(page) -> None:
    page.wait_for_function(
        "() => !document.body.innerText.includes('Connecting...')", timeout=60_000
    )
    page.wait_for_function(
        "() => window.__viserMutable?.nodeRefFromName?.['/arm/j1'] !== undefined",
        timeout=60_000,
    )


@contextlib.contextmanager
def _held_at_confirming(c: Any) -> Iterator[threading.Event]:
    """The run held at its first confirmation trial until the event is set (or 120 s), so the
    page can be seen showing that phase whatever the machine's speed."""
    release = threading.Event()

    def hold(topic: str) -> None:
        phase = c.progress.phase
        if topic == "progress" and phase is not None and phase.name is PhaseName.CONFIRMING:
            release.wait(120)

    unsubscribe = c.subscribe(hold)
    try:
        yield release
    finally:
        release.set()
        unsubscribe()


def test_page_loads_optimizes_and_exports_in_chromium(studio, tmp_path) -> None:
    sync_api = _playwright()
    with sync_api.sync_playwright() as p:
        browser = _launch(p)
        try:
            context = browser.new_context(
                accept_downloads=True, viewport={"width": 1400, "height": 850}
            )
            context.set_default_timeout(120_000)  # software WebGL on a loaded machine is slow
            page = context.new_page()
            page.goto(studio.url)
            _connected(page)
            with _held_at_confirming(studio.c) as release:
                page.get_by_role("button", name="Optimize").click()
                # the headline names the phase while it runs, not the last iteration
                page.wait_for_function(
                    "() => document.body.innerText.includes('confirming: trial')", timeout=120_000
                )
                release.set()
            page.wait_for_function(
                "() => document.body.innerText.includes('L of the answer')", timeout=120_000
            )
            assert studio.c.last_run is not None and not studio.c.last_run.cancelled

            export = page.get_by_role("button", name="Export bend template")
            sync_api.expect(export).to_be_enabled(timeout=30_000)
            with page.expect_download(timeout=60_000) as info:
                export.click()
            download = info.value
            assert download.suggested_filename == studio.c.export_name()
            path = tmp_path / download.suggested_filename
            download.save_as(path)
            names = zipfile.ZipFile(io.BytesIO(path.read_bytes())).namelist()
            assert {
                "bend_table.csv",
                "template.svg",
                "guide.stl",
                "guide.3mf",
                "preview.png",
            } <= set(names)

            page.add_style_tag(content=HIDE_NOTIFICATIONS)  # the software-WebGL notice
            ARTIFACTS.mkdir(exist_ok=True)
            page.screenshot(path=str(ARTIFACTS / "studio-browser.png"))

            _symbols_render_and_the_legend_has_no_dashes(page)
            _an_edit_greys_the_headline_and_a_clamp_is_said(page, studio)

            # Closing the tab loses nothing: a new tab shows the same finished run.
            page.close()
            again = context.new_page()
            again.goto(studio.url)
            again.wait_for_function(
                "() => document.body.innerText.includes('L of the answer')", timeout=60_000
            )
            assert "answer for an earlier layout" in again.inner_text("body")
            sync_api.expect(again.get_by_role("button", name="Execute")).to_be_enabled()
        finally:
            browser.close()
    assert (ARTIFACTS / "studio-browser.png").stat().st_size > 10_000


# Draws a character on a canvas in the page's font; a character no installed font has draws
# the same "missing glyph" box as a private-use one (U+E000).
DRAWN = """(ch) => {
  const c = document.createElement('canvas'); c.width = c.height = 48;
  const g = c.getContext('2d');
  g.font = '32px ' + getComputedStyle(document.body).fontFamily;
  g.fillText(ch, 4, 38);
  return Array.from(g.getImageData(0, 0, 48, 48).data).join();
}"""


def _symbols_render_and_the_legend_has_no_dashes(page) -> None:
    from toolstudio.studio.panels import GLYPHS

    missing = page.evaluate(DRAWN, "\ue000")
    assert page.evaluate(DRAWN, "✅") == missing  # the old mark: a box without an emoji font
    for name, glyph in GLYPHS.items():
        assert page.evaluate(DRAWN, glyph) != missing, name
    assert "✓ 1 task(s), all within reach" in page.inner_text("body")
    legend = page.locator(".u-legend").first.inner_text()
    assert "best L" in legend and "--" not in legend


def _type_into(page, label: str, text: str) -> None:
    """Type as a user does, key by key, into the first number of a labelled vector field."""
    page.evaluate(
        "(label) => { const l = [...document.querySelectorAll('label')]"
        ".find(l => l.textContent === label); const e = document.getElementById(l.htmlFor);"
        " e.scrollIntoView(); e.focus(); e.select(); }",
        label,
    )
    page.keyboard.type(text)
    page.keyboard.press("Tab")


def _an_edit_greys_the_headline_and_a_clamp_is_said(page, studio) -> None:
    _type_into(page, "TARGET x, y (m)", "0.9")
    page.wait_for_function(
        "() => document.body.innerText.includes('answer for an earlier layout — press Optimize')",
        timeout=60_000,
    )
    page.wait_for_function(
        "() => document.body.innerText.includes('TARGET x 0.9 is outside')", timeout=60_000
    )
    assert "SUCCESS" not in page.inner_text("body").split("toolstudio ·")[0]


@pytest.fixture
def other_site(tmp_path):
    """Another web page on this machine (another local port), as any site a user opens."""
    import http.server
    import threading

    root = tmp_path / "site"
    root.mkdir()
    handler = lambda *a, **kw: http.server.SimpleHTTPRequestHandler(*a, directory=root, **kw)  # noqa: E731
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    yield root, f"http://127.0.0.1:{server.server_address[1]}"
    server.shutdown()


def test_only_the_studios_own_page_with_its_token_connects(studio, other_site) -> None:
    import viser

    sync_api = _playwright()
    root, site = other_site
    # Even knowing the token, a page from another origin is refused (1008) before it is heard.
    (root / "attack.html").write_text(
        f"<script>const ws = new WebSocket('ws://127.0.0.1:{studio.port}/?token="
        f"{studio.access.token}', ['viser-v{viser.__version__}']);"
        "ws.onopen = () => ws.send(new Uint8Array([1, 2, 3]));"
        "ws.onclose = (e) => { window.closedWith = e.code; };</script>"
    )
    with sync_api.sync_playwright() as p:
        browser = _launch(p)
        try:
            page = browser.new_page()
            page.goto(f"{site}/attack.html")
            page.wait_for_function("() => window.closedWith !== undefined", timeout=30_000)
            assert page.evaluate("window.closedWith") == 1008
            assert any(f"origin {site}" in r for r in studio.guarded.refused)

            # The studio's own address without the token: not "Connecting..." forever, but
            # what to open instead (the token left out); no viser page, so no retries either.
            n = len(studio.guarded.refused)
            bare = browser.new_page()
            bare.goto(f"http://127.0.0.1:{studio.port}/")
            text = bare.inner_text("body")
            assert "this studio needs its access token" in text
            assert f"?websocket=ws://127.0.0.1:{studio.port}/?token=…" in text
            assert studio.access.token not in bare.content()
            assert bare.evaluate("() => window.__viserMutable === undefined")
            assert len(studio.guarded.refused) == n

            # The printed address works.
            good = browser.new_page()
            good.goto(studio.url)
            _connected(good)
        finally:
            browser.close()


def _field(page, label: str):
    """The input a viser label names: the one in the row of that label (a number input's id is
    the label's `for`; a text input has no id)."""
    page.wait_for_function(
        f"() => [...document.querySelectorAll('label')].some(l => l.textContent === '{label}')",
        timeout=60_000,
    )
    return page.locator(f"xpath=//label[text()='{label}']/ancestor::div[.//input][1]//input").first


def test_two_tabs_agree_on_every_setting(studio) -> None:
    """What one tab sets, the other shows; what the studio refuses, both tabs roll back."""
    sync_api = _playwright()
    with sync_api.sync_playwright() as p:
        browser = _launch(p)
        try:
            # One context each: two windows, both in front (a background tab barely renders).
            tabs = [
                browser.new_context(viewport={"width": 1400, "height": 850}).new_page()
                for _ in range(2)
            ]
            for tab in tabs:
                tab.goto(studio.url)
                _connected(tab)
            one, other = (_field(tab, "Batch") for tab in tabs)
            one.fill("7", timeout=60_000, force=True)
            sync_api.expect(other).to_have_value("7", timeout=30_000)
            assert studio.c.settings.batch == 7
            one.fill(
                "0", timeout=60_000
            )  # the studio refuses it: every tab goes back to the studio's value
            for field in (one, other):
                sync_api.expect(field).to_have_value("7", timeout=30_000)
            assert studio.c.settings.batch == 7
            assert "batch must be" in studio.c.messages[-1][1]
            # Letters, typed key by key: the field shows the value in force again (not a blank
            # field) and the panel says what to type.
            one.click(timeout=60_000, force=True)
            one.press("Control+A")
            one.press_sequentially("abc")
            for field in (one, other):
                sync_api.expect(field).to_have_value("7", timeout=30_000)
            tabs[0].wait_for_function(
                "() => document.body.innerText.includes('is not a whole number; type a whole "
                "number in 1..4096')",
                timeout=30_000,
            )
            assert studio.c.settings.batch == 7
        finally:
            browser.close()


def _plotted(page) -> list[float]:
    """The x values (iterations) the page's loss chart holds, as uPlot has them."""
    return page.evaluate(
        "() => { const u = Object.values(window.__viserTestpoints?.uplots ?? {})[0];"
        " return u ? Array.from(u.chart.data[0]) : []; }"
    )


def test_a_tab_that_joins_mid_run_gets_the_whole_loss_history(studio) -> None:
    sync_api = _playwright()
    studio.c.set_settings(iterations=5000)  # long enough to join while it runs
    with sync_api.sync_playwright() as p:
        browser = _launch(p)
        try:
            first = browser.new_context(viewport={"width": 1400, "height": 850}).new_page()
            first.goto(studio.url)
            _connected(first)
            job = studio.c.start_optimize()
            first.wait_for_function(
                "() => Object.values(window.__viserTestpoints?.uplots ?? {})[0]"
                "?.chart.data[0].length >= 20",
                timeout=120_000,
            )
            joined_at = studio.c.progress.iteration
            late = browser.new_context(viewport={"width": 1400, "height": 850}).new_page()
            late.goto(studio.url)
            _connected(late)
            late.wait_for_function(
                "() => Object.values(window.__viserTestpoints?.uplots ?? {})[0]"
                f"?.chart.data[0].length > {joined_at}",
                timeout=60_000,
            )
            xs = _plotted(late)
            assert studio.c.status == "optimizing"  # it joined a run still going
            # Every iteration from the first, not only those since it joined.
            assert xs[: joined_at + 1] == list(range(joined_at + 1))
        finally:
            studio.c.cancel()
            browser.close()
    assert job.result(timeout=120).cancelled


def _small_recording(path: Path, recording_id: str) -> None:
    """A recording of the toolstudio application: three iterations of one scalar."""
    import rerun as rr

    rec = rr.RecordingStream("toolstudio", recording_id=recording_id)
    rec.save(path)
    for i in range(3):
        rec.set_time("iteration", sequence=i)
        rec.log("/optim/loss", rr.Scalars([1.0 / (i + 1)]))
    rec.flush()
    rec.disconnect()


def test_the_rerun_viewer_page_loads_a_run_without_its_debug_chatter(tmp_path) -> None:
    """`toolstudio view`'s page (Rerun's, through `record.viewer_page`) starts the viewer, which
    loads the recording, and none of the viewer's console.debug messages reach the console;
    with `?console_debug` (Rerun's page as it comes) they do: thousands, the control."""
    from toolstudio.record.viewing import serve_file_viewer

    sync_api = _playwright()
    rrd = tmp_path / "run.rrd"
    _small_recording(rrd, "viewer-page-test")
    viewer = serve_file_viewer(rrd, port=0)
    counts: dict[str, dict[str, int]] = {}
    try:
        with sync_api.sync_playwright() as p:
            browser = _launch(p)
            try:
                for name, url in (("quiet", viewer.url), ("loud", viewer.url + "&console_debug")):
                    page = browser.new_page(viewport={"width": 800, "height": 500})
                    seen = counts.setdefault(name, {})

                    def count(m: Any, seen: dict[str, int] = seen) -> None:
                        seen[m.type] = seen.get(m.type, 0) + 1

                    page.on("console", count)
                    page.goto(url)
                    # the viewer's state (a protobuf) names the recording once it holds it
                    page.wait_for_function(
                        "() => window._handle && new TextDecoder().decode("
                        "window._handle.viewer_state()).includes('viewer-page-test')",
                        timeout=120_000,
                    )
                    page.close()
            finally:
                browser.close()
    finally:
        viewer.stop()
    assert counts["quiet"].get("debug", 0) == 0
    assert counts["loud"].get("debug", 0) > 100  # the chatter the page silences
    assert counts["quiet"].get("info", 0) + counts["quiet"].get("log", 0) > 0  # the rest stays
