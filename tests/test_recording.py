"""Rerun recordings of real optimisation runs, read back with Rerun's own reader.

The runs are the real optimiser (`optimize`, variant "paper") with an untrained ToolNet and a
small batch; the `.rrd` files are real files read by `rerun.chunk.RrdReader`; the web viewer is
a real gRPC proxy read by the `rerun` CLI shipped in the wheel. Strict mode turns every Rerun
warning (e.g. a bool image that would be dropped) into a failure.
"""

from __future__ import annotations

import copy
import itertools
import os
import re
import subprocess
import time
import urllib.request
import warnings
from pathlib import Path

import numpy as np
import pytest
import rerun as rr
import rerun_cli
import torch
from rerun.chunk import RrdReader
from wire_images import BENT, MOVED, OTHER, THIRD

from toolstudio.geometry import joint_positions
from toolstudio.layout import Layout
from toolstudio.model import ToolNet
from toolstudio.optimize.optimizer import OptimizeConfig, Problem, optimize
from toolstudio.optimize.shown import distinct_best, loss_order
from toolstudio.optimize.state import Best, IterationState
from toolstudio.record import RecordingError, RunRecorder, blueprint, serve_web
from toolstudio.record.drawing import grid_columns, tile_images, tool_points_on_table
from toolstudio.record.viewer_page import QUIET_CONSOLE

REPO = Path(__file__).resolve().parents[1]
# The CLI binary of the rerun-sdk wheel (run directly, not via its Python wrapper, so that
# terminate() stops the process itself).
RERUN = str(Path(rerun_cli.__file__).parent / "rerun")
COMMITTED_BLUEPRINT = REPO / "layouts" / "optimization.rbl"
B, ITERS = 6, 4

LAYOUT = Layout.from_dict(
    {
        "name": "two tasks",
        "task": [
            {"name": "a", "start": [0.10, 0.40], "target": [0.00, 0.30]},
            {"name": "b", "start": [-0.10, 0.36], "target": [-0.04, 0.26]},
        ],
    }
)


@pytest.fixture(autouse=True)
def strict_rerun():
    rr.set_strict_mode(True)
    yield
    rr.set_strict_mode(False)


@pytest.fixture(scope="module")
def problem() -> Problem:
    return Problem.from_layout(LAYOUT)


@pytest.fixture(scope="module")
def model() -> ToolNet:
    torch.manual_seed(0)
    return ToolNet()


class Tee:
    """Calls the recorder and keeps a copy of every state (the optimiser's arrays are its own)."""

    def __init__(self, recorder: RunRecorder, stop_at: int | None = None) -> None:
        self.recorder, self.stop_at = recorder, stop_at
        self.states: list[IterationState] = []

    def __call__(self, state: IterationState) -> bool:
        self.recorder(state)
        self.states.append(copy.deepcopy(state))
        return self.stop_at is not None and state.iteration >= self.stop_at


def run(model, problem, recorder, iters=ITERS, batch=B, stop_at=None, seed=0):
    tee = Tee(recorder, stop_at)
    cfg = OptimizeConfig(mode="both", variant="paper", batch=batch, iters=iters, seed=seed)
    sol = optimize(model, problem, cfg, callback=tee)
    return sol, tee.states


def recorder_for(problem: Problem, path=None, **kw) -> RunRecorder:
    return RunRecorder(LAYOUT, path, task_images=problem.images, **kw)


# --- reading helpers ----------------------------------------------------------------------------
def table(path: Path, entity: str):
    store = RrdReader(path).stream().collect()
    return store.reader(index="iteration", contents=entity).to_arrow_table()


def static_column(path: Path, entity: str, column: str) -> list:
    for chunk in RrdReader(path).stream().to_chunks():
        if str(chunk.entity_path) == entity and chunk.is_static:
            batch = chunk.to_record_batch()
            if column in batch.schema.names:
                return batch.column(column).to_pylist()
    raise AssertionError(f"no static {entity} {column} in {path}")


