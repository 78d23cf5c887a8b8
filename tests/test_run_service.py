"""The one run service: every face gives the same answer, results are atomic, verdicts are honest.

Real components throughout: the shipped Tool-Net, the pymunk simulator behind the optimiser's
check, the CLI's `main`, the studio's controller (no browser), `toolstudio script`, a real
subprocess interrupted with SIGINT, and its `.rrd` read back with Rerun's reader. Small batches
and few iterations keep each run to seconds.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from toolstudio.cli import main
from toolstudio.results import (
    CANCELLED,
    FAILED_CHECK,
    OUT_OF_REACH,
    SUCCESS,
    OptimizeResult,
    write_directory,
)
from toolstudio.run import RunSettings
from toolstudio.studio.controller import StudioController

ROOT = Path(__file__).resolve().parents[1]
LATERAL = ROOT / "layouts" / "push-lateral.toml"
FAR = ROOT / "layouts" / "reach-far.toml"
# The same small run everywhere: the CLI's flags, the panel's settings and the script's step.
SMALL = {"batch": 4, "iters": 3, "seed": 1, "rounds": 1}
CLI_SMALL = ["--batch", "4", "--iters", "3", "--seed", "1", "--rounds", "1"]


def cli(*args: str) -> int:
    return main([str(a) for a in args])


def optimize_cli(layout: Path, out: Path, *extra: str) -> int:
    return cli("optimize", layout, *CLI_SMALL, "--device", "cpu", "--out", out, *extra)


def answer(directory: Path) -> dict:
    """What must agree between faces: the tool's pixels, the trajectories, the losses."""
    result = OptimizeResult.load(directory)
    return {
        "tool": result.tool(directory).tolist(),
        "u": [t.theta_start + t.theta_end for t in result.tasks],
        "loss": result.loss,
        "verdict": result.verdict,
        "model": result.model,
        "batch": result.batch,
    }


def snapshot(directory: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(directory)): p.read_bytes()
        for p in sorted(directory.rglob("*"))
        if p.is_file()
    }


# --- one answer from every face -------------------------------------------------------------
# Each variant: the paper variant is where the faces once drifted (the studio used the default
# model for it); this short paper run fails its check, so the exit codes are compared too.
@pytest.mark.parametrize(
    ("variant", "model", "code"),
    [
        ("toolstudio", "shipped (toolnet-default.pt)", 0),
        ("paper", "shipped (toolnet-paper.pt)", 3),  # failed_check
    ],
)
def test_cli_studio_and_script_give_the_same_answer(
    tmp_path, variant: str, model: str, code: int
) -> None:
    assert optimize_cli(LATERAL, tmp_path / "cli", "--variant", variant) == code
    from_cli = answer(tmp_path / "cli")
    assert from_cli["model"] == model and from_cli["batch"] == 4

    with StudioController(
        layout=LATERAL, recordings_dir=tmp_path / "studio", record=False
    ) as studio:
        studio.set_settings(
            variant=variant,
            batch=SMALL["batch"],
            iterations=SMALL["iters"],
            seed=SMALL["seed"],
            rounds=1,
        )
        run = studio.optimize()
    assert answer(run.directory) == from_cli
    assert (run.directory / "fabrication" / "wire.json").is_file()

    script = tmp_path / "run.toml"
    script.write_text(
        f'[studio]\nlayout = "{LATERAL}"\n\n[[step]]\naction = "settings"\n'
        f'variant = "{variant}"\nbatch = 4\niterations = 3\nseed = 1\nrounds = 1\n\n'
        '[[step]]\naction = "optimize"\n'
    )
    summary = tmp_path / "summary.json"
    args = ["script", script, "--no-record", "--summary", summary, "--output-dir", tmp_path]
    assert cli(*args, "--recordings", tmp_path / "script") == code
    step = json.loads(summary.read_text())["steps"][1]
    assert step["verdict"] == from_cli["verdict"]
    assert answer(Path(step["directory"])) == from_cli


