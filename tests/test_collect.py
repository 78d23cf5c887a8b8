"""Data collection (a)–(h) on the real pymunk rig: counts, determinism, resume, refusals, CLI.

Quotas are reduced through `CollectConfig` so each collection takes well under a second.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from toolstudio import paper
from toolstudio.cli import main as cli_main
from toolstudio.config import CameraConfig, RigConfig, WorkspaceConfig
from toolstudio.data import collect as collect_mod
from toolstudio.data.collect import (
    CollectConfig,
    MoveEntry,
    SimRigFactory,
    ToolEnd,
    ToolEntry,
    ToolJob,
    collect_tool,
)
from toolstudio.data.dataset import Dataset, DatasetError
from toolstudio.data.fileformat import TruncatedTailWarning, scan
from toolstudio.data.preview import draw_preview
from toolstudio.data.session import DatasetExistsError, collect_dataset, summary_path
from toolstudio.geometry import task_frame, tool_to_world
from toolstudio.imaging import chamfer, chamfer_pairs, distance_to_white
from toolstudio.rig.base import Rig
from toolstudio.rig.sim import SimRig
from toolstudio.wire import random_wire

SMALL = CollectConfig(C_changed=3, C_unchanged=2, C_seq=4, max_attempts=80)
CLI_SMALL = ["--c-changed", "3", "--c-unchanged", "2", "--c-seq", "4", "--max-attempts", "80"]


@pytest.fixture(scope="module")
def one_worker(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("collect") / "w1.tsd"
    collect_dataset(path, tools=4, seed=11, cfg=SMALL, workers=1, progress=False)
    return path


# --- the procedure ------------------------------------------------------------------------------
def test_each_tool_keeps_exactly_its_quotas_judged_by_chamfer(one_worker: Path) -> None:
    ds = Dataset.open(one_worker)
    assert ds.n_moves == 4 * SMALL.moves_per_tool
    assert len(ds) == ds.n_moves * 2 * (1 + SMALL.C_seq)
    per_tool: dict[int, list[bool]] = {}
    for m in range(ds.n_moves):
        move = ds.move(m)
        d = chamfer(move.frames[0], move.frames[-1])
        assert move.changed == (d >= paper.d_thre)
        assert move.chamfer == d
        per_tool.setdefault(move.tool, []).append(move.changed)
        # (c), (f): within the limits, ‖θ_start − θ_end‖₁ > θ_thre, every frame kept
        lo, hi = np.array(ds.rig.arm.theta_min), np.array(ds.rig.arm.theta_max)
        assert np.all(move.thetas >= lo - 1e-9) and np.all(move.thetas <= hi + 1e-9)
        assert np.abs(move.thetas[0] - move.thetas[-1]).sum() > paper.theta_thre
        assert len(move.frames) == ds.rig.sim.frames_per_move + 1
        # per-frame θ at constant joint velocity (the paper's trajectory)
        steps = np.diff(move.thetas, axis=0)
        assert np.allclose(steps, steps[0], atol=1e-9)
    for flags in per_tool.values():
        assert sum(flags) == SMALL.C_changed and len(flags) - sum(flags) == SMALL.C_unchanged
    for end in ds.tool_ends.values():
        assert end.status == "complete"


def test_objects_are_placed_clear_of_arm_and_tool_and_in_view(one_worker: Path) -> None:
    from toolstudio.collision import clearance

    ds = Dataset.open(one_worker)
    wires = ds.tool_wires()
    frame = task_frame(ds.rig)
    for m in range(ds.n_moves):
        move = ds.move(m)
        wire = wires[int(ds.move_tool_ids()[m])]
        assert clearance(ds.rig, wire, move.thetas[0], move.object_xy[0]) >= 0.0
        assert frame.contains(move.object_xy[0], margin=ds.rig.object.radius)
        assert frame.contains(move.object_xy)  # left_view moves were discarded


def test_tool_image_is_the_camera_view_of_the_wire(one_worker: Path) -> None:
    ds = Dataset.open(one_worker)
    rig = SimRig(ds.rig)
    for wire, t in zip(ds.tool_wires(), ds.tool_images(), strict=True):
        rig.attach_tool(wire)
        assert np.array_equal(rig.tool_image(), t)
        assert t.sum() > 20  # a 12–25 cm wire at ≈4.7 mm/px


def test_one_and_two_workers_give_identical_content(one_worker: Path, tmp_path: Path) -> None:
    two = tmp_path / "w2.tsd"
    collect_dataset(two, tools=4, seed=11, cfg=SMALL, workers=2, progress=False)
    a, b = Dataset.open(one_worker), Dataset.open(two)
    assert a.content_hash() == b.content_hash()
    assert np.array_equal(a.get(np.arange(len(a))).s_final, b.get(np.arange(len(b))).s_final)
    other = tmp_path / "seed12.tsd"
    collect_dataset(other, tools=1, seed=12, cfg=SMALL, workers=1, progress=False)
    assert Dataset.open(other).content_hash() != a.content_hash()


def test_replayed_frames_equal_frames_recorded_live(monkeypatch: pytest.MonkeyPatch) -> None:
    """The simulator's speed-ups (render afterwards, skip moves that stay clear) change nothing."""
    factory = SimRigFactory(RigConfig(), seed=5)
    clear = []
    stays_clear = collect_mod._ReplayFrames._stays_clear

    def counting(self, *args):
        clear.append(stays_clear(self, *args))
        return clear[-1]

    monkeypatch.setattr(collect_mod._ReplayFrames, "_stays_clear", counting)
    fast = [e.encode() for t in (1, 2) for e in collect_tool(factory(t), ToolJob(t), 5, SMALL)]
    assert any(clear) and not all(clear)  # both paths ran
    monkeypatch.setattr(collect_mod._ReplayFrames, "applies", staticmethod(lambda rig: False))
    live = [e.encode() for t in (1, 2) for e in collect_tool(factory(t), ToolJob(t), 5, SMALL)]
    assert live == fast