def decode_images(buffers: list, formats: list) -> list[np.ndarray]:
    out = []
    for buf, fmt in zip(buffers, formats, strict=True):
        f = fmt[0]
        out.append(np.asarray(buf[0], dtype=np.uint8).reshape(f["height"], f["width"]))
    return out


def images_of(path: Path, entity: str, archetype: str) -> tuple[list[int], list[np.ndarray]]:
    t = table(path, entity)
    return t.column("iteration").to_pylist(), decode_images(
        t.column(f"{entity}:{archetype}:buffer").to_pylist(),
        t.column(f"{entity}:{archetype}:format").to_pylist(),
    )


def event_table(path: Path):
    # Indexed by log_time: several events can share an iteration (the iteration index keeps one).
    store = RrdReader(path).stream().collect()
    return store.reader(index="log_time", contents="/events").to_arrow_table()


def events(path: Path) -> list[str]:
    return [row[0] for row in event_table(path).column("/events:TextLog:text").to_pylist()]


def tile(mosaic, i: int, cols: int, size: int = 64, gap: int = 1, row_gap: int = 1) -> np.ndarray:
    r, c = divmod(i, cols)
    y, x = gap + r * (size + row_gap), gap + c * (size + gap)
    return mosaic[y : y + size, x : x + size]


# --- a whole run --------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def recorded(tmp_path_factory, model, problem):
    path = tmp_path_factory.mktemp("rec") / "run.rrd"
    with recorder_for(problem, path, top_k=4, meta={"mode": "both", "batch": B}) as rec:
        sol, states = run(model, problem, rec)
    return path, sol, states, rec


def test_one_row_per_iteration_for_the_best_tool_and_the_losses(recorded):
    path, sol, states, _ = recorded
    iterations = list(range(ITERS + 1))
    assert [s.iteration for s in states] == iterations

    its, tools = images_of(path, blueprint.BEST_TOOL, "SegmentationImage")
    assert its == iterations
    for state, img in zip(states, tools, strict=True):
        np.testing.assert_array_equal(img, state.best.tool)
    np.testing.assert_array_equal(tools[-1], sol.tool)

    loss = table(path, blueprint.LOSS)
    assert loss.column("iteration").to_pylist() == iterations
    data = table(path, blueprint.LOSS_DATA)
    best_l = [r[0] for r in data.column(f"{blueprint.LOSS_DATA}:{blueprint.LOSS_BEST}").to_pylist()]
    np.testing.assert_allclose(best_l, [s.best.loss for s in states], rtol=1e-6)
    assert best_l[-1] == pytest.approx(sol.loss, rel=1e-6)
    assert all(b <= a + 1e-12 for a, b in itertools.pairwise(best_l))
    # drawn: log10 of the best so far, the batch's best, median and worst
    drawn = loss.column(f"{blueprint.LOSS}:Scalars:scalars").to_pylist()
    for state, row in zip(states, drawn, strict=True):
        expected = [state.best.loss, *np.quantile(state.losses, [0.0, 0.5, 1.0])]
        np.testing.assert_allclose(row, np.log10(expected), rtol=1e-6)
    # the loss view draws those four lines and nothing else: no other numbers in its entity
    drawable = [c for c in loss.column_names if c.startswith(blueprint.LOSS + ":")]
    assert all(":Scalars:" in c or ":SeriesLines:" in c for c in drawable), drawable


def test_losses_of_all_candidates_are_one_row_of_b_values(recorded):
    path, _, states, _ = recorded
    t = table(path, blueprint.LOSS_DATA)
    assert t.column("iteration").to_pylist() == list(range(ITERS + 1))
    rows = t.column(f"{blueprint.LOSS_DATA}:{blueprint.LOSS_CANDIDATES}").to_pylist()
    assert all(len(r) == B for r in rows)
    np.testing.assert_allclose(rows, [s.losses for s in states], rtol=1e-6)
    # ... and not one entity per candidate
    entities = {str(c.entity_path) for c in RrdReader(path).stream().to_chunks()}
    assert not [e for e in entities if e.startswith(blueprint.LOSS + "/")]


