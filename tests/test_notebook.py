"""examples/studio.ipynb, executed top to bottom by a real Jupyter kernel (nbclient + ipykernel).

Skipped, saying how to get it, when the `notebook` extra is not installed. The run inside is a
real (small) optimisation with the shipped model; its recording is read back with Rerun's reader.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from toolstudio.studio.state import Settings

REPO = Path(__file__).resolve().parents[1]
NOTEBOOK = REPO / "examples" / "studio.ipynb"
EXTRA = "the notebook extra is not installed: pip install -e '.[notebook]'"

nbclient = pytest.importorskip("nbclient", reason=EXTRA)
nbformat = pytest.importorskip("nbformat", reason=EXTRA)
pytest.importorskip("ipykernel", reason=EXTRA)
pytest.importorskip("rerun_notebook", reason=EXTRA)


def outputs(cell) -> list[dict]:
    return [dict(o) for o in cell.get("outputs", [])]


@pytest.fixture(scope="module")
def executed(tmp_path_factory):
    """The notebook run in a scratch folder (its recordings/ land there, not in the repository)."""
    work = tmp_path_factory.mktemp("notebook")
    nb = nbformat.read(NOTEBOOK, as_version=4)
    before = os.environ.get("PYTHONPATH")
    # the kernel (a child process) imports this checkout's toolstudio
    os.environ["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO), before) if p)
    try:
        client = nbclient.NotebookClient(
            nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(work)}}
        )
        client.execute()
    finally:
        if before is None:
            del os.environ["PYTHONPATH"]
        else:
            os.environ["PYTHONPATH"] = before
    return nb, work


def test_the_notebook_runs_and_optimizes(executed):
    nb, work = executed
    errors = [o for c in nb.cells for o in outputs(c) if o.get("output_type") == "error"]
    assert not errors, errors
    text = "".join(
        o.get("text", "") for c in nb.cells for o in outputs(c) if o.get("output_type") == "stream"
    )
    assert "L = " in text and "cancelled: False" in text
    d = Settings()  # the panel's defaults, not numbers written into a comment
    assert f"the studio's defaults: batch {d.batch}, {d.iterations} iterations" in text
    (result,) = (work / "recordings" / "runs").glob("*/result.json")
    assert json.loads(result.read_text())["verdict_text"] in text  # the verdict is printed
    runs = list((work / "recordings" / "runs").iterdir())
    assert len(runs) == 1 and (runs[0] / "result.json").exists()


def test_the_scene_is_embedded_not_linked(executed):
    """The HTML carries the scene itself (srcdoc), so a remote Jupyter's browser can show it."""
    nb, _ = executed
    html = [
        o["data"]["text/html"]
        for c in nb.cells
        for o in outputs(c)
        if "text/html" in o.get("data", {}) and "<iframe" in o["data"]["text/html"]
    ]
    assert len(html) == 1
    assert "srcdoc=" in html[0] and 'src="http' not in html[0]
    assert len(html[0]) > 10_000  # the viewer and the scene's messages, not a link


def test_the_recording_is_shown_in_rerun_s_widget(executed):
    from rerun.chunk import RrdReader

    from toolstudio.record import blueprint

    nb, work = executed
    views = [
        o["data"]["application/vnd.jupyter.widget-view+json"]
        for c in nb.cells
        for o in outputs(c)
        if "application/vnd.jupyter.widget-view+json" in o.get("data", {})
    ]
    assert views, "no widget output: the Rerun viewer was not displayed"
    (rrd,) = (work / "recordings").glob("*.rrd")
    store = RrdReader(rrd).stream().collect()
    tools = store.reader(index="iteration", contents=blueprint.BEST_TOOL).to_arrow_table()
    assert tools.column("iteration").to_pylist() == list(range(6))  # iterations 0..5


def test_the_committed_notebook_has_no_outputs():
    nb = nbformat.read(NOTEBOOK, as_version=4)
    nbformat.validate(nb)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code and all(not c.outputs and c.execution_count is None for c in code)