def test_windowed_task_image_equals_full_frame_segmentation() -> None:
    rng = np.random.default_rng(0)
    configs = [
        RigConfig(),
        RigConfig(
            workspace=WorkspaceConfig(x_range=(-0.23, 0.27), y_range=(0.01, 0.49)),
            camera=CameraConfig(width=848, view_x=(-0.41, 0.43), supersample=3, morph_kernel=5),
        ),
    ]
    checked = 0
    for rc in configs:
        rig = SimRig(rc)
        for i in range(150):
            if i % 30 == 0:
                rig.attach_tool(random_wire(rng, rc))
            theta = rng.uniform(-0.78, 0.78, 2)
            rig.teleport(theta)
            assert rig.world.wire is not None
            pts = tool_to_world(rc, theta, rig.world.wire.points)
            xy = pts[rng.integers(len(pts))] + rng.normal(0.0, 0.02, 2)  # often over the wire
            if i % 5 == 0:
                xy = rng.uniform([-0.3, -0.05], [0.3, 0.55])  # also at and beyond the edges
            rig.place_object(xy)
            full = Rig.task_image(rig)
            assert np.array_equal(rig.render_task_image(), full)
            checked += int(full.any())
    assert checked > 200


def test_pathological_moves_are_discarded_and_counted() -> None:
    class FlakyRig(SimRig):
        moves = 0

        def take_events(self) -> list[str]:
            events = super().take_events()
            if self.world.object is not None and self.arm.angles().any():
                FlakyRig.moves += 1
                if FlakyRig.moves % 3 == 0:
                    events.append("pinched")
            return events

    entries = list(collect_tool(FlakyRig(RigConfig()), ToolJob(0), 2, SMALL))
    end = entries[-1]
    assert isinstance(end, ToolEnd) and end.status == "complete"
    assert end.discarded.get("pinched", 0) >= 1
    kept = [e for e in entries if isinstance(e, MoveEntry)]
    assert len(kept) == SMALL.moves_per_tool
    skipped = sum(e.skipped.get("pinched", 0) for e in kept)
    assert skipped <= end.discarded["pinched"]


def test_a_tool_that_cannot_meet_its_quota_is_capped_and_reported(tmp_path: Path) -> None:
    cfg = CollectConfig(C_changed=50, C_unchanged=1, C_seq=2, max_attempts=6)
    summary = collect_dataset(tmp_path / "cap.tsd", tools=1, seed=0, cfg=cfg, progress=False)
    assert summary.capped_tools == [0]
    assert summary.moves_tried == 6
    ds = Dataset.open(tmp_path / "cap.tsd")
    assert ds.tool_ends[0].status == "capped" and ds.n_moves < cfg.moves_per_tool


def test_first_entries_are_the_tool_and_its_image() -> None:
    entries = collect_tool(SimRigFactory(RigConfig(), 0)(0), ToolJob(0), 0, SMALL)
    first = next(entries)
    assert isinstance(first, ToolEntry) and first.image.shape == (64, 64)


