"""Full disks: every writer ends in one line, exit 2, no partial file, the old outputs intact.

The real CLI entry point runs in one subprocess (`tests/diskfull_driver.py`) that lowers
RLIMIT_FSIZE for the steps on a "full disk": writes past the limit fail with EFBIG, which the
project maps to the same message as ENOSPC. That works without root or a tiny mount. The
previous outputs are made by the same process first (a collection, a result of `optimize`, its
fabrication and execution; the model is a copy of the shipped one) and hashed before the
full-disk steps. The
subprocess timeout is the hang detector (Rerun's file sink used to wait for ever on a full
disk); it is generous, not a speed assertion.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from toolstudio.checkpoint import shipped_model_path
from toolstudio.data.dataset import Dataset

ROOT = Path(__file__).resolve().parents[1]
DRIVER = Path(__file__).with_name("diskfull_driver.py")
# A reachable layout (an out-of-reach one is refused before optimising: no tool to fabricate or
# execute, and too small a recording to fill the disk); --allow-failure: any verdict exits 0.
LAYOUT = str(ROOT / "layouts" / "push-lateral.toml")
HANG_LIMIT_S = 420  # imports on a loaded 2-core machine take ~20 s; a hang never ends
SMALL = ["--workers", "1", "--no-progress", "--c-changed", "3", "--c-unchanged", "2"]
SMALL += ["--c-seq", "4", "--max-attempts", "80"]
TINY = ["--workers", "1", "--no-progress", "--c-changed", "3", "--c-unchanged", "1", "--c-seq", "1"]
OPTIMIZE = ["optimize", LAYOUT, "--variant", "paper", "--batch", "3", "--iters", "2"]
OPTIMIZE += ["--allow-failure"]
TRAIN = ["--epochs", "1", "--batch", "16", "--threads", "1", "--device", "cpu", "--quiet"]
RRD_LIMITS = (0, 2_000, 100_000)  # the first write, the sink setup, the flush at the end


def _plan(w: Path) -> list[dict[str, Any]]:
    def step(name: str, argv: list[str], limit: int | None = None) -> dict[str, Any]:
        return {"name": name, "argv": argv, "limit": limit}

    data, res, fab, model = w / "data.tsd", w / "res", w / "fab", w / "model" / "y.pt"
    collect = ["collect", "--tools", "2", *SMALL]
    return [
        step("collect", ["collect", "--out", str(data), "--tools", "6", "--seed", "3", *TINY]),
        step("optimize", [*OPTIMIZE, "--out", str(res)]),
        step("fabricate", ["fabricate", str(res), "--out", str(fab)]),
        step("execute", ["execute", str(res), "--trials", "1", "--allow-failure"]),
        {"name": "before", "snapshot": [str(w)]},
        step("collect-nothing", [*collect, "--out", str(w / "c0.tsd")], 0),
        step("collect-cut", [*collect, "--out", str(w / "c1.tsd")], 3_000),
        step("train-truncated", ["train", "--data", str(w / "c1.tsd"), "--out", str(w / "t.pt")]),
        step("collect-resume", [*collect, "--out", str(w / "c1.tsd"), "--resume"]),
        # --in-ram: no target cache to write first, so the checkpoint is what does not fit
        step(
            "train-full",
            ["train", "--data", str(data), "--out", str(model), *TRAIN, "--force", "--in-ram"],
            100_000,
        ),
        step("fabricate-full", ["fabricate", str(res), "--out", str(fab)], 20_000),
        step("execute-full", ["execute", str(res), "--trials", "1", "--allow-failure"], 0),
        step("optimize-full", [*OPTIMIZE, "--out", str(res), "--force"], 0),
        *(
            step(
                f"rrd-{n}", [*OPTIMIZE, "--out", str(w / f"r{n}"), "--rrd", str(w / f"{n}.rrd")], n
            )
            for n in RRD_LIMITS
        ),
        {"name": "after", "snapshot": [str(w)]},
    ]


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    w = tmp_path_factory.mktemp("full-disk")
    (w / "model").mkdir()  # the model a `train --force` replaces: any complete checkpoint
    shutil.copy(shipped_model_path(), w / "model" / "y.pt")
    plan = w.parent / "plan.json"
    plan.write_text(json.dumps(_plan(w)))
    try:
        done = subprocess.run(
            [sys.executable, str(DRIVER), str(plan)],
            capture_output=True,
            text=True,
            timeout=HANG_LIMIT_S,
            cwd=w,
        )
        out, err, hung = done.stdout, done.stderr, False
    except subprocess.TimeoutExpired as exc:
        out = exc.stdout.decode() if isinstance(exc.stdout, bytes) else exc.stdout or ""
        err, hung = str(exc.stderr or ""), True
    (w.parent / "steps.jsonl").write_text(out)
    steps = {s["name"]: s for s in map(json.loads, out.splitlines())}
    print({name: s["wall_s"] for name, s in steps.items()})
    runs = {"dir": w, "steps": steps, "stderr": err, "hung": hung}
    for name, code in (("collect", 0), ("optimize", 0), ("fabricate", 0), ("execute", 0)):
        assert _step(runs, name)["code"] == code, _step(runs, name)  # the earlier outputs
    return runs


def _step(runs: dict[str, Any], name: str) -> dict[str, Any]:
    step = runs["steps"].get(name)
    assert step is not None, f"step {name} never ended (hung: {runs['hung']}): {runs['stderr']}"
    assert step.get("traceback") is None, step["traceback"]
    return step


def _full_disk_line(step: dict[str, Any], names: str) -> str:
    """The one error line saying the disk is full, naming `names`; exit 2."""
    lines = [ln for ln in step["stderr"].splitlines() if "error: no space left" in ln]
    assert step["code"] == 2, step
    assert len(lines) == 1, step["stderr"]
    assert lines[0].startswith("toolstudio ") and ": error: " in lines[0], lines[0]
    assert f"writing {names}" in lines[0] and "free space" in lines[0], lines[0]
    assert "Traceback" not in step["stderr"]
    return lines[0]


def _unchanged(runs: dict[str, Any], under: str) -> None:
    """Every file of the earlier outputs under `under` byte-identical, and nothing added."""
    root = str(runs["dir"] / under)
    before = {k: v for k, v in _step(runs, "before")["files"].items() if k.startswith(root)}
    after = {k: v for k, v in _step(runs, "after")["files"].items() if k.startswith(root)}
    assert before and after == before


def test_collect_on_a_full_disk_keeps_what_it_can_resume(runs) -> None:
    w = runs["dir"]
    _full_disk_line(_step(runs, "collect-nothing"), str(w / "c0.tsd"))
    assert not (w / "c0.tsd").exists()  # not even its header fitted: no file at all
    line = _full_disk_line(_step(runs, "collect-cut"), str(w / "c1.tsd"))
    assert "--resume" in line
    # The truncated file is kept and reads as truncated, never as a finished dataset ...
    refused = _step(runs, "train-truncated")
    assert refused["code"] == 2 and "is truncated" in refused["stderr"], refused
    resumed = _step(runs, "collect-resume")
    assert resumed["code"] == 0, resumed
    # ... and the resume, once there is space, completes it: nothing was lost.
    with Dataset.open(w / "c1.tsd") as ds:
        ds.check_complete("")
        assert ds.n_moves == 2 * 5


def test_train_on_a_full_disk_keeps_the_previous_model(runs) -> None:
    _full_disk_line(_step(runs, "train-full"), str(runs["dir"] / "model" / "y.pt"))
    _unchanged(runs, "model")


def test_fabricate_on_a_full_disk_leaves_no_partial_guide(runs) -> None:
    _unchanged(runs, "fab")  # guide.stl is the earlier, complete one
    assert not list(runs["dir"].glob(".fab*"))  # nor is the stage left beside it
    _full_disk_line(_step(runs, "fabricate-full"), str(runs["dir"] / "fab"))


def test_execute_on_a_full_disk_keeps_the_previous_record(runs) -> None:
    _full_disk_line(_step(runs, "execute-full"), str(runs["dir"] / "res" / "execution.json"))
    _unchanged(runs, "res/execution.json")


def test_optimize_on_a_full_disk_keeps_the_previous_result(runs) -> None:
    _unchanged(runs, "res")  # its execution.json too: the execute above wrote nothing
    _full_disk_line(_step(runs, "optimize-full"), str(runs["dir"] / "res"))


def test_a_process_that_lost_its_recordings_still_exits(runs) -> None:
    """The driver ends once its steps are done. Before `sink.abandon` kept the dropped streams
    from ever being finalised, Python's teardown dropped them at exit, their `__del__` flushed
    into the dead sink and the process never ended (2 of 4 runs, every step done)."""
    assert not runs["hung"], f"the driver did not exit within {HANG_LIMIT_S} s: {runs['stderr']}"


@pytest.mark.parametrize("limit", RRD_LIMITS)
def test_a_recording_that_cannot_be_written_never_hangs_the_run(runs, limit: int) -> None:
    w = runs["dir"]
    step = _step(runs, f"rrd-{limit}")
    rrd = [line for line in step["stderr"].splitlines() if ".rrd" in line]
    assert len(rrd) == 1, step["stderr"]
    assert rrd[0] == (
        f"toolstudio optimize: warning: no space left on device writing {w / f'{limit}.rrd'}; "
        "free space or choose another --rrd; the run goes on without the recording"
    )
    assert not (w / f"{limit}.rrd").exists()  # a partial recording would read as the run's
    if step["code"] == 0:  # the result fitted: the run ended as it would have
        assert (w / f"r{limit}" / "result.json").is_file()
    else:  # the result did not fit either: said in its own line, nothing left behind
        _full_disk_line(step, str(w / f"r{limit}"))
        assert not (w / f"r{limit}").exists()
    assert "ERROR" not in runs["stderr"] and "Traceback" not in runs["stderr"]