def test_top_k_candidates_are_the_batch_best_distinct_ones(recorded):
    """One image per iteration: the best so far, then the studio's rule
    (`optimize.shown.distinct_best`), each tile labelled with its rank in the batch and its loss."""
    path, _, states, _ = recorded
    its, mosaics = images_of(path, blueprint.TOOLS, "Image")
    assert its == list(range(ITERS + 1))
    rows = table(path, blueprint.TOOLS).column(f"{blueprint.TOOLS}:Boxes2D:labels").to_pylist()
    for state, mosaic, row in zip(states, mosaics, rows, strict=True):
        shown = distinct_best(state.tools, state.losses, 4)
        cols = grid_columns(len(shown) + 1)
        rank = np.argsort(loss_order(state.losses))
        tiles = [state.best.tool] + [state.tools[i] for i in shown]
        for n, tool in enumerate(tiles):
            np.testing.assert_array_equal(tile(mosaic, n, cols, row_gap=14), (tool > 0) * 255)
        assert row == [f"best {state.best.loss:.3g}"] + [
            f"#{rank[i] + 1} {state.losses[i]:.3g}" for i in shown
        ]
    assert rows[0][1].startswith("#1 ")
    assert [grid_columns(k) for k in (1, 4, 8, 16)] == [1, 4, 4, 6]


def test_top_k_skips_near_copies_of_a_better_candidate(tmp_path, problem):
    """A wire one pixel over from the best (an IoU near 0: plain rank order showed it second)
    is skipped for the next distinct wire, whose label keeps its batch rank."""
    tools = np.stack([BENT, MOVED, OTHER, THIRD])
    losses = np.array([0.1, 0.2, 0.3, 0.4])
    u = np.zeros((4, len(LAYOUT.tasks), 4))
    pred = np.zeros((4, len(LAYOUT.tasks), 64, 64), np.float32)
    best = Best(0.1, 0, 0, BENT, u[0], pred[0])
    path = tmp_path / "near.rrd"
    with recorder_for(problem, path, top_k=2) as rec:
        rec(IterationState(0, 1, tools, u, losses, pred, best, ("a", "b")))
    _, (mosaic,) = images_of(path, blueprint.TOOLS, "Image")
    for n, tool in enumerate((BENT, BENT, OTHER)):  # the best so far, then the top 2
        np.testing.assert_array_equal(tile(mosaic, n, grid_columns(3), row_gap=14), tool * 255)
    labels = table(path, blueprint.TOOLS)
    assert labels.column(f"{blueprint.TOOLS}:Boxes2D:labels").to_pylist() == [
        ["best 0.1", "#1 0.1", "#3 0.3"]
    ]


def test_the_rounds_of_a_closed_loop_are_drawn_as_rounds(tmp_path, problem):
    """Iterations number on across rounds; at each round's first iteration the loss lines
    change colour (the viewer breaks a line there) and an event says where the round starts."""
    tools = np.stack([BENT, OTHER])
    u = np.zeros((2, len(LAYOUT.tasks), 4))
    pred = np.zeros((2, len(LAYOUT.tasks), 64, 64), np.float32)
    path = tmp_path / "rounds.rrd"
    with recorder_for(problem, path, top_k=1) as rec:
        for it, r in ((0, 0), (1, 0), (2, 1), (3, 1), (4, 2)):
            best = Best(0.5 / (it % 2 + 1), it, 0, BENT, u[0], pred[0])
            rec(IterationState(it, 4, tools, u, np.array([0.5, 0.9]), pred, best, ("a", "b"), r))
    loss = table(path, blueprint.LOSS)
    colours = loss.column(f"{blueprint.LOSS}:SeriesLines:colors").to_pylist()
    assert [i for i, c in enumerate(colours) if c is not None] == [0, 2, 4]
    assert colours[0] != colours[2] and colours[0] == colours[4]
    data = table(path, blueprint.LOSS_DATA)
    assert data.column(f"{blueprint.LOSS_DATA}:{blueprint.LOSS_ROUND}").to_pylist() == [
        [0],
        [0],
        [1],
        [1],
        [2],
    ]
    assert [e for e in events(path) if e.startswith("round")] == [
        "round 2: starts at iteration 2",
        "round 3: starts at iteration 4",
    ]


