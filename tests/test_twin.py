"""The digital twin: the real rig's code and SDKs against the Dynamixel emulator and the simulator.

A move commanded through `dynamixel_sdk` moves the emulated servos, the twin's world follows
their ticks and pushes the object, and what `pyrealsense2`'s software device delivers shows it.
The end-to-end test runs `toolstudio collect → train → optimize → execute` with `--backend twin`
and reads every emulator log those commands left, to check that no goal outside the joint limits
ever reached the bus.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from toolstudio import paper
from toolstudio.cli import main
from toolstudio.config import RigConfig
from toolstudio.data.dataset import Dataset
from toolstudio.execute import execute_task
from toolstudio.imaging import centroid_px, chamfer
from toolstudio.layout import Task
from toolstudio.rig.backends import TWIN_DIR_ENV, make_rig
from toolstudio.rig.base import JointLimitError
from toolstudio.rig.real import RealRig
from toolstudio.rig.sim import SimRig
from toolstudio.rig.twin.digital_twin import open_twin_rig
from toolstudio.rig.twin.software_camera import SoftwareCamera
from toolstudio.wire import Wire, rasterize

RIG = RigConfig()
HOOK = Wire(np.array([[0.0, 0.0], [0.0, 0.08], [-0.04, 0.12]]), "hook")
THETA_START, THETA_END = np.radians([-30.0, 10.0]), np.radians([30.0, -10.0])
XY = np.array([-0.04, 0.2])  # in the way of the hook's sweep
ROOT = Path(__file__).resolve().parents[1]
TICK = 2 * np.pi / 4096
LIMIT_TICKS = (2048 + round(paper.theta_min / TICK), 2048 + round(paper.theta_max / TICK))


@pytest.fixture
def twin_rig(tmp_path: Path) -> Iterator[RealRig]:
    rig = make_rig("twin", RIG, workdir=tmp_path, time_scale=40.0)
    assert isinstance(rig, RealRig)
    yield rig
    rig.close()


def goals_in_logs(folder: Path) -> list[int]:
    """Every goal tick any emulator in `folder` received (WRITE or SYNC_WRITE)."""
    ticks = []
    for log in folder.rglob("*.log.jsonl"):
        for line in log.read_text().splitlines():
            entry = json.loads(line)
            for regs in entry.get("writes", {}).values():
                if "goal_position" in regs:
                    ticks.append(regs["goal_position"])
    return ticks


def test_a_move_through_the_driver_pushes_the_object_seen_through_the_sdk(
    twin_rig: RealRig,
) -> None:
    twin = twin_rig.twin  # type: ignore[attr-defined]
    twin_rig.attach_tool(HOOK)
    twin_rig.move(THETA_START)
    assert twin_rig.place_object(XY) == []
    s_start = twin_rig.task_image()
    rec = twin_rig.move(THETA_END, record=True)
    # the servos arrived, the twin's arm followed them, and the frames came through the SDK
    assert np.allclose(twin_rig.arm.angles(), THETA_END, atol=TICK)
    assert np.allclose(twin.sim.world.theta, twin_rig.arm.angles())
    assert isinstance(twin_rig.camera, SoftwareCamera)
    assert len(rec.thetas) >= 3 and rec.events == []
    assert np.all(np.diff(np.asarray(rec.thetas)[:, 0]) >= 0)  # joint 1 sweeps one way
    s_end = rec.images[-1]
    assert chamfer(s_start, s_end) > paper.d_thre  # the object was pushed: a changed move
    c0, c1 = centroid_px(s_start), centroid_px(s_end)
    assert c0 is not None and c1 is not None and c1[0] < c0[0] - 3  # pushed to the left
    truth = twin.object_position()
    assert np.linalg.norm(twin_rig.object_position() - truth) < 0.001  # seen where it is
    # the same push in the plain simulator ends in the same place
    sim = SimRig(RIG)
    sim.attach_tool(HOOK)
    sim.teleport(THETA_START)
    sim.place_object(XY)
    sim.move(THETA_END)
    assert np.linalg.norm(sim.object_position() - truth) < 0.005
    goal = twin_rig.emulator.goal_writes()[-1]  # type: ignore[attr-defined]
    assert np.allclose(np.array([goal[1], goal[2]]), 2048 + np.round(THETA_END / TICK))


def test_the_twin_can_follow_the_emulators_status_file_instead_of_the_driver(
    tmp_path: Path,
) -> None:
    rig = open_twin_rig(RIG, workdir=tmp_path, time_scale=40.0, pose="status")
    try:
        assert rig.twin.driver is None  # type: ignore[attr-defined]
        rig.move(np.radians([20.0, -15.0]))
        deadline = time.monotonic() + 5
        while rig.emulator.status()["servos"]["1"]["moving"] and time.monotonic() < deadline:  # type: ignore[attr-defined]
            time.sleep(0.01)
        time.sleep(0.05)  # the file is rewritten within 10 ms of the last change
        rig.task_image()  # a camera read syncs the world
        assert np.allclose(rig.twin.sim.world.theta, np.radians([20.0, -15.0]), atol=TICK)  # type: ignore[attr-defined]
    finally:
        rig.close()


def test_commands_outside_the_limits_from_any_entry_point_never_reach_the_emulator(
    twin_rig: RealRig, tmp_path: Path
) -> None:
    rng = np.random.default_rng(7)
    lo, hi = paper.theta_min, paper.theta_max
    bad: list[object] = [[hi + 1e-4, 0.0], [0.0, lo - 1e-4], [np.nan, 0.0], [np.inf, 0.0], [0.1]]
    for _ in range(200):
        theta = rng.uniform(lo, hi, 2)
        j = rng.integers(2)
        theta[j] = rng.choice([-1, 1]) * rng.uniform(hi + 1e-3, np.radians(180))
        bad.append(theta)
    entry_points = [
        twin_rig.move,
        twin_rig.arm.move,
        twin_rig.arm.inner.move,  # type: ignore[attr-defined]  # the driver itself
        lambda th: execute_task(RIG, HOOK, th, np.zeros(2), Task("t", (0.1, 0.3), (0, 0.3)), 1, 0, None, twin_rig),
        lambda th: execute_task(RIG, HOOK, np.zeros(2), th, Task("t", (0.1, 0.3), (0, 0.3)), 1, 0, None, twin_rig),
    ]  # fmt: skip
    twin_rig.attach_tool(HOOK)
    refused = 0
    for k, theta in enumerate(bad):
        with pytest.raises(
            JointLimitError, match=r"refused and not sent|outside the limits|expected 2"
        ):
            entry_points[k % len(entry_points)](theta)
        refused += 1
        if k % 70 == 0:  # a few commands inside the limits do reach the servos
            twin_rig.move(rng.uniform(lo, hi, 2))
    ticks = goals_in_logs(tmp_path)
    assert refused == len(bad) and len(ticks) >= 2 * 3
    assert LIMIT_TICKS[0] <= min(ticks) and max(ticks) <= LIMIT_TICKS[1]


def test_collect_optimize_execute_end_to_end_on_the_twin(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    twin_dir = tmp_path / "twin"
    monkeypatch.setenv(TWIN_DIR_ENV, str(twin_dir))
    data = tmp_path / "twin.tsd"
    collect = ["collect", "--backend", "twin", "--out", str(data), "--no-progress"]
    collect += ["--c-changed", "1", "--c-unchanged", "1", "--c-seq", "2", "--seed", "3"]
    assert main([*collect, "--tools", "1"]) == 0
    assert main([*collect, "--tools", "2", "--resume"]) == 0  # the same resumable dataset
    with Dataset.open(data) as ds:
        assert ds.header["backend"] == "twin" and ds.n_moves == 4 and len(ds.tool_ends) == 2
        assert sorted(bool(m["changed"]) for m in ds.move_meta()) == [False, False, True, True]
        # t is the camera's image of the wire that was attached
        for wire, image in zip(ds.tool_wires(), ds.tool_images(), strict=True):
            assert chamfer(image, rasterize(wire, RIG)) < 20
    capsys.readouterr()
    model = tmp_path / "m.pt"
    train = ["train", "--data", str(data), "--out", str(model), "--epochs", "1", "--batch", "4"]
    assert main([*train, "--quiet", "--threads", "1"]) == 0
    result = tmp_path / "result"
    layout = str(ROOT / "layouts" / "push-lateral.toml")
    optimize = ["optimize", layout, "--model", str(model), "--batch", "4", "--iters", "3"]
    argv = [*optimize, "--verify", "0", "--device", "cpu", "--allow-failure", "--out", str(result)]
    assert main(argv) == 0  # a one-epoch model: the verdict is not what this test is about
    twin = ["execute", str(result), "--backend", "twin", "--trials", "1", "--allow-failure"]
    assert main(twin) == 0
    report = json.loads((result / "execution.json").read_text())
    assert report["runs"] == len(report["tasks"]) >= 1
    assert all(np.isfinite(t["final_chamfer"]["mean"]) for t in report["tasks"])
    # a result whose trajectory leaves the limits is refused before anything moves
    doctored = json.loads((result / "result.json").read_text())
    doctored["tasks"][0]["theta_end"] = [1.2, 0.0]
    (result / "result.json").write_text(json.dumps(doctored))
    capsys.readouterr()
    assert main(["execute", str(result), "--backend", "twin", "--trials", "1"]) == 2
    assert "outside the limits" in capsys.readouterr().err
    ticks = goals_in_logs(twin_dir)
    assert len(list(twin_dir.glob("*.log.jsonl"))) == 4  # collect ×2, execute ×2
    assert LIMIT_TICKS[0] <= min(ticks) and max(ticks) <= LIMIT_TICKS[1]


def test_an_operator_who_stops_keeps_every_move_and_the_run_resumes(tmp_path: Path) -> None:
    from toolstudio.data.collect import CollectConfig
    from toolstudio.data.session import collect_dataset
    from toolstudio.rig.backends import lend
    from toolstudio.rig.real import OperatorAbort, ScriptedOperator

    cfg = CollectConfig(C_changed=2, C_unchanged=3, C_seq=1)
    out = tmp_path / "stopped.tsd"
    kwargs = dict(tools=1, seed=5, rig=RIG, cfg=cfg, workers=1, progress=False, backend="twin")
    with make_rig("twin", RIG, workdir=tmp_path / "a", time_scale=40.0) as rig:
        answers = ["q" if k == 9 else "" for k in range(500)]  # "q" at the 10th question
        rig.operator = ScriptedOperator(answers, act=rig.twin.perform)  # type: ignore[attr-defined]
        with pytest.raises(OperatorAbort):
            collect_dataset(out, rig_factory=lend(rig), **kwargs)
    with Dataset.open(out) as ds:
        kept_before = ds.move_meta()
        assert ds.incomplete_tools == [0] and ds.n_moves == len(kept_before) >= 1
    with make_rig("twin", RIG, workdir=tmp_path / "b", time_scale=40.0) as rig:
        collect_dataset(out, rig_factory=lend(rig), resume=True, **kwargs)
    with Dataset.open(out) as ds:
        assert ds.incomplete_tools == [] and ds.n_moves == 5
        assert ds.move_meta()[: len(kept_before)] == kept_before


# A process holding the twin rig as the studio does: a worker thread moves, the main thread waits.
HOLDER_SCRIPT = """
import sys, threading, time
import numpy as np
from toolstudio.config import RigConfig
from toolstudio.rig.backends import make_rig

with make_rig("twin", RigConfig(), workdir=sys.argv[1], time_scale=1.0) as rig:
    moving = threading.Event()
    goal = np.radians([40.0, -40.0])
    threading.Thread(target=rig.arm.move, args=(goal, lambda t: moving.set()), daemon=True).start()
    moving.wait(60)
    print("moving", flush=True)
    while True:
        time.sleep(1.0)
"""


def test_sigterm_to_a_process_holding_the_twin_stops_the_move_and_the_torque(tmp_path):
    script = tmp_path / "holder.py"
    script.write_text(HOLDER_SCRIPT)
    proc = subprocess.Popen(
        [sys.executable, str(script), str(tmp_path / "twin")],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline().strip() == "moving", proc.communicate(timeout=30)[1]
        proc.send_signal(signal.SIGTERM)
        _out, err = proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == 128 + signal.SIGTERM, err
    (status_path,) = (tmp_path / "twin").glob("*.status.json")
    status = json.loads(status_path.read_text())  # the emulator's last state, as it stopped
    assert status.get("stopped") and [s["torque"] for s in status["servos"].values()] == [0, 0]
    assert status["servos"]["1"]["position"] < 2048 + round(np.radians(40.0) / TICK)
