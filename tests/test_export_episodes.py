"""`toolstudio export-dataset` of executed trials and of an experience file, as LeRobot v3.

Real sources: an execution record written by `toolstudio execute` of a one-task result on the
pymunk rig, an experience file written by a small `toolstudio optimize --experience` run (the
shipped Tool-Net, the simulator behind its check). The exports are read back with pyarrow and
checked field by field against LeRobot v3's layout (`lerobot_layout.read_v3`).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from test_execute import push_result

from toolstudio.cli import main
from toolstudio.config import RigConfig
from toolstudio.optimize.experience_file import ExperienceFile

pytest.importorskip("pyarrow", reason="the export extra (pyarrow) is absent")
from lerobot_layout import read_v3  # after the skip: it needs pyarrow

ROOT = Path(__file__).resolve().parents[1]
TRIALS = 3


@pytest.fixture(scope="module")
def execution(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The execution.json `toolstudio execute` writes into a one-task result (a straight rod
    sweeping the object)."""
    result = push_result(tmp_path_factory.mktemp("exec") / "res", math.radians(30.0))
    argv = ["execute", str(result), "--trials", str(TRIALS), "--seed", "2", "--allow-failure"]
    assert main(argv) == 0
    return result / "execution.json"


@pytest.fixture(scope="module")
def experience(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The experience file of one small `optimize --experience` run (a few executed pushes)."""
    root = tmp_path_factory.mktemp("xp")
    path = root / "experience.npz"
    small = ["--batch", "2", "--iters", "1", "--verify", "1", "--rounds", "1"]
    layout = str(ROOT / "layouts" / "push-lateral.toml")
    argv = ["optimize", layout, *small, "--device", "cpu", "--quiet", "--no-record"]
    assert (
        main([*argv, "--experience", str(path), "--out", str(root / "r"), "--allow-failure"]) == 0
    )
    return path


def _export(source: Path, out: Path) -> int:
    return main(["export-dataset", str(source), "--format", "lerobot", "--out", str(out)])


def _png(data: bytes) -> np.ndarray:
    return (cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED) > 127).astype(
        np.uint8
    )


def test_executed_trials_export_as_state_only_episodes(execution: Path, tmp_path: Path) -> None:
    out = tmp_path / "trials"
    assert _export(execution, out) == 0
    record = json.loads(execution.read_text())
    (task,) = record["tasks"]
    ex = read_v3(out)
    assert ex.info["total_episodes"] == TRIALS and ex.info["total_frames"] == 2 * TRIALS
    assert ex.info["fps"] == 1.0 and ex.info["toolstudio"]["source"] == "execution"
    assert not any(f["dtype"] == "image" for f in ex.info["features"].values())
    assert ex.info["features"]["observation.state"]["shape"] == [4]
    assert ex.episodes["chamfer"] == pytest.approx([t["chamfer"] for t in task["details"]])
    assert ex.episodes["task"] == ["a"] * TRIALS and ex.episodes["trial"] == list(range(TRIALS))
    for e, trial in enumerate(task["details"]):
        rows = ex.episode(e)
        state, action = np.array(ex.data["observation.state"][rows]), ex.data["action"][rows]
        np.testing.assert_allclose(action, [task["theta_end"]] * 2, atol=1e-6)
        np.testing.assert_allclose(state[0, :2], task["theta_start"], atol=1e-6)
        assert not trial["infeasible"]  # the rod starts clear of the object
        np.testing.assert_allclose(state[1, :2], task["theta_end"], atol=1e-6)
        np.testing.assert_allclose(state[0, 2:], trial["start_xy"], atol=1e-6)
        np.testing.assert_allclose(state[1, 2:], trial["final_xy"], atol=1e-6)
        # the trial's start is the task's start, perturbed by at most the placement radius
        offset = np.subtract(trial["start_xy"], [-0.32 * math.sin(0.1745), 0.32 * math.cos(0.1745)])
        assert np.linalg.norm(offset) <= record["perturbation"]["position"] + 1e-3


def test_an_experience_file_exports_one_episode_per_executed_push(
    experience: Path, tmp_path: Path
) -> None:
    out = tmp_path / "xp"
    assert _export(experience, out) == 0
    ex = read_v3(out)
    header_rig = RigConfig.from_dict(ex.info["toolstudio"]["rig"])
    moves = ExperienceFile.open(experience, header_rig).moves
    assert len(moves) >= 2 and ex.info["total_episodes"] == len(moves)
    assert ex.info["total_frames"] == sum(len(m.record.thetas) for m in moves)
    assert ex.info["features"]["observation.images.task"]["shape"] == [64, 64, 1]
    assert ex.episodes["task"] == ["a"] * len(moves) and set(ex.episodes["run"]) == {0}
    for e, move in enumerate(moves):
        rows = ex.episode(e)
        thetas = np.array(move.record.thetas)
        state = np.array(ex.data["observation.state"][rows])
        np.testing.assert_allclose(state[:, :2], thetas, atol=1e-6)
        np.testing.assert_allclose(ex.data["action"][rows], [thetas[-1]] * len(thetas), atol=1e-6)
        frames = np.stack([_png(x["bytes"]) for x in ex.data["observation.images.task"][rows]])
        np.testing.assert_array_equal(frames, np.stack(move.record.images))
        tool = _png(ex.data["observation.images.tool"][rows.start]["bytes"])
        np.testing.assert_array_equal(tool, move.tool)


def test_a_training_set_export_keeps_the_v3_layout(tmp_path: Path) -> None:
    """The one writer: a `.tsd` export passes the same field-by-field layout check."""
    from toolstudio.data.collect import CollectConfig
    from toolstudio.data.session import collect_dataset

    tsd = tmp_path / "t.tsd"
    cfg = CollectConfig(C_changed=1, C_unchanged=1, C_seq=2, max_attempts=60)
    collect_dataset(tsd, tools=1, seed=3, cfg=cfg, workers=1, progress=False)
    assert _export(tsd, tmp_path / "ds") == 0
    ex = read_v3(tmp_path / "ds")
    assert ex.info["toolstudio"]["source"] == "dataset" and ex.info["total_tasks"] == 1


@pytest.mark.parametrize(
    ("content", "says"),
    [
        (b'{"schema_version": 2, "verdict": "success"}', "not an execution record"),
        (b'{"schema_version": 1, "tasks": []}', "schema 1"),
        (b'{"schema_version": 2, "tasks": [{"name": "a"}], "success_chamfer": 1}', "no "),
        (b'{"schema_version": 2, "tasks"', "not valid JSON"),
    ],
)
def test_a_json_that_is_no_execution_record_is_one_line(
    tmp_path: Path, content: bytes, says: str, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "execution.json"
    bad.write_bytes(content)
    assert _export(bad, tmp_path / "out") == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert says in line and "execution" in line
    assert not (tmp_path / "out").exists()


def test_a_truncated_experience_file_and_hdf5_of_trials_are_one_line(
    experience: Path, execution: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cut = tmp_path / "cut.npz"
    cut.write_bytes(experience.read_bytes()[: experience.stat().st_size // 2])
    assert _export(cut, tmp_path / "o1") == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert "cut.npz" in line and "cannot be read" in line
    argv = ["export-dataset", str(execution), "--format", "hdf5", "--out", str(tmp_path / "o2")]
    assert main(argv) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert "--format lerobot" in line
    assert not (tmp_path / "o1").exists() and not (tmp_path / "o2").exists()
