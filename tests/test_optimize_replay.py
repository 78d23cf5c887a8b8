"""`toolstudio optimize` as a user runs it: a run's settings.toml replays it, a terminal shows a bar.

The runs are real (the shipped Tool-Net, the pymunk simulator checking the answer) with a
handful of candidates and iterations, so each takes about a second. The bar is looked for
where a person sees it: the console script on a pseudo-terminal.
"""

from __future__ import annotations

import fcntl
import json
import os
import pty
import re
import struct
import subprocess
import sys
import termios
import tomllib
from pathlib import Path

import pytest

from toolstudio.checkpoint import shipped_model_path
from toolstudio.cli import main

REPO = Path(__file__).resolve().parent.parent
LAYOUT = REPO / "layouts" / "push-lateral.toml"
QUICK = ["--batch", "4", "--iters", "3", "--verify", "1", "--rounds", "2", "--device", "cpu"]


pytestmark = pytest.mark.skipif(not shipped_model_path().exists(), reason="no shipped model")


def _answer(directory: Path) -> dict:
    doc = json.loads((directory / "result.json").read_text())
    return {k: doc[k] for k in ("verdict", "loss", "tasks", "mode", "variant", "batch", "iters")}


def test_settings_toml_replays_the_run_into_its_own_directory_or_another(
    tmp_path: Path, capsys
) -> None:
    first = tmp_path / "first"
    argv = ["optimize", str(LAYOUT), *QUICK, "--seed", "0"]
    assert main([*argv, "--out", str(first), "--allow-failure", "--quiet"]) == 0
    settings = first / "settings.toml"
    recorded = tomllib.loads(settings.read_text())
    assert (
        recorded["seed"] == 0
        and recorded["batch"] == 4
        and recorded["rounds"] == 2
        and recorded["layout"] == str(LAYOUT)
    )
    assert "force" not in recorded and "quiet" not in recorded  # how it ran, not what it is
    answer = _answer(first)

    # Into another directory: the same answer, and settings that differ only in --out.
    second = tmp_path / "second"
    assert main(["optimize", "--config", str(settings), "--out", str(second), "--quiet"]) == 0
    assert _answer(second) == answer
    assert tomllib.loads((second / "settings.toml").read_text()) == recorded | {"out": str(second)}

    # Into its own directory: refused without --force (one line, nothing touched) ...
    before = {p.name: p.read_bytes() for p in first.iterdir()}
    capsys.readouterr()
    assert main(["optimize", "--config", str(settings), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--force" in err
    assert {p.name: p.read_bytes() for p in first.iterdir()} == before
    # ... and with it, the directory is replaced whole by the same answer and the same settings.
    assert main(["optimize", "--config", str(settings), "--force", "--quiet"]) == 0
    assert _answer(first) == answer
    assert tomllib.loads(settings.read_text()) == recorded
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary left


def test_a_flag_beats_the_recorded_setting(tmp_path: Path) -> None:
    first = tmp_path / "a"
    argv = ["optimize", str(LAYOUT), *QUICK, "--allow-failure"]
    assert main([*argv, "--out", str(first), "--quiet"]) == 0
    other = tmp_path / "b"
    config = ["--config", str(first / "settings.toml"), "--out", str(other), "--quiet"]
    assert main(["optimize", *config, "--iters", "1", "--rounds", "1"]) == 0
    doc = json.loads((other / "result.json").read_text())
    assert doc["iters"] == 1 and doc["extra"]["stats"].get("loop") is None
    assert tomllib.loads((other / "settings.toml").read_text())["iters"] == 1


def _on_a_terminal(argv: list[str], cwd: Path) -> tuple[int, str]:
    """The console script with stdout and stderr on a 120-column pseudo-terminal."""
    exe = Path(sys.executable).with_name("toolstudio")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "toolstudio.cli"]
    leader, follower = pty.openpty()
    fcntl.ioctl(follower, termios.TIOCSWINSZ, struct.pack("HHHH", 30, 120, 0, 0))
    env = os.environ | {"PYTHONPATH": os.pathsep.join(sys.path)}
    proc = subprocess.Popen(
        [*cmd, *argv], stdin=follower, stdout=follower, stderr=follower, cwd=cwd, env=env
    )
    os.close(follower)
    seen = b""
    while True:
        try:
            chunk = os.read(leader, 65536)
        except OSError:  # the process closed its end
            break
        if not chunk:
            break
        seen += chunk
    os.close(leader)
    return proc.wait(timeout=120), seen.decode(errors="replace")


def test_a_terminal_shows_the_iterations_on_a_bar_and_quiet_or_a_log_does_not(
    tmp_path: Path, capsys
) -> None:
    argv = ["optimize", str(LAYOUT), *QUICK, "--allow-failure"]
    code, seen = _on_a_terminal([*argv, "--out", "bar"], tmp_path)
    assert code == 0, seen
    # 4 iterations (0 = the start) in each of 2 rounds; the bar ends full and names the best L.
    assert "optimize:" in seen and "/8 [" in seen and "best L" in seen
    assert "8/8 [" in seen
    assert "verdict:" in seen  # the report after the bar

    code, seen = _on_a_terminal([*argv, "--out", "quiet", "--quiet"], tmp_path)
    assert code == 0 and "verdict:" in seen and "optimize:" not in seen and "it/s" not in seen

    capsys.readouterr()
    assert main([*argv, "--out", str(tmp_path / "log")]) == 0  # stderr is not a terminal here
    out = capsys.readouterr()
    assert "it/s" not in out.err and "\r" not in out.err and "verdict:" in out.out


def test_a_script_shows_each_optimize_step_on_a_bar(tmp_path: Path) -> None:
    script = tmp_path / "s.toml"
    script.write_text(
        f'[studio]\nlayout = "{LAYOUT}"\nrecord = false\n'
        '[[step]]\naction = "settings"\nbatch = 4\niterations = 3\n'
        '[[step]]\naction = "optimize"\n'
    )
    argv = ["script", str(script), "--recordings", "rec", "--allow-failure"]
    code, seen = _on_a_terminal(argv, tmp_path)
    assert code == 0, seen
    full = re.findall(r"optimize: 100%\|[^|]*\| (\d+)/(\d+) \[", seen)
    assert full and full[-1][0] == full[-1][1]  # the bar ends full, then the step's JSON line
    assert '"action": "optimize"' in seen.split("optimize: 100%")[-1]
