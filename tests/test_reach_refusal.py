"""A layout with a task out of reach is refused up front, by every face, with the nearest target.

Real components: the reach screen, the run service, the CLI's `main` (optimize, fabricate,
execute), the studio's controller (no browser) and the run's `.rrd` read back with Rerun. What
is asserted is behaviour, not speed: nothing is optimised, checked, confirmed or fine-tuned
(the optimiser is replaced by a counter that fails the test if it is ever called), and the
nearest target offered is itself one the screen accepts.
"""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import pytest

from toolstudio.cli import main
from toolstudio.config import DEFAULT_RIG
from toolstudio.layout import Layout, Task
from toolstudio.optimize.reach import check_task, nearest_target, screen_layout
from toolstudio.results import OUT_OF_REACH, OptimizeResult
from toolstudio.run import RunSettings, run_layout, service
from toolstudio.studio.controller import StudioController

ROOT = Path(__file__).resolve().parents[1]
FAR = ROOT / "layouts" / "reach-far.toml"
LATERAL = ROOT / "layouts" / "push-lateral.toml"


@pytest.fixture
def no_optimiser(monkeypatch) -> list[str]:
    """The run service's optimiser and fine-tuning, replaced by what records a call."""
    calls: list[str] = []

    def optimize(*args, **kwargs):
        calls.append("optimize")
        raise AssertionError("an out-of-reach layout was optimised")

    def open_experience(*args, **kwargs):
        calls.append("fine-tune")
        raise AssertionError("an out-of-reach layout opened its experience to fine-tune")

    monkeypatch.setattr(service, "optimize", optimize)
    monkeypatch.setattr(service.RunExperience, "open", open_experience)
    return calls


def test_the_nearest_target_is_reachable_and_nearer_than_the_start() -> None:
    far = Layout.load(FAR)
    task = far.tasks[0]
    near = nearest_target(far.rig, task)
    assert near is not None
    assert check_task(far.rig, Task("a", task.start, near)).reachable
    assert math.dist(near, task.target) < math.dist(task.start, task.target)
    # a reachable target is its own nearest; a start no tool can be at has none
    lateral = Layout.load(LATERAL).tasks[0]
    assert nearest_target(far.rig, lateral) == pytest.approx(lateral.target)
    nowhere = Task("z", (0.0, 0.02), (0.0, 0.03))
    assert not check_task(far.rig, nowhere).reachable
    assert nearest_target(far.rig, nowhere) is None


def test_a_rig_the_screen_does_not_model_is_undecided_and_not_refused() -> None:
    arm = replace(
        DEFAULT_RIG.arm,
        link_lengths=(0.1, 0.1, 0.05),
        theta_min=(-0.7, -0.7, -0.7),
        theta_max=(0.7, 0.7, 0.7),
    )
    rig = replace(DEFAULT_RIG, arm=arm)
    task = Layout.load(FAR).tasks[0]
    reach = check_task(rig, task)
    assert not reach.decided and reach.reachable
    assert not screen_layout(Layout("three", (task,), rig)).refused


def test_run_service_refuses_without_optimising_or_fine_tuning(tmp_path, no_optimiser) -> None:
    iterations: list[object] = []
    warnings: list[str] = []
    experience = tmp_path / "experience.tsx"
    outcome = run_layout(
        Layout.load(FAR),
        RunSettings(experience=str(experience)),
        tmp_path / "far",
        on_iteration=iterations.append,
        on_warning=warnings.append,
    )
    assert no_optimiser == [] and iterations == [] and not experience.exists()
    assert outcome.refused and outcome.verdict == OUT_OF_REACH and outcome.solution is None
    assert len(warnings) == 1 and "nearest reachable target: (" in warnings[0]
    result = OptimizeResult.load(tmp_path / "far")
    assert result.refused and result.tool_image is None and result.loss is None
    (task,) = result.tasks
    assert not task.reachable and "radial carry" in task.reach_reason
    assert task.nearest_target is not None and task.theta_start == []
    assert sorted(p.name for p in (tmp_path / "far").iterdir()) == ["README.md", "result.json"]


def test_one_task_out_of_reach_refuses_the_whole_layout(no_optimiser) -> None:
    far = Layout.load(FAR).tasks[0]
    ok = Layout.load(LATERAL).tasks[0]
    two = Layout("two", (replace(ok, name="ok"), far))
    outcome = run_layout(two, out=None)
    assert no_optimiser == [] and outcome.verdict == OUT_OF_REACH
    assert [t.reachable for t in outcome.result.tasks] == [True, False]
    assert outcome.result.tasks[0].nearest_target is None  # only the far task needs one
    assert "task 'a' is beyond any tool's reach" in outcome.result.sentence


def test_cli_exits_4_with_the_reason_and_nearest_target_and_later_steps_refuse(
    tmp_path, capsys
) -> None:
    from rerun.chunk import RrdReader

    out = tmp_path / "far"
    assert main(["optimize", str(FAR), "--out", str(out)]) == 4
    captured = capsys.readouterr()
    last = captured.out.strip().splitlines()[-1]
    assert last.startswith(f"verdict: {OUT_OF_REACH}: task 'a'")
    assert "radial carry" in last and "nearest reachable target: (" in last
    assert "cm short of yours" in captured.err  # the warning, as it is found
    assert "optimizing" not in captured.err  # nothing was started
    data = json.loads((out / "result.json").read_text())
    assert data["tool_image"] is None and data["tasks"][0]["nearest_target"]
    store = RrdReader(out / "recording.rrd").stream().collect()
    table = store.reader(index="log_time", contents="/events").to_arrow_table()
    texts = [row[0] for row in table.column("/events:TextLog:text").to_pylist()]
    assert any(t.startswith(f"verdict: {OUT_OF_REACH}") for t in texts), texts
    assert any(t.startswith("finish: refused") for t in texts), texts
    # fabricate and execute: one line, exit 2, nothing written
    for argv in (["fabricate", str(out), "--out", str(tmp_path / "fab")], ["execute", str(out)]):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "holds no tool" in err, err
    assert not (tmp_path / "fab").exists()


def test_studio_answers_out_of_reach_without_starting_the_optimizer(tmp_path, no_optimiser) -> None:
    c = StudioController(
        model=str(tmp_path / "never-loaded.pt"),  # loading it would fail the run
        layout=FAR,
        layouts_dir=tmp_path / "layouts",
        recordings_dir=tmp_path / "recordings",
        record=False,
    )
    try:
        run = c.optimize(timeout=60)
    finally:
        c.close()
    assert no_optimiser == [] and c._models == {}
    assert run.verdict == OUT_OF_REACH and run.tool is None and run.loss is None
    assert c.progress.best_losses == () and c.status == "idle"
    assert "nearest reachable target: (" in run.sentence
    level, text = c.messages[-1]
    assert level == "warning" and "refused" in text and "cm short of yours" in text
    assert OptimizeResult.load(run.directory).refused
