"""Experience that lasts: runs append their executions, later runs and trainings learn from them.

Real components: the shipped Tool-Net, the pymunk simulator behind the optimiser's check, the
CLI's `main`, the real collector and trainer. Small batches and one iteration keep runs short.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from toolstudio.cli import main
from toolstudio.data.dataset import Dataset
from toolstudio.layout import Layout
from toolstudio.optimize.experience_file import ExperienceFile, load
from toolstudio.optimize.toolstudio_variant import FINALIST_TRIALS, VERIFY_TRIALS
from toolstudio.results import OptimizeResult
from toolstudio.run import RunSettings, run_layout
from toolstudio.run.models import load_run_model
from toolstudio.training.data import JoinedSplit, as_batch, load_split

ROOT = Path(__file__).resolve().parents[1]
LATERAL = ROOT / "layouts" / "push-lateral.toml"
# One iteration of 2 candidates, the best checked and confirmed: VERIFY_TRIALS + FINALIST_TRIALS
# executions a round (and so few samples that a fine-tuning is a few steps).
SMALL = {"batch": 2, "iters": 1, "verify": 1, "rounds": 1, "device": "cpu"}


@pytest.fixture(scope="module")
def layout() -> Layout:
    return Layout.load(LATERAL)


@pytest.fixture(scope="module")
def two_runs(layout: Layout, tmp_path_factory):
    """Two runs sharing one experience file: (file, first outcome, second outcome, sizes)."""
    path = tmp_path_factory.mktemp("exp") / "experience.npz"
    first = run_layout(layout, RunSettings(seed=1, experience=path, **SMALL))
    after_first = len(ExperienceFile.open(path, layout.rig))
    second = run_layout(layout, RunSettings(seed=2, experience=path, **SMALL))
    return path, first, second, after_first


def test_a_run_appends_exactly_its_executions(layout: Layout, two_runs) -> None:
    path, first, second, after_first = two_runs
    executed = int(first.solution.stats["executions"])
    assert executed == VERIFY_TRIALS + FINALIST_TRIALS and after_first == executed
    assert first.solution.stats["experience"]["appended"] == executed
    file = ExperienceFile.open(path, layout.rig)
    assert len(file) == executed + int(second.solution.stats["executions"])
    assert {m.task for m in file.moves} == {"a"}
    assert [r["seed"] for r in file.runs] == [1, 2] and not file.runs[0]["cancelled"]


def test_a_later_run_starts_from_the_model_fine_tuned_on_the_file(layout: Layout, two_runs) -> None:
    path, first, second, _ = two_runs
    assert first.solution.stats["experience"]["fine_tune_steps"] == 0  # nothing earlier
    stats = second.solution.stats["experience"]
    assert stats["earlier_moves"] == VERIFY_TRIALS + FINALIST_TRIALS
    assert stats["fine_tune_steps"] > 0
    tuned = second.solution.model
    assert tuned is not None
    shipped = load_run_model(None, layout.rig, "cpu", "toolstudio")
    arrays = load(path, layout.rig).arrays()
    rows = np.arange(stats["earlier_samples"])  # the first run's moves (other sub-moves)

    def loss(model) -> float:
        with torch.no_grad():
            s, t, u, y = as_batch(arrays, rows, None, torch.device("cpu"))
            return float(torch.nn.functional.mse_loss(model(s, t, u), y))

    assert loss(tuned) < loss(shipped)


def test_with_a_new_file_the_answer_is_the_one_without_it(layout: Layout, tmp_path) -> None:
    plain = run_layout(layout, RunSettings(seed=1, **SMALL))
    kept = run_layout(layout, RunSettings(seed=1, experience=tmp_path / "e.npz", **SMALL))
    np.testing.assert_array_equal(plain.solution.tool, kept.solution.tool)
    np.testing.assert_array_equal(plain.solution.u, kept.solution.u)
    assert "experience" not in plain.solution.stats and RunSettings().experience is None


def test_a_cancelled_run_still_appends_what_it_executed(layout: Layout, tmp_path) -> None:
    path = tmp_path / "e.npz"
    seen: list[int] = []
    settings = RunSettings(seed=1, experience=path, **(SMALL | {"rounds": 3}))
    outcome = run_layout(
        layout,
        settings,
        on_execution=lambda image, move: seen.append(1),
        should_stop=lambda: bool(seen),
    )
    assert outcome.cancelled and len(seen) > 0
    file = ExperienceFile.open(path, layout.rig)
    assert len(file) == len(seen) == outcome.solution.stats["executions"]
    assert file.runs[0]["cancelled"]


def test_the_cli_flag_appends_and_reports_it(tmp_path: Path) -> None:
    path = tmp_path / "experience.npz"
    quick = ["--batch", "2", "--iters", "1", "--verify", "2", "--rounds", "1", "--device", "cpu"]
    argv = ["optimize", str(LATERAL), *quick, "--experience", str(path)]
    assert main([*argv, "--out", str(tmp_path / "run"), "--allow-failure"]) == 0
    stats = OptimizeResult.load(tmp_path / "run").extra["stats"]
    executed = 2 * (VERIFY_TRIALS + FINALIST_TRIALS)  # verify 2, both confirmed
    assert stats["experience"]["appended"] == stats["executions"] == executed
    assert len(ExperienceFile.open(path, Layout.load(LATERAL).rig)) == executed


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("data") / "tiny.tsd"
    args = ["collect", "--out", str(path), "--tools", "6", "--workers", "1", "--seed", "3"]
    args += ["--c-changed", "2", "--c-unchanged", "1", "--c-seq", "1", "--no-progress"]
    assert main(args) == 0
    return path


def test_train_folds_the_experience_into_the_training_split(
    tiny_dataset: Path, two_runs, tmp_path: Path
) -> None:
    path = two_runs[0]
    base = ["train", "--data", str(tiny_dataset), "--epochs", "1", "--batch", "16", "--quiet"]
    base += ["--val-fraction", "0.3", "--device", "cpu"]
    assert main([*base, "--out", str(tmp_path / "plain.pt")]) == 0
    assert main([*base, "--out", str(tmp_path / "exp.pt"), "--experience", str(path)]) == 0
    plain = json.loads((tmp_path / "plain.json").read_text())
    meta = json.loads((tmp_path / "exp.json").read_text())
    samples = len(load(path, Layout.load(LATERAL).rig, seed=0).arrays())
    assert meta["experience"]["samples"] == meta["split"]["experience_samples"] == samples
    assert meta["experience"]["moves"] == len(ExperienceFile.open(path, Layout.load(LATERAL).rig))
    assert meta["split"]["train_samples"] == plain["split"]["train_samples"] + samples
    assert meta["split"]["val_samples"] == plain["split"]["val_samples"]  # validation untouched
    assert plain["experience"] is None


def test_a_joined_split_gives_every_row_its_own_sample(tiny_dataset: Path, two_runs) -> None:
    """Mixed batches come back in the order asked for, tools keyed after the dataset's."""
    with Dataset.open(tiny_dataset) as ds:
        first = load_split(ds, np.arange(10), 0.2)
    extra = load(two_runs[0], Layout.load(LATERAL).rig).arrays()
    joined = JoinedSplit(first, extra)
    assert len(joined) == 10 + len(extra) and len(joined.tools) == len(first.tools) + len(
        extra.tools
    )
    rows = np.array([12, 0, 11, 3, 10, 9])
    got = joined.batch(rows, None, torch.device("cpu"))
    s0, y0 = joined.take(rows)
    for k, r in enumerate(rows):
        part, i = (first, r) if r < 10 else (extra, r - 10)
        want = part.batch(np.array([i]), None, torch.device("cpu"))
        for a, b in zip(got, want, strict=True):
            torch.testing.assert_close(a[k : k + 1], b)
        np.testing.assert_array_equal(s0[k], part.take(np.array([i]))[0][0])
        np.testing.assert_array_equal(y0[k], part.take(np.array([i]))[1][0])


def test_a_script_step_sets_the_experience_file_for_the_studios_runs(tmp_path: Path) -> None:
    path = tmp_path / "experience.npz"
    script = tmp_path / "run.toml"
    script.write_text(
        f'[studio]\nlayout = "{LATERAL}"\n\n[[step]]\naction = "settings"\nbatch = 2\n'
        f'iterations = 1\nrounds = 1\nexperience = "{path}"\n\n[[step]]\naction = "optimize"\n'
    )
    summary = tmp_path / "summary.json"
    args = ["script", str(script), "--no-record", "--summary", str(summary), "--allow-failure"]
    assert main([*args, "--output-dir", str(tmp_path), "--recordings", str(tmp_path / "r")]) == 0
    step = json.loads(summary.read_text())["steps"][1]
    stats = OptimizeResult.load(Path(step["directory"])).extra["stats"]
    assert stats["executions"] > 0
    assert len(ExperienceFile.open(path, Layout.load(LATERAL).rig)) == stats["executions"]
