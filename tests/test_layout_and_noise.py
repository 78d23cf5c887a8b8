"""Layouts refuse what cannot be optimised; Algorithm 1 adds and removes the documented pixels."""

from __future__ import annotations

import numpy as np
import pytest

from toolstudio.layout import Layout, LayoutError, slug
from toolstudio.noise import add_noise_to_tool, count_adjacent_white


def write(tmp_path, text: str):
    p = tmp_path / "l.toml"
    p.write_text(text)
    return p


def test_layout_loads_tasks(tmp_path) -> None:
    layout = Layout.load(
        write(
            tmp_path, 'name = "x"\n[[task]]\nname = "a"\nstart = [0.1, 0.4]\ntarget = [0.0, 0.28]\n'
        )
    )
    assert layout.name == "x" and layout.tasks[0].target == (0.0, 0.28)
    again = Layout.load(write(tmp_path, layout.to_toml()))
    assert again.tasks == layout.tasks


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('name = "x"\n', "no \\[\\[task\\]\\]"),
        (
            '[[task]]\nstart = [0.1, 0.4]\ntarget = [0.0, 0.28]\ncolour = "red"\n',
            "unknown key.*colour",
        ),
        ("[[task]]\nstart = [0.1, 0.4]\n", "missing 'target"),
        ("[[task]]\nstart = [0.4, 0.4]\ntarget = [0.0, 0.28]\n", "outside the workspace"),
        ("[[task]]\nstart = [0.0, 0.10]\ntarget = [0.0, 0.4]\n", "overlaps the arm"),
        ("[[task]]\nstart = [0.1, 0.4\n", "not valid TOML"),
    ],
)
def test_bad_layouts_are_refused_with_the_fix(tmp_path, text: str, message: str) -> None:
    with pytest.raises(LayoutError, match=message):
        Layout.load(write(tmp_path, text))


def line_tool() -> np.ndarray:
    t = np.zeros((64, 64), np.uint8)
    t[20:60, 32] = 1
    return t


def test_a_name_becomes_one_file_name_part_everywhere(tmp_path) -> None:
    """The studio's run directory, the recording and the evaluation's folders share `slug`."""
    from toolstudio.record.paths import default_recording_path
    from toolstudio.studio.runs import run_stem

    assert slug("push far: über/..") == "push-far-ber"
    assert slug("toolstudio:all") == "toolstudio-all" and slug("v1.2_a-b") == "v1.2_a-b"
    assert slug("..") == slug("") == "layout"
    assert run_stem("a: b").endswith("-a-b")  # the run directory's stem is the recording's
    assert default_recording_path("a: b", tmp_path).stem.endswith("-a-b")


def test_noise_adds_only_pixels_touching_the_original_tool_and_removes_only_its_pixels() -> None:
    t = line_tool()
    rng = np.random.default_rng(0)
    for _ in range(20):
        noisy = add_noise_to_tool(t, rng, c_add=30, c_del=30)
        added = (noisy == 1) & (t == 0)
        removed = (noisy == 0) & (t == 1)
        assert added.any() and removed.any()
        assert np.all(count_adjacent_white(t)[added] > 0)
        # with replacement, as written: at most C_add / C_del pixels change
        assert added.sum() <= 30 and removed.sum() <= 30


def test_noise_is_vectorised_and_safe_on_empty_tools() -> None:
    batch = np.stack([line_tool(), np.zeros((64, 64), np.uint8)])
    out = add_noise_to_tool(batch, np.random.default_rng(1), 5, 5)
    assert out.shape == batch.shape
    assert out[1].sum() == 0
    assert add_noise_to_tool(line_tool(), np.random.default_rng(1), 0, 0).sum() == line_tool().sum()