def test_defaults_are_the_same_for_every_face() -> None:
    from toolstudio.studio.state import Settings

    assert RunSettings().batch_size == Settings().batch == 24
    assert RunSettings(variant="paper").batch_size == Settings().updated(variant="paper").batch
    assert Settings().updated(batch=7).updated(variant="paper").batch == 7  # a choice is kept


def test_the_studio_loads_each_variants_own_model(tmp_path) -> None:
    with StudioController(recordings_dir=tmp_path, record=False) as studio:
        studio.load_model("paper")
        studio.load_model("toolstudio")
        assert studio._model_names == {
            "paper": "shipped (toolnet-paper.pt)",
            "toolstudio": "shipped (toolnet-default.pt)",
        }


# --- atomic results ---------------------------------------------------------------------------
def test_a_failure_part_way_leaves_the_old_result_and_no_mixed_directory(tmp_path) -> None:
    out = tmp_path / "out"
    assert optimize_cli(LATERAL, out) == 0
    before = snapshot(out)

    def half_then_fail(tmp: Path) -> None:
        (tmp / "wire.json").write_text("{}")
        cv2.imwrite(str(tmp / "tool.png"), np.zeros((64, 64), np.uint8))
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        write_directory(out, half_then_fail, force=True)
    assert snapshot(out) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]  # no temporary sibling left


def test_a_failed_image_write_is_an_error_and_changes_nothing(tmp_path, monkeypatch) -> None:
    out = tmp_path / "out"
    assert optimize_cli(LATERAL, out) == 0
    before = snapshot(out)
    # cv2 reports a failed encoding as False, not an exception (a full disk: test_full_disk.py)
    monkeypatch.setattr(cv2, "imencode", lambda *a, **k: (False, None))
    assert optimize_cli(LATERAL, out, "--force", "--seed", "2") == 2
    assert snapshot(out) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_an_existing_result_needs_force(tmp_path, capsys) -> None:
    out = tmp_path / "out"
    assert optimize_cli(LATERAL, out) == 0
    before = snapshot(out)
    capsys.readouterr()
    assert optimize_cli(LATERAL, out, "--seed", "2") == 2
    err = capsys.readouterr().err
    assert "already holds a result" in err and "--force" in err
    assert snapshot(out) == before
    # the replacement is what is tested, not whether this tiny run's answer passes its check
    assert optimize_cli(LATERAL, out, "--seed", "2", "--force", "--allow-failure") == 0
    assert json.loads((out / "result.json").read_text())["seed"] == 2


def test_outputs_are_checked_before_any_work(tmp_path, capsys) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert optimize_cli(LATERAL, blocker, "--model", tmp_path / "no-such.pt") == 2
    err = capsys.readouterr().err
    assert "is a file" in err and "no-such" not in err  # refused before the model is loaded
    assert blocker.read_text() == "x"
    folder = tmp_path / "folder"  # someone's files, no result: never replaced, even with --force
    folder.mkdir()
    (folder / "notes.txt").write_text("mine")
    assert optimize_cli(LATERAL, folder, "--force") == 2
    assert "holds other files" in capsys.readouterr().err
    assert [p.name for p in folder.iterdir()] == ["notes.txt"]


@pytest.mark.parametrize("damage", ["no result.json", "missing key", "extra key", "no tool.png"])
def test_fabricate_and_execute_refuse_an_incomplete_result(tmp_path, capsys, damage) -> None:
    out = tmp_path / "out"
    assert optimize_cli(LATERAL, out) == 0
    data = json.loads((out / "result.json").read_text())
    if damage == "no result.json":
        (out / "result.json").unlink()
    elif damage == "missing key":
        del data["tasks"][0]["theta_end"]
    elif damage == "extra key":
        data["surprise"] = 1
    else:
        (out / "tool.png").unlink()
    if (out / "result.json").exists():
        (out / "result.json").write_text(json.dumps(data))
    capsys.readouterr()
    assert cli("fabricate", out, "--out", tmp_path / "wire") == 2
    assert cli("execute", out, "--trials", "1") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and all(line.startswith("toolstudio") for line in err), err
    assert not (tmp_path / "wire").exists()


