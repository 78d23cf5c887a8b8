"""The studio controller with no browser: the actions a panel, a script and a notebook share.

Runs the real optimiser, fabrication, pymunk rig and Rerun recorder with small batches. Where
the shipped Tool-Net exists it is used (and the loss must fall); otherwise a random network with
calibrated BatchNorm statistics stands in for the tests that do not judge the model.
"""

from __future__ import annotations

import io
import json
import re
import threading
import zipfile
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from toolstudio.checkpoint import save_checkpoint, shipped_model_path
from toolstudio.cli import UserError, main
from toolstudio.config import DEFAULT_RIG, RigConfig
from toolstudio.geometry import task_frame
from toolstudio.imaging import centroid_px
from toolstudio.layout import Layout
from toolstudio.model import ToolNet
from toolstudio.studio.controller import StudioController
from toolstudio.studio.inputs import default_trajectory
from toolstudio.studio.state import StudioError
from toolstudio.wire import rasterize

ROOT = Path(__file__).resolve().parents[1]
LAYOUTS = ROOT / "layouts"
SHIPPED = shipped_model_path().exists()
FABRICATION = {
    "wire.json",
    "bend_table.csv",
    "template.svg",
    "guide.stl",
    "guide.3mf",
    "preview.png",
}


@pytest.fixture(scope="module")
def model(untrained_toolnet) -> ToolNet:
    if SHIPPED:
        from toolstudio.checkpoint import load_model

        return load_model(None, rig=DEFAULT_RIG)[0]
    return untrained_toolnet(0)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory, model) -> Path:
    path = tmp_path_factory.mktemp("model") / "studio-test.pt"
    return save_checkpoint(path, model, DEFAULT_RIG, {"note": "studio tests"})


@pytest.fixture
def studio(tmp_path, model):
    c = StudioController(
        model=model, layouts_dir=tmp_path / "layouts", recordings_dir=tmp_path / "recordings"
    )
    c.set_settings(variant="paper", batch=4, iterations=3)
    yield c
    c.close()


# --- the full script: layout → optimise → execute → export -------------------------------------
SCRIPT = """
[studio]
layout = "{layout}"

[[step]]
action = "settings"
variant = "paper"
batch = 6
iterations = 8
trials = 2

[[step]]
action = "snapshot"
path = "{out}/before.png"

[[step]]
action = "optimize"

[[step]]
action = "execute"

[[step]]
action = "export"
path = "{out}/guide.zip"
"""


@pytest.fixture(scope="module")
def scripted(tmp_path_factory, checkpoint) -> dict:
    out = tmp_path_factory.mktemp("script")
    script = out / "run.toml"
    script.write_text(SCRIPT.format(layout=LAYOUTS / "push-lateral.toml", out=out))
    args = [
        "script",
        str(script),
        "--recordings",
        str(out / "recordings"),
        "--summary",
        str(out / "summary.json"),
        "--allow-failure",  # a short paper run: the flow is tested here, not its verdict
        "--output-dir",
        str(out),
    ]
    if not SHIPPED:
        args += ["--model", str(checkpoint)]
    assert main(args) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["schema_version"] == 1
    return {"out": out, "steps": summary["steps"]}


def test_script_writes_every_output_of_the_studio(scripted) -> None:
    out, steps = scripted["out"], scripted["steps"]
    assert [s["action"] for s in steps] == ["settings", "snapshot", "optimize", "execute", "export"]
    opt = steps[2]
    run_dir = Path(opt["directory"])
    assert (run_dir / "result.json").is_file() and (run_dir / "tool.png").is_file()
    assert {p.name for p in (run_dir / "fabrication").iterdir()} >= FABRICATION
    assert opt["iterations_run"] == 8 and not opt["cancelled"]
    assert Path(opt["recording"]).is_file() and Path(opt["recording"]).parent == out / "recordings"
    # execute: the nominal run and the perturbed trials, kept in the run directory too
    executed = steps[3]["tasks"]["a"]
    assert len(executed["trials"]["trials"]) == 2 and np.isfinite(executed["final_chamfer"])
    execution = json.loads((run_dir / "execution.json").read_text())
    assert execution["schema_version"] == 2  # the one record `toolstudio execute` writes too
    (task,) = execution["tasks"]
    assert task["name"] == "a" and len(task["final_chamfer"]["trials"]) == 2
    assert task["nominal"]["final_chamfer"] == pytest.approx(executed["final_chamfer"])
    assert re.fullmatch(r"\d of 2 fresh trials \(\d+ %, \d+–\d+ %\)", task["success_text"])
    names = set(zipfile.ZipFile(out / "guide.zip").namelist())
    assert FABRICATION | {"result.json"} <= names
    assert (out / "before.png").is_file() and (out / "before-task.png").is_file()


