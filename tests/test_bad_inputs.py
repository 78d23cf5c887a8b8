"""Every bad input of the catalogue (tests/bad_inputs.py): one line, exit 2, nothing touched.

The real CLI entry point runs in this process (the same `main` the console script calls) on
real files: a dataset collected on the pymunk rig, a result directory as `optimize` writes it,
the shipped model. A traceback escaping `main` fails the test with that traceback.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from bad_inputs import BAD_INPUTS, BadInput, Place, build_shared, run_cli, snapshot
from fabricate_fixtures import KNOWN

from toolstudio.checkpoint import shipped_model_path
from toolstudio.cli import main
from toolstudio.config import DEFAULT_RIG
from toolstudio.wire import Wire, rasterize


@pytest.fixture(scope="module")
def shared(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    return build_shared(tmp_path_factory.mktemp("shared"))


@pytest.mark.parametrize("case", BAD_INPUTS, ids=[c.id for c in BAD_INPUTS])
def test_bad_input_is_one_line_exit_2_and_touches_nothing(
    case: BadInput, shared: dict[str, Path], tmp_path: Path, monkeypatch, capsys
) -> None:
    place = Place(
        tmp_path / "work",
        shared["dataset"],
        shared["truncated"],
        shared["result"],
        shipped_model_path(),
    )
    place.dir.mkdir()
    monkeypatch.chdir(place.dir)
    argv = case.argv(place)
    capsys.readouterr()
    before = snapshot(tmp_path, shared["root"])
    code = run_cli(argv)
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert code == 2, f"exit {code}, stderr: {err}"
    assert len(lines) == 1, f"expected one line, got {len(lines)}:\n{err}"
    assert lines[0].startswith("toolstudio"), lines[0]
    assert "Traceback" not in err
    assert case.mentions in lines[0], f"{case.mentions!r} not named in: {lines[0]}"
    if case.absent is not None:
        assert case.absent not in lines[0]
    assert snapshot(tmp_path, shared["root"]) == before, "a refused input changed files"


def test_the_catalogue_covers_every_command() -> None:
    from toolstudio.cli import COMMANDS

    names = sorted(COMMANDS, key=len, reverse=True)  # "export-dataset-…" is export-dataset's
    covered = {
        next((n for n in names if c.id.startswith(f"{n}-")), c.id.split("-")[0]) for c in BAD_INPUTS
    }
    missing = {name for name in COMMANDS if name not in covered} - {"optimize"}
    assert not missing, f"no bad input for {missing}"
    assert len(BAD_INPUTS) >= 70
    assert len({c.id for c in BAD_INPUTS}) == len(BAD_INPUTS)


def test_a_truncated_dataset_trains_when_accepted(shared, tmp_path: Path, capsys) -> None:
    out = tmp_path / "m.pt"
    argv = ["train", "--data", str(shared["truncated"]), "--out", str(out), "--epochs", "1"]
    code = main([*argv, "--batch", "8", "--quiet", "--accept-truncated", "--device", "cpu"])
    err = capsys.readouterr().err
    assert code == 0 and out.is_file()
    assert "Traceback" not in err
    assert "warning:" in err and "truncated" in err  # said once, as one line


def test_a_red_stroke_from_the_mount_is_a_tool(tmp_path: Path) -> None:
    import cv2

    from toolstudio.wire import read_tool_image

    wire = rasterize(Wire(KNOWN["hook"][0]), DEFAULT_RIG)
    rgb = np.zeros((*wire.shape, 3), np.uint8)
    rgb[wire > 0] = (0, 0, 255)  # BGR red
    cv2.imwrite(str(tmp_path / "red.png"), rgb)
    np.testing.assert_array_equal(read_tool_image(tmp_path / "red.png", DEFAULT_RIG), wire)
    grey = (wire * 140).astype(np.uint8)  # grey ≥ 128 is wire, by the stated threshold
    cv2.imwrite(str(tmp_path / "grey.png"), grey)
    np.testing.assert_array_equal(read_tool_image(tmp_path / "grey.png", DEFAULT_RIG), wire)
    cv2.imwrite(str(tmp_path / "dim.png"), (wire * 120).astype(np.uint8))
    with pytest.raises(Exception, match="all black"):
        read_tool_image(tmp_path / "dim.png", DEFAULT_RIG)