# --- the verdict ------------------------------------------------------------------------------
def test_success_is_the_last_line_and_exit_0(tmp_path, capsys) -> None:
    assert optimize_cli(LATERAL, tmp_path / "ok") == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert last.startswith(f"verdict: {SUCCESS}")
    data = json.loads((tmp_path / "ok" / "result.json").read_text())
    assert data["verdict"] == SUCCESS and data["schema_version"] == 2
    assert set(data["versions"]) == {"toolstudio", "torch", "viser", "rerun"}
    assert all(data["versions"].values())


def test_out_of_reach_exits_4_unless_allowed(tmp_path, capsys) -> None:
    assert optimize_cli(FAR, tmp_path / "far", "--verify", "1") == 4
    assert capsys.readouterr().out.strip().splitlines()[-1].startswith(f"verdict: {OUT_OF_REACH}")
    assert OptimizeResult.load(tmp_path / "far").verdict == OUT_OF_REACH
    assert optimize_cli(FAR, tmp_path / "far2", "--verify", "1", "--allow-failure") == 0


def test_a_failed_simulator_check_exits_3(tmp_path, capsys) -> None:
    """A reachable hook pull that one random wire, never optimised, does not do (≈ 590 px)."""
    hook = ROOT / "layouts" / "pull-hook.toml"
    args = ["optimize", hook, "--batch", "1", "--iters", "0", "--verify", "1", "--rounds", "1"]
    assert cli(*args, "--out", tmp_path / "hook") == 3
    assert capsys.readouterr().out.strip().splitlines()[-1].startswith(f"verdict: {FAILED_CHECK}")
    result = OptimizeResult.load(tmp_path / "hook")
    assert result.verdict == FAILED_CHECK and result.tasks[0].reachable
    assert result.tasks[0].checked_chamfer >= 100
    assert cli(*args, "--out", tmp_path / "hook2", "--allow-failure") == 0


def test_a_script_target_outside_the_workspace_is_refused(tmp_path, capsys) -> None:
    script = tmp_path / "far.toml"
    script.write_text(
        f'[studio]\nlayout = "{LATERAL}"\n\n[[step]]\naction = "set_target"\nxy = [0.9, 0.38]\n'
        '\n[[step]]\naction = "optimize"\n'
    )
    assert cli("script", script, "--no-record", "--recordings", tmp_path / "rec") == 2
    err = capsys.readouterr().err
    assert "[0.9, 0.38]" in err and "outside the workspace" in err and "nearest inside" in err
    assert not (tmp_path / "rec" / "runs").exists()  # refused before anything ran


# --- Ctrl-C -------------------------------------------------------------------------------------
def test_ctrl_c_writes_the_best_answer_so_far_marked_cancelled(tmp_path) -> None:
    from rerun.chunk import RrdReader

    out, rrd = tmp_path / "out", tmp_path / "run.rrd"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    entry = "import sys; from toolstudio.cli import main; sys.exit(main())"
    cmd = [sys.executable, "-c", entry, "optimize", str(LATERAL), "--batch", "4"]
    cmd += ["--iters", "100000", "--rounds", "1", "--verify", "1", "--device", "cpu"]
    proc = subprocess.Popen(
        [*cmd, "--rrd", str(rrd), "--out", str(out)],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert proc.stderr is not None
    seen = []
    while not seen or "Ctrl-C keeps the best so far" not in seen[-1]:  # printed before iterating
        seen.append(proc.stderr.readline())
        assert seen[-1], f"the run ended before optimizing: {seen}"
    time.sleep(2.0)
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 130, stderr
    assert stdout.strip().splitlines()[-1].startswith(f"verdict: {CANCELLED}")
    result = OptimizeResult.load(out)
    assert result.verdict == CANCELLED and any("cancelled" in w for w in result.warnings)
    assert result.tool(out).any()
    store = RrdReader(rrd).stream().collect()
    table = store.reader(index="log_time", contents="/events").to_arrow_table()
    texts = [row[0] for row in table.column("/events:TextLog:text").to_pylist()]
    assert any(t.startswith("cancel:") for t in texts), texts
    assert any(t.startswith("verdict: cancelled") for t in texts), texts