@pytest.mark.skipif(
    not SHIPPED, reason="judging the loss needs the shipped Tool-Net (toolstudio/models)"
)
def test_script_lowers_the_loss_with_the_shipped_model(scripted) -> None:
    opt = scripted["steps"][2]
    assert opt["loss"] < opt["first_loss"]


def test_script_refuses_bad_files_before_running_anything(tmp_path, capsys) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('[[step]]\naction = "optimse"\n')  # a typo of both spellings
    assert main(["script", str(bad)]) == 2
    assert "unknown; actions: load_layout" in capsys.readouterr().err
    bad.write_text('[[step]]\naction = "set_start"\ntask = "a"\n')
    assert main(["script", str(bad)]) == 2
    assert "missing xy" in capsys.readouterr().err
    bad.write_text('[[step]]\naction = "export"\npath = "x.zip"\ncolour = 1\n')
    assert main(["script", str(bad)]) == 2
    assert "unknown key(s) colour" in capsys.readouterr().err
    assert not (tmp_path / "x.zip").exists()


# --- cancel and recordings ------------------------------------------------------------------
def test_cancel_stops_within_one_iteration_and_keeps_the_run(studio) -> None:
    studio.set_settings(iterations=500)
    seen = threading.Event()
    studio.subscribe(
        lambda topic: topic == "progress" and studio.progress.iteration >= 1 and seen.set()
    )
    job = studio.start_optimize()
    assert seen.wait(60)
    assert studio.cancel()
    asked_at = studio.progress.iteration  # read after asking: the run may be one further
    run = job.result(60)
    assert run.cancelled
    assert studio.progress.iteration <= asked_at + 1 < 500
    assert (run.directory / "result.json").is_file()  # nothing lost: the best so far is saved
    assert any("cancelled" in w for w in run.result.warnings)
    assert not studio.cancel()  # nothing left to cancel


def test_two_runs_write_two_recordings(studio, tmp_path) -> None:
    from rerun.chunk import RrdReader

    a, b = studio.optimize(), studio.optimize()
    assert a.recording != b.recording and a.directory != b.directory
    recordings = sorted((tmp_path / "recordings").glob("*.rrd"))
    assert recordings == sorted([a.recording, b.recording])
    store = RrdReader(b.recording).stream().collect()
    table = store.reader(index="iteration", contents="/optim/best/tool").to_arrow_table()
    assert table.column("iteration").to_pylist() == [0, 1, 2, 3]


# --- layout editing -------------------------------------------------------------------------
def test_poses_are_clamped_and_a_start_on_the_arm_is_refused(studio) -> None:
    (_x0, x1), (y0, _y1) = studio.workspace_limits()
    assert studio.set_target((9.0, -9.0)) == (
        pytest.approx(x1, abs=1e-4),
        pytest.approx(y0, abs=1e-4),
    )
    before = studio.selected_task.start
    with pytest.raises(StudioError, match=r"overlaps the arm at rest .*drag it away"):
        studio.set_start((0.0, 0.10))
    assert studio.selected_task.start == before
    assert studio.object_position() == pytest.approx(before)  # the object stays where it was


def test_an_out_of_reach_target_is_flagged_before_optimizing(studio) -> None:
    studio.set_target((0.0, 0.03))
    assert "a" in studio.unreachable_tasks()
    level, text = studio.messages[-1]
    assert level == "warning" and "out of reach" in text
    studio.set_target((-0.05, 0.40))
    assert studio.unreachable_tasks() == {}


