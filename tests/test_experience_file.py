"""The experience file: executed moves written, read back and refused when they are not ours.

Real components: the pymunk rig executes the moves that are stored; nothing is synthesised
except the damaged files the refusals are about.
"""

from __future__ import annotations

import dataclasses
import io
import json
import zipfile
from pathlib import Path

import numpy as np
import pytest

from toolstudio.config import DEFAULT_RIG, ArmConfig
from toolstudio.execute import execute_task
from toolstudio.layout import Task
from toolstudio.optimize.experience import Experience
from toolstudio.optimize.experience_file import (
    ExecutedMove,
    ExperienceError,
    ExperienceFile,
    load,
)
from toolstudio.rig.base import MoveRecord
from toolstudio.wire import Wire, rasterize

PUSH = Task("a", (-0.08, 0.38), (0.08, 0.38))
BLADE = Wire(np.array([[0.0, 0.0], [0.0, 0.2]]))
HOOK = Wire(np.array([[0.0, 0.0], [0.0, 0.16], [0.05, 0.2]]))
SWEEP = (np.radians([35.0, 0.0]), np.radians([-10.0, 0.0]))


def executions(wire: Wire, trials: int = 2) -> list[ExecutedMove]:
    moves: list[MoveRecord] = []
    execute_task(DEFAULT_RIG, wire, *SWEEP, PUSH, trials=trials, on_move=moves.append)
    image = rasterize(wire, DEFAULT_RIG)
    return [ExecutedMove(image, m, PUSH.name) for m in moves]


@pytest.fixture(scope="module")
def moves() -> list[ExecutedMove]:
    return executions(BLADE) + executions(HOOK, trials=1)


@pytest.fixture
def written(tmp_path: Path, moves: list[ExecutedMove]) -> Path:
    path = tmp_path / "experience.npz"
    file = ExperienceFile.open(path, DEFAULT_RIG)
    assert file.append(moves[:2], {"layout": "first"}) == 2
    assert file.append(moves[2:], {"layout": "second"}) == 1
    return path


def test_append_and_reload_round_trip_the_moves_and_their_samples(
    written: Path, moves: list[ExecutedMove]
) -> None:
    back = ExperienceFile.open(written, DEFAULT_RIG)
    assert len(back) == 3 and [r["layout"] for r in back.runs] == ["first", "second"]
    for got, want in zip(back.moves, moves, strict=True):
        np.testing.assert_array_equal(got.tool, want.tool)
        np.testing.assert_array_equal(np.stack(got.record.thetas), np.stack(want.record.thetas))
        np.testing.assert_array_equal(np.stack(got.record.images), np.stack(want.record.images))
        np.testing.assert_array_equal(
            np.stack(got.record.positions), np.stack(want.record.positions)
        )
        assert got.record.events == want.record.events and got.task == "a"
    # the samples are the ones the closed loop derives from the same moves in RAM
    in_ram = Experience(seed=5)
    for m in moves:
        in_ram.add(m.tool, m.record)
    a, b = in_ram.arrays(), load(written, DEFAULT_RIG, seed=5).arrays()
    assert len(b) == len(a) > 0
    for name in ("s_initial", "target", "u", "tool_key", "tools", "changed"):
        np.testing.assert_array_equal(getattr(b, name), getattr(a, name), err_msg=name)
    # bit-packed and compressed: far below the raw frames (26 frames × 4 KB a move)
    assert written.stat().st_size < 3 * 26 * 64 * 64 / 8


def test_a_missing_file_is_an_empty_experience_and_nothing_is_written_for_nothing(
    tmp_path: Path,
) -> None:
    path = tmp_path / "new.npz"
    file = ExperienceFile.open(path, DEFAULT_RIG)
    assert len(file) == 0 and len(file.experience()) == 0
    assert file.append([]) == 0 and not path.exists()


def test_another_rigs_file_is_refused_by_name_and_field(written: Path) -> None:
    other = dataclasses.replace(DEFAULT_RIG, arm=ArmConfig(link_lengths=(0.16, 0.10)))
    before = written.read_bytes()
    with pytest.raises(ExperienceError) as exc:
        ExperienceFile.open(written, other)
    msg = str(exc.value)
    assert "\n" not in msg and str(written) in msg and "another rig" in msg
    assert "link_lengths" in msg
    assert written.read_bytes() == before  # refused, never rewritten


def _rewrite_header(path: Path, **changes: object) -> None:
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    header = json.loads(arrays["header"].tobytes()) | changes
    arrays["header"] = np.frombuffer(json.dumps(header).encode(), np.uint8)
    np.savez_compressed(path, **arrays)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    "damage, says",
    [
        (lambda p: _rewrite_header(p, version=2), "version 2"),
        (lambda p: _rewrite_header(p, schema="something-else"), "not an experience file"),
        (lambda p: p.write_bytes(p.read_bytes()[: len(p.read_bytes()) // 2]), "cannot be read"),
        (lambda p: p.write_text("hello\n"), "cannot be read"),
        (lambda p: _rewrite_header(p, moves=[]), "corrupt"),
    ],
    ids=["version", "schema", "truncated", "text", "inconsistent"],
)
def test_a_wrong_schema_or_a_corrupt_file_is_refused_in_one_line(
    written: Path, damage, says: str
) -> None:
    damage(written)
    with pytest.raises(ExperienceError) as exc:
        ExperienceFile.open(written, DEFAULT_RIG)
    msg = str(exc.value)
    assert says in msg and str(written) in msg and "\n" not in msg


def test_a_failed_append_leaves_the_old_file_and_no_temporary(
    written: Path, moves: list[ExecutedMove], monkeypatch
) -> None:
    before = written.read_bytes()
    file = ExperienceFile.open(written, DEFAULT_RIG)

    def full_disk(f: io.BufferedWriter, **arrays: object) -> None:
        f.write(b"PK\x03\x04 half an archive")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(np, "savez_compressed", full_disk)
    with pytest.raises(ExperienceError, match="No space left"):
        file.append(moves[:1])
    assert written.read_bytes() == before and len(file) == 3
    assert [p.name for p in written.parent.iterdir()] == [written.name]
    monkeypatch.undo()
    assert zipfile.is_zipfile(written) and len(ExperienceFile.open(written, DEFAULT_RIG)) == 3