def test_task_images_predictions_and_the_arm_on_the_table(recorded, problem):
    path, _, states, _ = recorded
    # one image per iteration, a row per task: s_current | the best's prediction | s_target
    its, mosaics = images_of(path, blueprint.TASKS, "Image")
    assert its == list(range(ITERS + 1))
    images = problem.images
    for k in range(2):
        predicted = (np.clip(states[-1].best.prediction[k], 0, 1) * 255).astype(np.uint8)
        for n, img in enumerate(
            ((images.s_current[k] > 0) * 255, predicted, (images.s_target[k] > 0) * 255)
        ):
            np.testing.assert_array_equal(tile(mosaics[-1], 3 * k + n, 3, row_gap=14), img)

    theta = table(path, blueprint.BEST_THETA)
    last = theta.column(f"{blueprint.BEST_THETA}:Scalars:scalars").to_pylist()[-1]
    np.testing.assert_allclose(last, np.degrees(states[-1].best.u).reshape(-1), rtol=1e-5)

    entity = blueprint.TABLE_BEST
    strips = table(path, entity).column(f"{entity}:LineStrips3D:strips").to_pylist()[-1]
    u = states[-1].best.u
    assert len(strips) == 3 * len(u)  # per task: the arm at θ_start, at θ_end, the tip's path
    for k, strip in enumerate(strips[: len(u)]):  # base, elbow, tip at θ_start
        np.testing.assert_allclose(
            np.asarray(strip)[:, :2], joint_positions(LAYOUT.rig, u[k, :2]), atol=1e-6
        )


def test_events_and_static_settings(recorded):
    path, sol, _, rec = recorded
    texts = events(path)
    assert texts[0].startswith("start: layout 'two tasks', tasks a, b; mode=both")
    assert texts[-1].startswith(f"finish: best L={sol.loss:.6g}")
    run_doc = static_column(path, f"{blueprint.CONFIG}/run", "TextDocument:text")[0][0]
    assert "- **tasks**: a, b\n- **mode**: both\n- **batch**: 6" in run_doc
    rig_doc = static_column(path, f"{blueprint.CONFIG}/rig", "TextDocument:text")[0][0]
    assert '"link_lengths"' in rig_doc
    assert [e.recording_id for e in RrdReader(path).recordings()] == [rec.recording_id]


def test_the_default_blueprint_is_the_committed_layout(recorded):
    path = recorded[0]
    assert COMMITTED_BLUEPRINT.exists(), "run: python -m toolstudio.record.blueprint"
    embedded = blueprint.blueprint_contents(path)
    assert embedded == blueprint.blueprint_contents(COMMITTED_BLUEPRINT)
    assert embedded["application_id"] == blueprint.APPLICATION_ID
    assert {e.application_id for e in RrdReader(path).recordings()} == {blueprint.APPLICATION_ID}
    origins = [
        v["ViewBlueprint:space_origin"][0][0]
        for v in embedded["entities"].values()
        if "ViewBlueprint:space_origin" in v
    ]
    assert set(origins) == {
        blueprint.TABLE,
        blueprint.LOSS,
        blueprint.TOOLS,
        blueprint.TASKS,
        blueprint.EVENTS,
    }