def test_layouts_save_load_and_multi_task(studio, tmp_path) -> None:
    studio.add_task("far", start=(0.12, 0.42), target=(0.0, 0.45))
    assert [t.name for t in studio.layout.tasks] == ["a", "far"]
    assert studio.selected_task.name == "far"
    with pytest.raises(StudioError, match="exists already"):
        studio.add_task("far")
    path = studio.save_layout("two-pushes")
    assert path == tmp_path / "layouts" / "two-pushes.toml"
    assert studio.layout_names() == ["two-pushes"]
    studio.remove_task("a")
    with pytest.raises(StudioError, match="at least one task"):
        studio.remove_task("far")
    loaded = studio.load_layout("two-pushes")
    assert [(t.name, t.start, t.target) for t in loaded.tasks] == [
        ("a", (0.1, 0.38), (-0.04, 0.4)),
        ("far", (0.12, 0.42), (0.0, 0.45)),
    ]
    with pytest.raises(StudioError, match="does not exist"):
        studio.load_layout("nope")
    other = Layout.from_dict(
        {"task": [{"start": [0.1, 0.38], "target": [0.0, 0.4]}]},
        RigConfig.from_dict({"arm": {"link_lengths": [0.16, 0.10]}}),
    )
    with pytest.raises(StudioError, match="another rig"):
        studio.load_layout(other)


def test_settings_are_checked_by_name(studio) -> None:
    with pytest.raises(StudioError, match="choose one of tool, trajectory, both"):
        studio.set_settings(mode="shape")
    with pytest.raises(StudioError, match="unknown setting"):
        studio.set_settings(learning_rate=1)
    with pytest.raises(StudioError, match="batch must be"):
        studio.set_settings(batch=0)
    assert studio.settings.batch == 4  # a refused change changes nothing
    with pytest.raises(StudioError, match="rounds must be"):
        studio.set_settings(rounds=0)
    before = studio.settings.rounds
    studio.set_settings(rounds=2)
    assert studio.settings.rounds == 2
    studio.set_settings(rounds=before)


def test_the_camera_and_task_image_show_the_object_at_start(studio) -> None:
    frame = studio.camera_frame()
    assert frame.shape == (DEFAULT_RIG.camera.height, DEFAULT_RIG.camera.width, 3)
    s = studio.task_image()
    xy = task_frame(DEFAULT_RIG).to_metres(np.array(centroid_px(s)))
    assert xy == pytest.approx(studio.selected_task.start, abs=0.01)


# --- modes, busy refusal, observers -----------------------------------------------------------
def test_trajectory_mode_keeps_the_mounted_tool_and_tool_mode_the_trajectory(studio) -> None:
    wire = studio.random_tool(3)
    studio.set_settings(mode="trajectory", fixed_tool="current")
    first = studio.optimize()
    assert np.array_equal(first.tool, rasterize(wire, DEFAULT_RIG))
    studio.set_settings(mode="tool")
    second = studio.optimize()  # same task name: the last run's trajectory is kept fixed
    a, b = first.result.tasks[0], second.result.tasks[0]
    assert b.theta_start + b.theta_end == pytest.approx(a.theta_start + a.theta_end)
    # with no earlier run, joint 1 sweeps its whole range towards the target (here CCW)
    u = default_trajectory(DEFAULT_RIG, studio.selected_task)
    assert u.tolist() == pytest.approx([-np.pi / 4, 0.0, np.pi / 4, 0.0])


def test_busy_actions_are_refused_and_observers_see_the_run(studio) -> None:
    topics: list[str] = []
    studio.subscribe(topics.append)
    studio.subscribe(lambda _t: 1 / 0)  # a broken view never breaks an action
    studio.set_settings(iterations=60)
    job = studio.start_optimize()
    with pytest.raises(StudioError, match="while optimizing"):
        studio.start_optimize()
    with pytest.raises(StudioError, match="while optimizing"):
        studio.start_execute()
    run = job.result(60)
    assert {"run", "progress", "settings", "message"} <= set(topics)
    assert topics.count("progress") >= 61 - 1
    assert run.result.loss == pytest.approx(min(studio.progress.best_losses))
    data = studio.export()
    assert set(zipfile.ZipFile(io.BytesIO(data)).namelist()) >= FABRICATION


