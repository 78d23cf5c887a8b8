"""The conventions every command shares: --version, defaults in --help, replayable settings,
schema versions in what the project writes, .rrd files that are data, not programs.

The console script runs in a subprocess where it matters (what a user types); the rest calls
the same `main` in this process on real files.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from toolstudio import __version__
from toolstudio.cli import COMMANDS, apply_config, build_parser, main
from toolstudio.console import progress_log
from toolstudio.data.collect import CollectConfig
from toolstudio.data.session import collect_dataset

REPO = Path(__file__).resolve().parent.parent
TINY = CollectConfig(C_changed=2, C_unchanged=1, C_seq=2, max_attempts=60)


def _command(name: str) -> argparse.ArgumentParser:
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return sub.choices[name]


def test_version_is_printed_by_the_console_script() -> None:
    exe = Path(sys.executable).with_name("toolstudio")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "toolstudio.cli"]
    done = subprocess.run([*cmd, "--version"], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == f"toolstudio {__version__}"


@pytest.mark.parametrize("name", list(COMMANDS))
def test_every_help_shows_the_defaults(name: str) -> None:
    # A command whose options all default to nothing (merge, hub, ...) has nothing to show.
    command = _command(name)
    text = " ".join(command.format_help().split())
    shown = [
        a
        for a in command._actions
        if a.option_strings
        and a.default is not None
        and a.default is not False
        and a.dest != "help"
    ]
    for action in shown:
        assert f"default: {action.default}" in text or f"{action.default})" in text, (
            f"{name} {action.option_strings[0]}: default {action.default!r} not in --help"
        )


def test_the_british_spelling_of_optimize_is_the_same_command(capsys) -> None:
    """Scripts accept `action = "optimise"`; the CLI answers to it too (issue 27)."""
    with pytest.raises(SystemExit) as exit_:
        main(["optimise", "--help"])
    assert exit_.value.code == 0
    assert _command("optimise").prog == "toolstudio optimize"
    assert "layout TOML" in capsys.readouterr().out


def test_help_keeps_the_examples_line_by_line() -> None:
    help_text = _command("train").format_help()
    assert "\n  toolstudio train --data recordings/sim.tsd --out recordings/toolnet.pt" in help_text


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("conv") / "small.tsd"
    collect_dataset(path, tools=3, seed=2, cfg=TINY, workers=1, progress=False)
    return path


def test_train_records_its_settings_and_config_replays_them(dataset: Path, tmp_path: Path) -> None:
    first = tmp_path / "a.pt"
    flags = ["--epochs", "1", "--batch", "4", "--lr", "0.002", "--noise", "light", "--seed", "5"]
    assert main(["train", "--data", str(dataset), "--out", str(first), *flags, "--quiet"]) == 0
    settings = tmp_path / "a.settings.toml"
    recorded = tomllib.loads(settings.read_text())
    assert recorded["lr"] == 0.002 and recorded["noise"] == "light" and recorded["seed"] == 5
    assert "force" not in recorded and "quiet" not in recorded  # how it ran, not what it is

    second = tmp_path / "b.pt"
    assert main(["train", "--config", str(settings), "--out", str(second), "--quiet"]) == 0
    replayed = tomllib.loads((tmp_path / "b.settings.toml").read_text())
    assert replayed == recorded | {"out": str(second)}
    meta = [json.loads(p.with_suffix(".json").read_text()) for p in (first, second)]
    assert meta[0]["train_config"] == meta[1]["train_config"]
    assert meta[0]["dataset"]["content_hash"] == meta[1]["dataset"]["content_hash"]


def test_a_flag_beats_the_config_file(tmp_path: Path) -> None:
    settings = tmp_path / "s.toml"
    settings.write_text(
        'layout = "layouts/push-far.toml"\ntrials = 3\nvariant = "paper"\nseed = 4\n'
    )
    # an abbreviated flag, --x=v, and a flag given at its default value all beat the file
    argv = ["evaluate", "--config", str(settings), "--tri", "7", "--out=x", "--seed", "0"]
    args = apply_config(_command("evaluate"), build_parser().parse_args(argv), argv[1:])
    got = (args.layout, args.trials, args.variant, args.out, args.seed)
    assert got == ("layouts/push-far.toml", 7, "paper", "x", 0)


def test_truncated_dataset_is_refused_with_the_count_and_the_fix(
    dataset: Path, tmp_path: Path, capsys
) -> None:
    cut = tmp_path / "cut.tsd"
    shutil.copy(dataset, cut)
    with cut.open("r+b") as f:
        f.truncate(int(dataset.stat().st_size * 0.9))
    code = main(["train", "--data", str(cut), "--out", str(tmp_path / "m.pt"), "--quiet"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1
    assert "samples are missing" in err and "collect --out" in err and "--resume" in err
    assert "--seed 2" in err and "--tools 3" in err and "--accept-truncated" in err
    assert not list(tmp_path.glob("m.*"))  # nothing written for a refused run


def test_wire_and_layout_files_carry_a_schema_version(tmp_path: Path) -> None:
    import numpy as np

    from toolstudio.layout import Layout, LayoutError
    from toolstudio.wire import Wire, WireError

    wire = Wire(np.array([[0.0, 0.0], [0.0, 0.1]]))
    assert wire.to_json()["schema_version"] == 1
    newer = wire.to_json() | {"schema_version": 99}
    with pytest.raises(WireError, match="newer"):
        Wire.from_json(newer)
    layout = Layout.load(REPO / "layouts" / "push-lateral.toml")
    text = layout.to_toml()
    assert tomllib.loads(text)["schema_version"] == 1
    (tmp_path / "l.toml").write_text(text)
    assert Layout.load(tmp_path / "l.toml") == layout
    (tmp_path / "n.toml").write_text(text.replace("schema_version = 1", "schema_version = 2"))
    with pytest.raises(LayoutError, match="newer"):
        Layout.load(tmp_path / "n.toml")


def test_recordings_are_not_executable(tmp_path: Path) -> None:
    from toolstudio.layout import Layout
    from toolstudio.record import RunRecorder

    layout = Layout.load(REPO / "layouts" / "push-lateral.toml")
    with RunRecorder(layout, directory=tmp_path) as rec:
        default = rec.path
    with RunRecorder(layout, tmp_path / "given.rrd") as rec:
        given = rec.path
    for path in (default, given):
        assert path.is_file() and path.stat().st_size > 0
        assert path.stat().st_mode & 0o111 == 0, oct(path.stat().st_mode)


def test_progress_off_when_not_a_terminal(capsys) -> None:
    with progress_log("evaluate", "step") as log:
        log("tool a: L 0.1")
    out = capsys.readouterr()
    assert out.out == "tool a: L 0.1\n" and out.err == ""  # no bar drawn into a log file


def test_runs_folder_is_ignored_by_git() -> None:
    if not (REPO / ".git").exists():
        pytest.skip("not a git checkout")
    done = subprocess.run(
        ["git", "-C", str(REPO), "check-ignore", "-q", "runs/far/result.json"], timeout=30
    )
    assert done.returncode == 0