def test_the_file_holds_few_large_chunks_for_the_web_viewer(recorded):
    """Compacted at close: one chunk per entity, not one per entity and iteration (the web
    viewer ingests ≈10 ms of messages per frame, so ≈770 one-row chunks took minutes), and few
    entities and layout parts: 73 messages (37 data, 36 layout) before, ≤ 45 now."""
    reader = RrdReader(recorded[0])
    chunks = list(reader.stream().to_chunks())
    best_tool = [c for c in chunks if str(c.entity_path) == blueprint.BEST_TOOL]
    assert len(best_tool) == 1 and best_tool[0].num_rows == ITERS + 1
    layout = list(reader.stream(store=reader.blueprints()[0]).to_chunks())
    assert len(layout) <= 20, [str(c.entity_path) for c in layout]
    assert len(chunks) + len(layout) <= 45, sorted(str(c.entity_path) for c in chunks)
    temporal = {str(c.entity_path) for c in chunks if not c.is_static}
    assert temporal <= {
        blueprint.LOSS,
        blueprint.LOSS_DATA,
        blueprint.TOOLS,
        blueprint.TASKS,
        blueprint.TABLE_BEST,
        blueprint.BEST_TOOL,
        blueprint.BEST_THETA,
        blueprint.EVENTS,
    }


def test_rerun_cli_verifies_the_files(recorded):
    for f in (recorded[0], COMMITTED_BLUEPRINT):
        out = subprocess.run([RERUN, "rrd", "verify", str(f)], capture_output=True, text=True)
        assert out.returncode == 0, out.stderr


def test_regenerating_the_layout_matches_the_committed_file(tmp_path):
    fresh = blueprint.write_blueprint(tmp_path / "optimization.rbl")
    assert blueprint.blueprint_contents(fresh) == blueprint.blueprint_contents(
        COMMITTED_BLUEPRINT
    ), "layouts/optimization.rbl is out of date: python -m toolstudio.record.blueprint"
    assert blueprint.main(["--check", str(COMMITTED_BLUEPRINT)]) == 0
    assert blueprint.main(["--check", str(tmp_path / "missing.rbl")]) == 1


# --- lifetimes, names, cancel, errors -----------------------------------------------------------
def test_two_runs_write_two_recordings(tmp_path, model, problem):
    paths, ids = [], []
    for seed in (1, 2):
        with recorder_for(problem, directory=tmp_path) as rec:
            run(model, problem, rec, iters=1, batch=2, seed=seed)
        paths.append(rec.path)
        ids.append(rec.recording_id)
    assert paths[0] != paths[1] and ids[0] != ids[1]
    for p in paths:  # <time>-<layout>.rrd, -2 when a second run starts within the same second
        assert p.parent == tmp_path and re.fullmatch(r"\d{8}-\d{6}-two-tasks(-\d+)?\.rrd", p.name)
        assert not p.stat().st_mode & 0o111  # data, not a program
    for p, rid in zip(paths, ids, strict=True):
        assert [e.recording_id for e in RrdReader(p).recordings()] == [rid]
        assert table(p, blueprint.LOSS).num_rows == 2


def test_a_cancelled_run_says_so(tmp_path, model, problem):
    with RunRecorder(LAYOUT, tmp_path / "c.rrd") as rec:  # task images rendered by the recorder
        sol, states = run(model, problem, rec, iters=5, batch=2, stop_at=2)
    assert sol.cancelled and states[-1].iteration == 2
    assert table(rec.path, blueprint.BEST_TOOL).num_rows == 3
    assert events(rec.path)[-1].startswith("cancel: stopped at iteration 2 of 5")
    _, mosaics = images_of(rec.path, blueprint.TASKS, "Image")  # task b's s_target, rendered
    expected = (problem.images.s_target[1] > 0) * 255
    np.testing.assert_array_equal(tile(mosaics[-1], 5, 3, row_gap=14), expected)