# --- files a browser can name, and the rig worker -----------------------------------------------
def test_layouts_are_written_by_a_toml_writer_hostile_strings_included(studio, tmp_path) -> None:
    import tomllib

    hostile = 'a "quoted"\n[[task]]\nname = "injected"\nstart = [0.1, 0.4]'
    studio.new_layout('say "hi"', [{"name": 'q"t', "start": [0.1, 0.38], "target": [0.0, 0.4]}])
    with studio._lock:  # the description has no widget; a file or a notebook may carry one
        studio.editor.layout = replace(studio.layout, description=hostile)
    path = studio.save_layout()
    data = tomllib.loads(path.read_text())
    assert data["description"] == hostile and len(data["task"]) == 1
    loaded = studio.load_layout(path)
    assert loaded.name == 'say "hi"' and loaded.description == hostile
    assert [t.name for t in loaded.tasks] == ['q"t']


def test_a_shipped_layout_is_never_saved_over(studio, tmp_path) -> None:
    shipped = tmp_path / "layouts" / "push-lateral.toml"
    shipped.parent.mkdir(parents=True)
    shipped.write_bytes((LAYOUTS / "push-lateral.toml").read_bytes())
    studio.open_layout("push-lateral")
    studio.set_target((0.0, 0.45))
    path = studio.save_layout("push lateral")
    assert path.name == "push-lateral-2.toml"
    assert shipped.read_bytes() == (LAYOUTS / "push-lateral.toml").read_bytes()
    assert "push-lateral.toml exists and is not replaced" in studio.messages[-1][1]
    assert studio.save_layout("push lateral") == path  # its own file it may save again


def test_paths_from_a_browser_stay_in_the_studio_folders(studio, tmp_path) -> None:
    secret = tmp_path / "secret.toml"
    secret.write_text('name = "s"\n[[task]]\nstart = [0.1, 0.38]\ntarget = [0.0, 0.4]\n')
    (tmp_path / "layouts").mkdir()
    (tmp_path / "layouts" / "link.toml").symlink_to(secret)
    refusals = []
    for name in ("../secret", "../no-such-file", "link", "/etc/passwd"):
        with pytest.raises(StudioError, match="outside") as info:
            studio.open_layout(name)
        refusals.append(str(info.value).replace(name, "NAME"))
    assert len(set(refusals[:2])) == 1  # an existing file and a missing one read the same
    assert studio.layout.name == "studio"  # nothing was loaded
    studio.set_settings(mode="trajectory", fixed_tool="file", tool_file=str(secret))
    with pytest.raises(StudioError, match=r"tool file .* is outside"):
        studio.start_optimize()
    assert studio.status == "idle"


def test_a_rig_waiting_for_a_person_never_blocks_the_caller(studio) -> None:
    """The real rig asks a person to mount a tool and waits; the panel must not wait with it."""
    person = threading.Event()
    attach = studio.rig.attach_tool
    studio.rig.attach_tool = lambda wire: (person.wait(30), attach(wire))  # type: ignore[method-assign]
    try:
        studio.random_tool(5)  # queued: returns while the "person" has not mounted it
        assert studio.set_start((0.13, 0.36)) == (0.13, 0.36)
        assert not person.is_set() and studio.selected_task.start == (0.13, 0.36)
    finally:
        person.set()
    studio.settle(30)
    assert studio.object_position() == pytest.approx((0.13, 0.36), abs=1e-6)


def test_a_script_may_keep_the_british_spelling_of_the_step(tmp_path: Path) -> None:
    from toolstudio.commands.script import load_script

    path = tmp_path / "s.toml"
    path.write_text('[[step]]\naction = "optimise"\niterations = 2\n')
    with pytest.raises(UserError, match="iterations"):  # checked as the optimize step is
        load_script(path)
    path.write_text('[[step]]\naction = "optimise"\ncancel_after = 1\n')
    _, steps = load_script(path)
    assert [s["action"] for s in steps] == ["optimize"]