# --- resume -------------------------------------------------------------------------------------
def _collect_cmd(out: Path, tools: int, *extra: str) -> list[str]:
    return [
        sys.executable,
        "-m",
        "toolstudio.cli",
        "collect",
        "--out",
        str(out),
        "--tools",
        str(tools),
        "--seed",
        "4",
        "--no-progress",
        *CLI_SMALL,
        *extra,
    ]


def test_resume_after_sigkill_loses_and_duplicates_nothing(tmp_path: Path) -> None:
    tools = 10
    reference = tmp_path / "ref.tsd"
    collect_dataset(reference, tools=tools, seed=4, cfg=SMALL, workers=2, progress=False)
    out = tmp_path / "killed.tsd"
    proc = subprocess.Popen(_collect_cmd(out, tools, "--workers", "2"), stderr=subprocess.PIPE)
    deadline = time.monotonic() + 60
    moves = 0
    while time.monotonic() < deadline and proc.poll() is None:
        if out.exists() and out.stat().st_size > 60_000:  # a header, a tool and a few moves
            moves = sum(r.kind == b"M" for r in _scan_quiet(out).records)
            if moves >= 3:
                break
        time.sleep(0.005)
    assert proc.poll() is None, "collection finished before it could be killed"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    killed_moves = sum(r.kind == b"M" for r in _scan_quiet(out).records)
    assert 3 <= killed_moves < tools * SMALL.moves_per_tool
    result = subprocess.run(
        _collect_cmd(out, tools, "--workers", "2", "--resume"), capture_output=True, text=True
    )
    assert result.returncode == 0, result.stderr
    a, b = Dataset.open(reference), Dataset.open(out)
    assert b.n_moves == a.n_moves and len(b) == len(a)
    assert b.content_hash() == a.content_hash()
    summary = json.loads(summary_path(out).read_text())
    assert summary["schema_version"] == 1
    assert summary["resumed"] is True and summary["tools"] == tools
    assert summary["moves_tried"] == json.loads(summary_path(reference).read_text())["moves_tried"]


def _scan_quiet(path: Path):
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", TruncatedTailWarning)
        return scan(path)


