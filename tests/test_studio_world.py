"""The studio and `toolstudio script` in a world the model never saw (`--world`, [studio] world):
the rig the scene shows and Execute runs on is the world's, each run's check and confirmation
happen there, and result.json and the execution record name it."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from toolstudio.checkpoint import save_checkpoint, shipped_model_path
from toolstudio.cli import main
from toolstudio.config import DEFAULT_RIG
from toolstudio.studio.controller import StudioController
from toolstudio.world import load_world

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = """
[studio]
layout = "{layout}"
world = "slippery"

[[step]]
action = "settings"
variant = "paper"
batch = 4
iterations = 2
trials = 2

[[step]]
action = "optimize"

[[step]]
action = "execute"
"""


@pytest.fixture(scope="module")
def model_args(tmp_path_factory, untrained_toolnet) -> list[str]:
    if shipped_model_path().exists():
        return []
    path = tmp_path_factory.mktemp("model") / "world-test.pt"
    save_checkpoint(path, untrained_toolnet(0), DEFAULT_RIG, {"note": "world tests"})
    return ["--model", str(path)]


def test_a_script_with_a_world_runs_and_executes_there(tmp_path: Path, model_args) -> None:
    script = tmp_path / "run.toml"
    script.write_text(SCRIPT.format(layout=ROOT / "layouts" / "push-lateral.toml"))
    summary = tmp_path / "summary.json"
    argv = ["script", str(script), "--recordings", str(tmp_path / "rec"), "--no-record"]
    argv += ["--summary", str(summary), "--output-dir", str(tmp_path), "--allow-failure"]
    assert main([*argv, *model_args]) == 0
    run_dir = Path(json.loads(summary.read_text())["steps"][1]["directory"])
    result = json.loads((run_dir / "result.json").read_text())
    slippery = load_world("slippery", DEFAULT_RIG)
    assert result["confirmation"]["world"]["name"] == "slippery"  # the verdict's trials
    execution = json.loads((run_dir / "execution.json").read_text())
    assert execution["world"] == json.loads(json.dumps(slippery.to_json()))  # Execute's trials
    assert execution["perturbation"] == slippery.perturbation.to_json()


def test_the_command_lines_world_wins_over_the_files(tmp_path: Path) -> None:
    script = tmp_path / "run.toml"
    script.write_text('[studio]\nworld = "moon"\n[[step]]\naction = "settings"\nbatch = 4\n')
    argv = ["script", str(script), "--world", "sticky", "--no-record"]
    assert main([*argv, "--recordings", str(tmp_path / "rec")]) == 0  # "moon" is never read


def test_the_studio_in_a_world_stages_its_scene_there_and_says_so(tmp_path: Path) -> None:
    folders = {"layouts_dir": tmp_path / "layouts", "recordings_dir": tmp_path / "rec"}
    with StudioController(world="big-object", **folders) as inside:
        inside.settle()
        big = inside.task_image()
        assert inside.rig.config == load_world("big-object", DEFAULT_RIG).rig
        assert inside.world_line.startswith("world: big-object (not the training simulator)")
    with StudioController(**folders) as plain:
        plain.settle()
        small = plain.task_image()
        assert plain.world_line == "world: the training simulator"
    # the same START, a 48 mm object instead of 40 mm: the camera sees the world's object
    assert big.sum() > small.sum() * 1.2


def test_the_panel_says_which_world_the_studio_is_in(tmp_path: Path, untrained_toolnet) -> None:
    from toolstudio.studio.app import StudioApp

    folders = {"layouts_dir": tmp_path / "layouts", "recordings_dir": tmp_path / "rec"}
    with StudioController(model=untrained_toolnet(0), world="slippery", **folders) as c:
        app = StudioApp(c, port=0)
        try:
            line = app.panel.world_md.content
        finally:
            app.stop()
    assert line.startswith("world: slippery (not the training simulator): a slipperier table")