def test_a_run_known_complete_is_finished_not_cancelled(tmp_path, model, problem):
    """A closed loop that succeeds in round 1 ends short of the rounds' iteration count."""
    with RunRecorder(LAYOUT, tmp_path / "c.rrd") as rec:
        run(model, problem, rec, iters=5, batch=2, stop_at=2)
        rec.finished(complete=True)
    assert events(rec.path)[-1].startswith("finish: best L=")
    assert events(rec.path)[-1].endswith("after 2 iterations (the closed loop succeeded early)")


def test_a_failed_run_keeps_its_recording(tmp_path, model, problem):
    def boom(state: IterationState) -> None:
        rec(state)
        if state.iteration == 1:
            raise RuntimeError("model exploded")

    with pytest.raises(RuntimeError), recorder_for(problem, tmp_path / "f.rrd") as rec:
        optimize(model, problem, OptimizeConfig(variant="paper", batch=2, iters=3), callback=boom)
    assert table(rec.path, blueprint.BEST_TOOL).num_rows == 2
    assert events(rec.path)[-1] == "error: the run failed: RuntimeError: model exploded"
    with pytest.raises(RecordingError, match="already closed"):
        rec(IterationState(0, 0, np.zeros((1, 64, 64), np.uint8), None, None, None, None))


def test_bad_arguments_are_refused_with_the_fix(tmp_path, problem):
    with pytest.raises(RecordingError, match="top_k must be ≥ 1"):
        recorder_for(problem, tmp_path / "x.rrd", top_k=0)
    with pytest.raises(RecordingError, match=r"expected \(2, 64, 64\).*got \(1, 64, 64\)"):
        RunRecorder(LAYOUT, tmp_path / "y.rrd", task_images=(np.zeros((1, 64, 64)),) * 2)
    with pytest.raises(RecordingError, match="k ≥ 1"):
        tile_images(np.zeros((0, 4, 4)))


def test_an_unreachable_task_is_flagged_at_the_start(tmp_path, problem):
    """The run service's one reach screen says so in the recording, whoever started the run."""
    from toolstudio.run import run_layout

    far = Layout.from_dict(
        {"name": "far", "task": [{"name": "a", "start": [0.10, 0.40], "target": [0.00, 0.28]}]}
    )
    recorders: list[RunRecorder] = []

    def recorder(images) -> RunRecorder:
        recorders.append(RunRecorder(far, tmp_path / "far.rrd", task_images=images))
        return recorders[0]

    run_layout(far, recorder=recorder)
    texts = events(recorders[0].path)
    assert texts[0].startswith("start: layout 'far'")
    assert re.match(r"task 'a' .*reach.*radial carry", texts[1]), texts[1]
    assert texts[2].startswith("verdict: out_of_reach")
    levels = event_table(recorders[0].path).column("/events:TextLog:level").to_pylist()
    assert [lv[0] for lv in levels[:3]] == ["INFO", "WARN", "WARN"]


def native_threads() -> int:
    """Threads of this process as the OS counts them (Rerun's are native: `threading` misses them)."""
    return len(os.listdir("/proc/self/task"))


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="needs Linux /proc")
def test_recorded_runs_release_their_threads(tmp_path, model, problem):
    # One run first: whatever a process starts once (torch's pools, Rerun's runtime) is no leak.
    with recorder_for(problem, tmp_path / "warm.rrd") as rec:
        run(model, problem, rec, iters=1, batch=2)
    start = native_threads()
    paths, open_counts = [], []
    for i in range(10):
        with recorder_for(problem, tmp_path / f"{i}.rrd") as rec:
            run(model, problem, rec, iters=1, batch=2, seed=i)
            open_counts.append(native_threads())
        paths.append(rec.path)
        assert native_threads() == start, f"run {i} left {native_threads() - start} threads"
    assert min(open_counts) > start  # an open recording does own threads: the check can fail
    for p in paths:  # ... and every closed file is complete
        assert table(p, blueprint.BEST_TOOL).num_rows == 2
        assert events(p)[-1].startswith("finish: best L=")