def test_an_edit_greys_the_answer_until_it_is_undone(studio) -> None:
    """The headline's verdict is for what was optimised: any edit since makes it stale."""
    studio.optimize()
    assert studio.stale_answer() is None
    task = studio.selected_task
    studio.set_target((task.target[0] + 0.03, task.target[1]))
    assert studio.stale_answer() == "answer for an earlier layout — press Optimize"
    studio.set_target(task.target)  # back where it was optimised: the answer holds again
    assert studio.stale_answer() is None
    studio.add_task()
    assert "earlier layout" in (studio.stale_answer() or "")
    studio.remove_task()
    studio.set_settings(seed=7)
    assert studio.stale_answer() == "answer for earlier settings — press Optimize"
    studio.set_settings(seed=0, trials=3)  # Execute's trials do not change the answer
    assert studio.stale_answer() is None


def test_a_clamped_pose_and_a_start_on_the_wire_are_said(studio) -> None:
    (_x0, x1), _ = studio.workspace_limits()
    assert studio.set_start((0.9, 0.38))[0] == pytest.approx(x1, abs=1e-4)
    level, text = studio.messages[-1]
    assert level == "warning" and "START x 0.9 is outside" in text and "set to 0.23" in text
    # The straight wire stands up from the resting arm's tip: a START on it is flagged.
    studio.set_start((0.0, 0.38))
    assert "overlaps the wire mounted" in studio.start_on_wire()["a"]
    assert "overlaps the wire mounted" in studio.messages[-1][1]
    studio.set_start((0.10, 0.38))
    assert studio.start_on_wire() == {}


def _iteration(i: int, rnd: int, best: float, tools: np.ndarray):
    from toolstudio.optimize.state import Best, IterationState

    b = len(tools)
    pred = np.zeros((b, 1, 64, 64), np.float32)
    return IterationState(
        i, 5, tools, np.zeros((b, 1, 4)), np.linspace(best, best + 1, b), pred,
        Best(best, i, 0, tools[0], np.zeros((1, 4)), pred[0]), ("a",), rnd,
    )  # fmt: skip


def test_progress_shows_rounds_as_rounds_and_distinct_candidates(studio) -> None:
    """Each round has a new model: its curve starts afresh, the last best of the round before
    is kept apart; copies of one wire are shown once, and a near copy (the wire one pixel
    over: no overlap, so an IoU rule showed it second) only fills up after the other wire
    (`optimize.shown`, the rule the recording follows too)."""
    wire = np.zeros((64, 64), np.uint8)
    wire[10:50, 30] = 1
    moved = np.roll(wire, 1, axis=1)
    other = np.zeros((64, 64), np.uint8)
    other[30, 5:60] = 1
    tools = np.stack([wire] * 4 + [moved] + [other] * 3)  # best first
    studio._progress = replace(studio.progress, iterations=5, rounds=2)
    for i, (rnd, best) in enumerate([(0, 0.4), (0, 0.3), (0, 0.2), (1, 0.9), (1, 0.5)]):
        studio._on_iteration(_iteration(i, rnd, best, tools))
    p = studio.progress
    assert p.round_curves()[0] == (0.9, 0.5) and p.round_bests == (0.2,)
    assert p.best_label == "best L in round 2" and p.counter.startswith("round 2 of 2")
    np.testing.assert_array_equal(p.candidates, [wire, other, moved])


def test_the_studio_terminal_tells_of_every_run_success_or_not() -> None:
    """`toolstudio studio` logs each line of the studio's log to its terminal, the info lines
    (a success) as well as the warnings; before, only warnings reached it."""
    import io
    import logging

    from toolstudio.commands.studio import terminal_log

    stream = io.StringIO()
    handler = terminal_log(stream)
    try:
        c = StudioController.__new__(StudioController)  # only the log: no rig, no model
        c._lock, c._messages, c._subscribers = threading.RLock(), [], []
        c._notify = lambda topic: None
        c.say("optimization success: 10 of 10 confirmation trials")
        c.say("optimization failed_check: 0 of 10 confirmation trials", "warning")
    finally:
        logging.getLogger("toolstudio.studio").removeHandler(handler)
    assert stream.getvalue().splitlines() == [
        "toolstudio studio: optimization success: 10 of 10 confirmation trials",
        "toolstudio studio: warning: optimization failed_check: 0 of 10 confirmation trials",
    ]
