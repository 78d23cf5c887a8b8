"""`toolstudio view`: which recording a path names, and the web viewer serving it over HTTP."""

from __future__ import annotations

import urllib.error
import urllib.request
from pathlib import Path
from urllib.parse import parse_qs, urlparse

import pytest

from toolstudio.cli import main
from toolstudio.record.ports import free_port
from toolstudio.record.viewer_page import QUIET_CONSOLE, RerunPage, quieted
from toolstudio.record.viewing import RecordingNotFound, find_recording, serve_file_viewer


def test_a_path_names_its_recording(tmp_path: Path) -> None:
    result = tmp_path / "res"
    result.mkdir()
    (result / "recording.rrd").write_bytes(b"rrd")
    assert find_recording(result) == result / "recording.rrd"
    studio = tmp_path / "recordings"
    (studio / "runs" / "20261223-1-a").mkdir(parents=True)
    (studio / "20261223-1-a.rrd").write_bytes(b"rrd")
    assert find_recording(studio / "runs" / "20261223-1-a") == studio / "20261223-1-a.rrd"
    assert find_recording(studio / "20261223-1-a.rrd") == studio / "20261223-1-a.rrd"
    empty = tmp_path / "empty"
    empty.mkdir()
    for path, words in [
        (empty, "--no-record"),
        (tmp_path / "none", "no run at"),
        (result / "recording.txt", "no run at"),
    ]:
        with pytest.raises(RecordingNotFound, match=words):
            find_recording(path)


def test_view_refuses_a_path_without_a_recording(tmp_path: Path, capsys) -> None:
    assert main(["view", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "holds no recording" in err[0]


def test_the_web_viewer_serves_the_recording_and_nothing_else(tmp_path: Path) -> None:
    rrd = tmp_path / "recording.rrd"
    rrd.write_bytes(b"RRF2" + bytes(range(256)) * 40)
    viewer = serve_file_viewer(rrd, port=0)
    try:
        file_url = parse_qs(urlparse(viewer.url).query)["url"][0]
        assert file_url == viewer.file_url  # the address printed opens this file
        with urllib.request.urlopen(file_url, timeout=30) as r:
            assert r.read() == rrd.read_bytes()
            assert r.headers["Access-Control-Allow-Origin"] == "*"  # the viewer's page reads it
        with urllib.request.urlopen(viewer.url, timeout=30) as r:  # Rerun's web viewer page
            html = r.read()
            assert r.status == 200 and b"<html" in html[:4096].lower()
        head = html.index(b"<head>") + len(b"<head>")  # quieted before any script of Rerun's
        assert html[head:].startswith(QUIET_CONSOLE) and b"re_viewer.js" in html
        # the page's own files come through the same port (one port to forward)
        js_url = viewer.url.split("?", 1)[0] + "re_viewer.js"
        with urllib.request.urlopen(js_url, timeout=30) as r:
            assert "javascript" in r.headers["Content-Type"] and b"console.debug(" in r.read()
        other = file_url.rsplit("/", 1)[0] + "/result.json"
        with pytest.raises(urllib.error.HTTPError) as err:
            urllib.request.urlopen(other, timeout=30)
        assert err.value.code == 404
    finally:
        viewer.stop()


def test_a_viewer_page_without_a_head_is_refused_not_served_loud() -> None:
    page = b"<html><head><title>Rerun</title></head><body></body></html>"
    assert quieted(page).startswith(b"<html><head>" + QUIET_CONSOLE + b"<title>")
    with pytest.raises(ValueError, match="pinned version"):
        quieted(b"<html><body>another page</body></html>")


def test_a_viewer_server_that_does_not_answer_is_said_in_the_page() -> None:
    page = RerunPage(f"http://127.0.0.1:{free_port('127.0.0.1', 0)}")  # nothing listens there
    r = page.get("/")
    assert r.status == 502 and b"did not answer" in r.body