def test_resume_cuts_a_truncated_tail_and_redoes_the_tool(one_worker: Path, tmp_path: Path) -> None:
    cut = tmp_path / "cut.tsd"
    shutil.copy(one_worker, cut)
    full = Dataset.open(one_worker)
    middle = full._move_refs[full.n_moves // 2]  # in the middle of some tool
    with cut.open("r+b") as f:
        f.truncate(middle.offset + 10)
    with pytest.warns(TruncatedTailWarning, match="resume cuts off"):
        summary = collect_dataset(
            cut, tools=4, seed=11, cfg=SMALL, workers=1, resume=True, progress=False
        )
    assert summary.resumed and summary.samples == len(full)
    assert Dataset.open(cut).content_hash() == full.content_hash()


def test_resume_extends_to_more_tools(one_worker: Path, tmp_path: Path) -> None:
    part = tmp_path / "part.tsd"
    collect_dataset(part, tools=2, seed=11, cfg=SMALL, workers=1, progress=False)
    collect_dataset(part, tools=4, seed=11, cfg=SMALL, workers=2, resume=True, progress=False)
    assert Dataset.open(part).content_hash() == Dataset.open(one_worker).content_hash()


def test_resume_with_other_settings_is_refused(one_worker: Path, tmp_path: Path) -> None:
    copy = tmp_path / "copy.tsd"
    shutil.copy(one_worker, copy)
    size = copy.stat().st_size
    with pytest.raises(DatasetError, match=r"seed 11 \(asked: 12\)"):
        collect_dataset(copy, tools=4, seed=12, cfg=SMALL, resume=True, progress=False)
    with pytest.raises(DatasetError, match=r"C_seq 4 \(asked: 5\)"):
        cfg = CollectConfig(C_changed=3, C_unchanged=2, C_seq=5, max_attempts=80)
        collect_dataset(copy, tools=4, seed=11, cfg=cfg, resume=True, progress=False)
    rig = RigConfig(workspace=WorkspaceConfig(x_range=(-0.3, 0.3)))
    with pytest.raises(DatasetError, match=r"rig workspace\.x_range"):
        collect_dataset(copy, tools=4, seed=11, rig=rig, cfg=SMALL, resume=True, progress=False)
    assert copy.stat().st_size == size  # nothing was written or cut


def test_existing_file_is_not_overwritten_without_resume_or_force(
    one_worker: Path, tmp_path: Path
) -> None:
    copy = tmp_path / "keep.tsd"
    shutil.copy(one_worker, copy)
    with pytest.raises(DatasetExistsError, match=r"--resume .* --force"):
        collect_dataset(copy, tools=1, seed=0, cfg=SMALL, progress=False)
    assert copy.read_bytes() == one_worker.read_bytes()


def test_resume_refuses_a_corrupt_file(one_worker: Path, tmp_path: Path) -> None:
    bad = tmp_path / "bad.tsd"
    raw = bytearray(one_worker.read_bytes())
    ref = Dataset.open(one_worker)._move_refs[1]
    raw[ref.offset + 50] ^= 0xFF
    bad.write_bytes(bytes(raw))
    with pytest.raises(DatasetError, match="checksum mismatch"):
        collect_dataset(bad, tools=4, seed=11, cfg=SMALL, resume=True, progress=False)


# --- CLI and preview ----------------------------------------------------------------------------
def test_cli_collects_writes_summary_and_refuses_overwrite(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "cli.tsd"
    png = tmp_path / "preview.png"
    args = ["collect", "--out", str(out), "--tools", "2", "--workers", "1", "--no-progress"]
    assert cli_main([*args, *CLI_SMALL, "--preview", str(png)]) == 0
    printed = capsys.readouterr().out
    assert "moves tried" in printed and "samples" in printed
    summary = json.loads(summary_path(out).read_text())
    assert summary["tools"] == 2 and summary["samples"] == 2 * 5 * 10
    assert summary["moves_tried"] >= 10 and summary["wall_s"] > 0
    assert png.stat().st_size > 10_000
    assert cli_main([*args, *CLI_SMALL]) == 2
    assert "--resume" in capsys.readouterr().err
    png2 = tmp_path / "again.png"
    assert cli_main(["collect", "--preview-only", str(out), str(png2)]) == 0
    assert png2.exists()
    foreign = tmp_path / "foreign.tsd"
    foreign.write_text("not a dataset")
    assert cli_main(["collect", "--preview-only", str(foreign), str(png2)]) == 2
    assert "not a toolstudio dataset" in capsys.readouterr().err


def test_preview_reports_push_directions(one_worker: Path, tmp_path: Path) -> None:
    info = draw_preview(Dataset.open(one_worker), tmp_path / "p.png")
    assert info["changed_moves"] == 4 * SMALL.C_changed
    assert abs(info["outward"] + info["sideways"] + info["inward"] - 1.0) < 1e-9


# --- shared measurements the collection relies on -----------------------------------------------
def test_chamfer_pairs_is_chamfer() -> None:
    rng = np.random.default_rng(1)
    imgs = (rng.random((6, 64, 64)) > 0.995).astype(np.uint8)
    imgs[2] = imgs[1]
    imgs[4] = 0
    pairs = np.array([[0, 1], [1, 2], [0, 4], [4, 4], [3, 5], [2, 3]])
    expect = [chamfer(imgs[i], imgs[j]) for i, j in pairs]
    assert chamfer_pairs(imgs, pairs).tolist() == expect


def test_distance_transform_does_not_depend_on_memory_alignment() -> None:
    rng = np.random.default_rng(2)
    img = (rng.random((64, 64)) > 0.99).astype(np.uint8)
    outs = set()
    for offset in range(33):
        buf = np.zeros(img.size + offset, np.uint8)
        view = buf[offset:].reshape(img.shape)
        view[:] = img
        outs.add(distance_to_white(view).tobytes())
    assert len(outs) == 1


def test_chamfer_pairs_reuses_known_distance_transforms() -> None:
    rng = np.random.default_rng(3)
    imgs = (rng.random((5, 64, 64)) > 0.99).astype(np.uint8)
    pairs = np.array([[0, 1], [2, 3], [1, 4]])
    known: dict = {}
    first = chamfer_pairs(imgs[:2], np.array([[0, 1]]), known)
    assert len(known) == 2
    assert first[0] == chamfer(imgs[0], imgs[1])
    assert chamfer_pairs(imgs, pairs, known).tolist() == [
        chamfer(imgs[i], imgs[j]) for i, j in pairs
    ]


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="fork start method")
def test_a_plain_collector_process_forks_its_workers() -> None:
    """numpy's and OpenCV's idle OpenBLAS pools stop at fork: they must not force spawn (≈0.5 s)."""
    code = (
        "import cv2, numpy\n"
        "from toolstudio.data.session import collect_dataset\n"
        "from toolstudio.data.workers import _context\n"
        "cv2.setNumThreads(1)\n"
        "print(_context().get_start_method())\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "fork"