def test_a_refused_recorder_keeps_no_threads(tmp_path, problem):
    start = native_threads()
    with pytest.raises(RecordingError, match="expected"):
        RunRecorder(LAYOUT, tmp_path / "bad.rrd", task_images=(np.zeros((1, 64, 64)),) * 2)
    assert native_threads() == start


def test_finish_verdicts_are_the_last_event(tmp_path, problem):
    for verdict, message, expected in (
        ("finished", "L = 0.1", "finish: L = 0.1"),
        ("cancelled", "stopped from the panel", "cancel: stopped from the panel (before"),
        ("failed", "ValueError: bad model", "error: the run failed: ValueError: bad model"),
    ):
        with recorder_for(problem, tmp_path / f"{verdict}.rrd") as rec:
            rec.finish(verdict, message)
            rec.finish("finished", "a second verdict is ignored")
        assert events(rec.path)[-1].startswith(expected)
        assert len(events(rec.path)) == 2  # start + the verdict
    with (
        pytest.raises(RecordingError, match="ending must be one of"),
        recorder_for(problem, tmp_path / "x.rrd") as rec,
    ):
        rec.finish("succeeded")  # type: ignore[arg-type]


def test_rerun_off_writes_nothing(tmp_path, monkeypatch, model, problem):
    monkeypatch.setenv("RERUN", "off")
    rec = recorder_for(problem, directory=tmp_path / "off")
    run(model, problem, rec, iters=1, batch=2)
    rec.close()
    assert not rec.enabled and rec.iterations_logged == 0
    assert not rec.path.exists()


def test_tool_pixels_follow_the_arm():
    rig = LAYOUT.rig
    tool = np.zeros((64, 64), np.uint8)
    tool[-1, 32] = 1  # the pixel just above the mount
    for theta in ([0.0, 0.0], [0.5, -0.3]):
        tip = joint_positions(rig, theta)[-1]
        (pt,) = tool_points_on_table(rig, tool, theta)
        assert np.linalg.norm(pt - tip) < 0.005  # within one 4.7 mm pixel of the tip


# --- the web viewer -----------------------------------------------------------------------------
def test_web_viewer_serves_and_receives_the_run(tmp_path, model, problem):
    viewer = serve_web(grpc_port=0, web_port=0)
    assert serve_web() is viewer  # once per process
    html = urllib.request.urlopen(viewer.url.split("?")[0], timeout=10).read()
    assert b"<html" in html.lower() and QUIET_CONSOLE in html  # Rerun's page, quieted

    with recorder_for(problem, tmp_path / "w.rrd", web=viewer) as rec:
        run(model, problem, rec, iters=2, batch=2)
    assert rec.url == viewer.url and table(rec.path, blueprint.BEST_TOOL).num_rows == 3

    # What a browser would get: download the proxy's live stream with the rerun CLI.
    out_dir = tmp_path / "dl"
    proc = subprocess.Popen(
        [RERUN, "download", viewer.grpc_url, "-o", str(out_dir)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        rows = 0
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and rows < 3:
            time.sleep(0.5)
            for f in out_dir.glob("*.rrd"):
                try:
                    with warnings.catch_warnings():  # a live download has no footer yet
                        warnings.simplefilter("ignore")
                        reader = RrdReader(f)
                    store = [e for e in reader.recordings() if e.recording_id == rec.recording_id]
                    if store:
                        chunks = reader.stream(store=store[0]).collect()
                        rows = (
                            chunks.reader(index="iteration", contents=blueprint.BEST_TOOL)
                            .to_arrow_table()
                            .num_rows
                        )
                except Exception:  # the file is still being written
                    continue
    finally:
        proc.terminate()
        proc.wait(timeout=10)
    assert rows == 3
